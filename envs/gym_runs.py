"""A gymnasium id as a TorchRL env with a run dimension: batch ``[R, E]``.

:func:`~envs.gym_wrap.make_gym_env` gives one run (batch ``[E]``); :class:`GymRunsEnv` holds
``R x E`` copies of a gymnasium env, element ``(r, e)`` seeded from ``(seed + r, e)`` alone, so
run r of an ``[R, E]`` env seeded ``s`` plays the episodes of an ``[1, E]`` env seeded
``s + r`` (the toolkit's run rule, ``envs.base``). Its ``rng`` carries every copy's generator
state, so a run folder's checkpoint restores the env's episodes too.

``fast_step`` / ``fast_reset`` are the Runner's hot-loop API (``envs.base.BatchedEnv``): the
step's entries without TorchRL's generic per-call processing, which costs more than a small
gymnasium step.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

import envs.gym_registration  # noqa: F401  (registers the hcgl/ ids)


def copy_seed(seed: int, run: int, element: int) -> int:
    """The gymnasium seed of element ``element`` of run ``run`` (base ``seed``): a function of
    ``(seed + run, element)`` only, so it does not depend on R or E."""
    return int(np.random.SeedSequence((seed + run, element)).generate_state(1)[0])


class GymRunsRNG:
    """The generator states of a :class:`GymRunsEnv`'s copies, as a checkpoint entry (plain
    containers of ints and strings: a run folder's checkpoint loads with ``weights_only``)."""

    def __init__(self, copies: list[gymnasium.Env]) -> None:
        self.copies = copies

    def state_dict(self) -> dict:
        return {"copies": [c.unwrapped.np_random.bit_generator.state for c in self.copies]}

    def load_state_dict(self, state: dict) -> None:
        if len(state["copies"]) != len(self.copies):
            raise ValueError(f"the checkpoint holds {len(state['copies'])} env copies, this env {len(self.copies)}")
        for c, s in zip(self.copies, state["copies"]):
            c.unwrapped.np_random.bit_generator.state = s


class GymRunsEnv(EnvBase):
    """``runs x envs`` copies of gymnasium ``env_id`` (Box observations and actions) as one
    TorchRL env of batch ``[runs, envs]``.

    :param env_id: a registered gymnasium id, e.g. ``"Pendulum-v1"``.
    :param runs: R, the leading (run) dim.
    :param envs: E, copies per run.
    :param seed: base seed; element ``(r, e)`` gets :func:`copy_seed` ``(seed, r, e)``.
    :param kwargs: passed to ``gymnasium.make`` for every copy.

    A copy whose episode ended is stepped like the others until it is reset (partial reset
    through ``"_reset"`` or :meth:`fast_reset`); its flags are then stale, which the Runner's
    live mask ignores. ``horizon`` is the id's ``max_episode_steps``.

    Examples:
        >>> env = GymRunsEnv("Pendulum-v1", runs=2, envs=3, seed=0)
        >>> td = env.reset()
        >>> td["observation"].shape, env.horizon
        (torch.Size([2, 3, 3]), 200)
    """

    def __init__(self, env_id: str, *, runs: int = 1, envs: int = 1, seed: int = 0, **kwargs: Any) -> None:
        if runs < 1 or envs < 1:
            raise ValueError(f"runs and envs must be >= 1, got {runs} and {envs}")
        super().__init__(batch_size=torch.Size([runs, envs]))
        self.env_id, self.runs, self.envs = env_id, int(runs), int(envs)
        self.copies = [gymnasium.make(env_id, **kwargs) for _ in range(self.runs * self.envs)]
        obs_space, act_space = self.copies[0].observation_space, self.copies[0].action_space
        if not (isinstance(obs_space, gymnasium.spaces.Box) and isinstance(act_space, gymnasium.spaces.Box)):
            raise ValueError(f"GymRunsEnv needs Box observations and actions; {env_id} has {obs_space} and "
                             f"{act_space}")
        self.horizon = self.copies[0].spec.max_episode_steps if self.copies[0].spec else None
        shape = (self.runs, self.envs)
        self._obs_dim, self._act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
        self.observation_spec = Composite(observation=Unbounded(shape=(*shape, self._obs_dim)), shape=shape)
        self.action_spec = Bounded(torch.as_tensor(act_space.low.reshape(-1)).expand(*shape, self._act_dim),
                                   torch.as_tensor(act_space.high.reshape(-1)).expand(*shape, self._act_dim),
                                   shape=(*shape, self._act_dim))
        self.reward_spec = Unbounded(shape=(*shape, 1))
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=shape)
        n = len(self.copies)
        self._obs = np.zeros((n, self._obs_dim), dtype=np.float32)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self.rng = GymRunsRNG(self.copies)
        self._seed = int(seed)
        self._set_seed(seed)

    # ------------------------------------------------------------------ hot-loop API
    def fast_step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """What ``env.step(td)["next"]`` holds; ``tensordict`` needs only ``"action"``."""
        return self._step(tensordict)

    def fast_reset(self, mask: Tensor) -> TensorDictBase:
        """Partial reset of the elements in the bool ``mask`` (``[R, E]`` or ``[R, E, 1]``);
        returns every element's observation and flags (the others' unchanged)."""
        for i in np.flatnonzero(mask.reshape(-1).cpu().numpy()):
            self._reset_copy(int(i))
        return self._out(None)

    # ------------------------------------------------------------------ EnvBase
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict["action"].detach().reshape(len(self.copies), self._act_dim).cpu().numpy()
        reward = np.zeros(len(self.copies), dtype=np.float32)
        for i, copy in enumerate(self.copies):
            obs, r, term, trunc, _ = copy.step(actions[i])
            self._obs[i] = np.asarray(obs, dtype=np.float32).reshape(-1)
            reward[i], self._terminated[i], self._truncated[i] = r, term, trunc
        return self._out(reward)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(len(self.copies)) if mask is None else np.flatnonzero(mask.reshape(-1).cpu().numpy())
        for i in which:
            self._reset_copy(int(i))
        return self._out(None)

    def _set_seed(self, seed: int | None) -> None:
        """Re-seeds every copy (element ``(r, e)`` with :func:`copy_seed`) and resets it."""
        self._seed = 0 if seed is None else int(seed)
        for i in range(len(self.copies)):
            self._reset_copy(i, seed=copy_seed(self._seed, i // self.envs, i % self.envs))

    # ------------------------------------------------------------------ helpers
    def _reset_copy(self, i: int, seed: int | None = None) -> None:
        obs, _ = self.copies[i].reset(seed=seed)
        self._obs[i] = np.asarray(obs, dtype=np.float32).reshape(-1)
        self._terminated[i] = self._truncated[i] = False

    def _out(self, reward: np.ndarray | None) -> TensorDict:
        shape = (self.runs, self.envs, 1)
        terminated = torch.from_numpy(self._terminated.copy()).reshape(shape)
        truncated = torch.from_numpy(self._truncated.copy()).reshape(shape)
        out = {"observation": torch.from_numpy(self._obs.copy()).reshape(self.runs, self.envs, self._obs_dim),
               "terminated": terminated, "truncated": truncated, "done": terminated | truncated}
        if reward is not None:
            out["reward"] = torch.from_numpy(reward).reshape(shape)
        return TensorDict(out, batch_size=self.batch_size)

    def close(self, *, raise_if_closed: bool = True) -> None:  # noqa: D102
        for copy in self.copies:
            copy.close()
        super().close(raise_if_closed=raise_if_closed)
