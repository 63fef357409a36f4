"""Stable-Baselines3 pieces for semi-Markov learning blocks: a replay buffer that stores
``gamma**duration`` per transition (SB3 2.9's SAC/TD3/DQN use per-sample ``discounts`` in their
TD targets), semi-Markov GAE for PPO, and a logger writer that prefixes TensorBoard tags."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import KVWriter, TensorBoardOutputFormat
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from tensordict import TensorDict
from torch import Tensor

# ---------------------------------------------------------------------------- replay buffer


class SemiMarkovReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` with a per-transition discount.

    ``discounts[i] = gamma**duration_i`` is stored with each transition and returned as
    ``ReplayBufferSamples.discounts``, which SB3 2.9's SAC/TD3/DQN use in place of ``gamma``
    in the TD target. ``dones`` hold *absorbing* (truncated or option-ended transitions
    bootstrap), so timeout handling is off by default.

    Replay indices come from the buffer's own generator ``rng`` (seeded ``seed``), not numpy's
    global one: a fit then needs no swap of numpy's global state (~0.3 ms per fit).

    :param gamma: discount of transitions added without an explicit one (``add``).
    :param seed: seed of ``rng``.
    """

    def __init__(self, *args: Any, gamma: float = 0.99, seed: int = 0, **kwargs: Any) -> None:
        kwargs.setdefault("handle_timeout_termination", False)
        super().__init__(*args, **kwargs)
        if self.optimize_memory_usage:
            raise ValueError("SemiMarkovReplayBuffer does not support optimize_memory_usage=True")
        self.gamma = float(gamma)
        self.discounts = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.rng = np.random.default_rng(int(seed))

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """``batch_size`` stored transitions drawn uniformly (with replacement) by ``rng``."""
        upper = self.buffer_size if self.full else self.pos
        return self._get_samples(self.rng.integers(0, upper, size=batch_size), env=env)

    def add(self, obs, next_obs, action, reward, done, infos, discount=None) -> None:  # noqa: ANN001
        pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        self.discounts[pos] = self.gamma if discount is None else np.asarray(discount, dtype=np.float32)

    def extend(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        discount: np.ndarray,
    ) -> None:
        """Append N transitions at once (``n_envs == 1``; arrays with a leading dim N)."""
        if self.n_envs != 1:
            raise ValueError("extend() needs a buffer with n_envs=1")
        n = len(reward)
        if n == 0:
            return
        if n > self.buffer_size:  # only the newest fit
            obs, next_obs, action = (
                obs[-self.buffer_size :],
                next_obs[-self.buffer_size :],
                action[-self.buffer_size :],
            )
            reward, done, discount = (
                reward[-self.buffer_size :],
                done[-self.buffer_size :],
                discount[-self.buffer_size :],
            )
            self.pos = (self.pos + n - self.buffer_size) % self.buffer_size
            n = self.buffer_size
        idx = (self.pos + np.arange(n)) % self.buffer_size
        self.observations[idx, 0] = obs.reshape(n, *self.obs_shape)
        self.next_observations[idx, 0] = next_obs.reshape(n, *self.obs_shape)
        self.actions[idx, 0] = action.reshape(n, self.action_dim)
        self.rewards[idx, 0] = reward
        self.dones[idx, 0] = done
        self.timeouts[idx, 0] = 0.0
        self.discounts[idx, 0] = discount
        if self.pos + n >= self.buffer_size:
            self.full = True
        self.pos = int((self.pos + n) % self.buffer_size)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.n_envs == 1:
            env_indices = np.zeros(len(batch_inds), dtype=np.int64)
        else:
            env_indices = self.rng.integers(0, self.n_envs, size=len(batch_inds))
        next_obs = self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            next_obs,
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(
                -1, 1
            ),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
            self.discounts[batch_inds, env_indices].reshape(-1, 1),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))

    # state (optional part of the agent's state)
    _ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts", "discounts")

    def state_dict(self) -> dict:
        n = self.buffer_size if self.full else self.pos
        return {
            "pos": self.pos,
            "full": self.full,
            "size": n,
            **{k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in self._ARRAYS},
        }

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        for k in self._ARRAYS:
            getattr(self, k)[:n] = state[k].numpy()
        self.pos, self.full = state["pos"], state["full"]


def store_replay(model: Any, transition: TensorDict, m: Tensor, r: int, gamma: float, discrete: bool) -> int:
    """Append run r's transitions of the elements ``m`` (bool ``[E]``) to ``model``'s
    :class:`SemiMarkovReplayBuffer` (actions scaled to SB3's [-1, 1], or indices with
    ``discrete``; discount ``gamma ** duration``); returns how many. ``run_rows``' work in
    numpy, without indexing where every element stored (the common case)."""
    every = bool(m.all())
    n = int(m.shape[0]) if every else int(m.sum())

    def rows(key: str, scalar: bool = False) -> np.ndarray:
        x = transition[key][r].detach().cpu().reshape(m.shape[0], -1)
        x = (x if every else x[m]).numpy()
        return x[:, 0] if scalar else x

    action = rows("action")
    duration = transition.get("duration", None)
    if duration is None:
        discount = np.full(n, gamma, dtype=np.float32)
    else:
        k = duration[r].detach().cpu().reshape(-1)
        discount = (gamma ** (k if every else k[m]).double()).float().numpy()
    if discrete:
        action = np.rint(action).astype(np.int64)
    else:
        action = np.clip(model.policy.scale_action(action.astype(np.float32)), -1.0, 1.0)
    model.replay_buffer.extend(rows("observation").astype(np.float32), rows("next_observation").astype(np.float32),
                               action, rows("reward", True).astype(np.float32),
                               rows("absorbing", True).astype(np.float32), discount)
    return n


def semi_markov_gae(
    values: Tensor,
    next_values: Tensor,
    reward: Tensor,
    discount: Tensor,
    absorbing: Tensor,
    last: Tensor,
    mask: Tensor,
    gae_lambda: float,
) -> Tensor:
    """Advantages ``[C, E]`` of transitions stored over C cycles by E elements (``mask``).

    Per element, over its stored transitions in time order:
    ``delta = r + discount (1 - absorbing) V(s') - V(s)``,
    ``A = delta + discount * lambda * (1 - last) * A_next`` (``A_next = 0`` after its last
    transition of the batch), with ``discount = gamma**duration``.
    """
    adv = torch.zeros_like(reward)
    carry = torch.zeros_like(reward[0])
    not_abs, not_last = (~absorbing).to(reward.dtype), (~last).to(reward.dtype)
    delta = reward + discount * not_abs * next_values - values
    for c in range(reward.shape[0] - 1, -1, -1):
        a = delta[c] + discount[c] * gae_lambda * not_last[c] * carry
        carry = torch.where(mask[c], a, carry)
        adv[c] = a
    return adv


# ---------------------------------------------------------------------------- logging


class _TagPrefix(KVWriter):
    """Writes an SB3 logger's values to a shared TensorBoard writer, tags prefixed."""

    def __init__(self, out: TensorBoardOutputFormat, prefix: str) -> None:
        self.out, self.prefix = out, prefix

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0
    ) -> None:
        self.out.write(
            {self.prefix + k: v for k, v in key_values.items()},
            {self.prefix + k: v for k, v in key_excluded.items()},
            step,
        )

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------- the agent
