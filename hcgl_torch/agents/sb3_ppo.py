"""PPO of :class:`~hcgl_torch.agents.sb3.SB3Agent`: sampling actions and assembling the
on-policy batch that ``PPO.train()`` consumes, outside SB3's ``collect_rollouts``.

The graph, not SB3, decides when each element stores a transition, so a fit's transitions
are per-cycle row batches over a subset of the E elements. :func:`ppo_batch` lays them out
densely as ``[C, E]``, computes semi-Markov GAE there (``delta = r + gamma**k (1 - absorbing)
V(s') - V(s)``, ``A = delta + gamma**k lambda (1 - last) A_next``; SB3's
``compute_returns_and_advantage`` when every ``k = 1``) and flattens back to the N stored
rows; :func:`rollout_buffer` puts those rows into a full ``RolloutBuffer``.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from torch import Tensor

from hcgl_torch.agents.sb3_buffers import semi_markov_gae


def ppo_action(model: PPO, act_space: spaces.Space, obs: np.ndarray) -> tuple[np.ndarray, tuple[Tensor, Tensor]]:
    """PPO's sampled actions for the rows ``obs``: the env action (clipped to / unscaled onto
    the Box bounds) and, for the rollout, the raw sample and its log-probability."""
    n = obs.shape[0]
    with torch.no_grad():
        actions, _, log_prob = model.policy(torch.as_tensor(obs, device=model.device))
    raw = actions.cpu().reshape(n, -1).float()
    act = raw.numpy()
    if isinstance(act_space, spaces.Box):
        act = (
            model.policy.unscale_action(act)
            if model.policy.squash_output
            else np.clip(act, act_space.low, act_space.high)
        )
    return act, (raw, log_prob.cpu().reshape(n).float())


def ppo_batch(model: PPO, rollouts: list[dict[str, Tensor]], envs: int) -> dict[str, Tensor] | None:
    """The on-policy batch of ``rollouts`` (per-cycle rows of the E = ``envs`` elements, each
    with its ``mask [E]``), flattened to the N stored transitions: ``observation``, ``action``
    (as sampled), ``value``, ``log_prob``, ``advantage`` (semi-Markov GAE), ``returns``;
    ``None`` if nothing was stored."""
    if not rollouts:
        return None
    e, c = envs, len(rollouts)
    mask = torch.stack([x["mask"] for x in rollouts])  # [C, E]

    def dense(key: str, fill: float | bool = 0.0) -> Tensor:
        first = rollouts[0][key]
        out = torch.full((c, e, *first.shape[1:]), fill, dtype=first.dtype)
        for i, x in enumerate(rollouts):
            out[i][x["mask"]] = x[key]
        return out

    obs, next_obs = dense("observation"), dense("next_observation")
    with torch.no_grad():
        v = model.policy.predict_values(obs.reshape(c * e, -1).to(model.device)).reshape(c, e).cpu()
        v_next = model.policy.predict_values(next_obs.reshape(c * e, -1).to(model.device)).reshape(c, e).cpu()
    adv = semi_markov_gae(
        v,
        v_next,
        dense("reward"),
        dense("discount", 1.0),
        dense("absorbing", True),
        dense("last", True),
        mask,
        model.gae_lambda,
    )
    valid = mask.reshape(-1)

    def flat(x: Tensor) -> Tensor:
        return x.reshape(c * e, *x.shape[2:])[valid]

    return {
        "observation": flat(obs),
        "action": flat(dense("raw_action")),
        "value": flat(v),
        "log_prob": flat(dense("log_prob")),
        "advantage": flat(adv),
        "returns": flat(adv + v),
    }


def rollout_buffer(model: PPO, batch: dict[str, Tensor]) -> RolloutBuffer:
    """A full single-env ``RolloutBuffer`` of the N rows of :func:`ppo_batch` (advantages and
    returns already computed: ``train()`` reads them as they are)."""
    n = batch["value"].shape[0]
    buf = RolloutBuffer(
        n,
        model.observation_space,
        model.action_space,
        device=model.device,
        gae_lambda=model.gae_lambda,
        gamma=model.gamma,
        n_envs=1,
    )
    buf.observations[:, 0] = batch["observation"].numpy()
    buf.actions[:, 0] = batch["action"].reshape(n, -1).numpy()
    buf.values[:, 0] = batch["value"].numpy()
    buf.log_probs[:, 0] = batch["log_prob"].numpy()
    buf.advantages[:, 0] = batch["advantage"].numpy()
    buf.returns[:, 0] = batch["returns"].numpy()
    buf.pos, buf.full = n, True
    return buf
