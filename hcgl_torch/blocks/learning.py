"""The learning block: an agent in its induced environment."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.keys import NestedKey, as_key, flat_cat, key_str, where
from hcgl_torch.rng import RunRNG, seeds_for_runs


class LearningBlock(Block):
    """An RL agent as a block. It sees an *induced environment*: its observation is the
    concatenation of ``in_keys``, its action is ``out_key``, its reward is ``reward_key``.

    ============ ===============================================================
    keys         meaning
    ============ ===============================================================
    in_keys      induced observation (current cycle), concatenated on the last dim
    out_key      the action it emits (held between its evaluations)
    reward_key   its reward (current cycle)
    alarm_keys   optional: evaluated only where one fired on the previous cycle
    (name,alarm) written: True on the cycle its sub-episode ended
    ============ ===============================================================

    Per element, when evaluated (see ``docs/semantics.md``):

    * episode start, or the cycle after its sub-episode ended: start a sub-episode
      (``agent.start_episode``), draw a first action, store nothing;
    * otherwise: ``steps += 1``; ``local_absorbing = termination(obs)``;
      ``local_last = local_absorbing or steps >= horizon``; store
      ``(prev_obs, prev_action, reward, obs, absorbing | local_absorbing, last | local_last)``;
      fit the runs whose trigger fired; draw a new action unless the env episode ended;
      ``alarm = local_last``.

    Parameters
    ----------
    name:
        block name; its alarm key is ``(name, "alarm")``.
    agent:
        an :class:`~hcgl_torch.agents.base.Agent` (parameters for R runs).
    horizon:
        the induced MDP's horizon H_b (transitions per sub-episode).
    termination:
        optional predicate on the observation ``[*batch, obs_dim] -> bool [*batch]``.
    episodes_per_fit / steps_per_fit:
        fit trigger per run: finished sub-episodes or stored transitions since the last fit.
    frozen:
        a frozen (masked) block acts and collects but never fits.
    """

    masks_itself = True

    def __init__(
        self,
        name: str,
        agent: Agent,
        in_keys: list[NestedKey] | NestedKey,
        out_key: NestedKey,
        reward_key: NestedKey,
        alarm_keys: list[NestedKey] | NestedKey | None = None,
        horizon: int = 10**9,
        termination: Callable[[Tensor], Tensor] | None = None,
        episodes_per_fit: int | None = None,
        steps_per_fit: int | None = None,
        frozen: bool = False,
    ) -> None:
        super().__init__(name, in_keys, [out_key, (name, "alarm")], alarm_keys)
        if (episodes_per_fit is None) == (steps_per_fit is None):
            raise GraphError(f"block '{name}': give exactly one of episodes_per_fit / steps_per_fit")
        self.agent = agent
        self.out_key = as_key(out_key)
        self.alarm_key = (name, "alarm")
        self.reward_key = as_key(reward_key)
        self.horizon = int(horizon)
        self.termination = termination
        self.episodes_per_fit = episodes_per_fit
        self.steps_per_fit = steps_per_fit
        self.frozen = frozen
        self.n_fits = torch.zeros(agent.runs, dtype=torch.int64)
        self._since_fit = torch.zeros(agent.runs, dtype=torch.int64)
        self._returns_sum = torch.zeros(agent.runs, dtype=torch.float64)
        self._returns_count = torch.zeros(agent.runs, dtype=torch.int64)
        self._bound = False
        self.seed(0)

    # ------------------------------------------------------------------ set-up
    @property
    def runs(self) -> int:
        return self.agent.runs

    @property
    def read_keys(self) -> list[tuple[str, ...]]:
        return [*self.inputs, self.reward_key]

    def seed(self, seed: int) -> None:
        """Seed the agent's per-run random streams (run r uses ``seed + r``)."""
        salt = sum(ord(c) * 131**i for i, c in enumerate(self.name)) & 0xFFFFFFFF
        self._rng = RunRNG(seeds_for_runs(seed, self.runs), salt=salt)
        if self._bound:
            self.agent.rng = self._rng

    def _bind(self, obs: Tensor) -> None:
        obs_dim = obs.shape[-1]
        envs = obs.numel() // (obs_dim * self.runs)
        if obs.numel() != envs * obs_dim * self.runs:
            raise GraphError(f"block '{self.name}': batch {tuple(obs.shape[:-1])} has no leading run dim "
                             f"of size R={self.runs}")
        probe = getattr(self.agent, "action_dim", None)
        self.agent.setup(obs_dim, probe if probe else 0, envs, self._rng)
        self._bound = True

    def reset_counters(self) -> None:
        """Drop partial fit batches and logging sums (a new learn/evaluate call starts)."""
        self._since_fit.zero_()
        self._returns_sum.zero_()
        self._returns_count.zero_()
        self.agent.clear()

    def pop_returns(self) -> tuple[Tensor, Tensor]:
        """Mean sub-episode return (own gamma) per run since the last call, and the counts."""
        mean = self._returns_sum / self._returns_count.clamp(min=1)
        counts = self._returns_count.clone()
        self._returns_sum.zero_()
        self._returns_count.zero_()
        return mean, counts

    # ------------------------------------------------------------------ cycle
    def _runs_view(self, x: Tensor) -> Tensor:
        return x.reshape(self.runs, -1, *x.shape[self._nb:])

    def compute(self, td: TensorDictBase, state: TensorDictBase, cycle: Cycle) -> None:
        self._nb = td.batch_dims
        batch = td.batch_size
        obs = flat_cat([td.get(k) for k in self.inputs], batch)
        if not self._bound:
            self._bind(obs)
        if state.get("steps", None) is None:
            self._init_state(td, state, obs)
        r = td.get(self.reward_key, None)
        if r is None:
            raise GraphError(f"block '{self.name}' could not read its reward key '{key_str(self.reward_key)}'")
        r = r.reshape(batch)
        active, first, last = cycle.active, cycle.first, cycle.last
        need_start = state.get("need_start")
        start = active & (first | (need_start & ~last))
        cont = active & ~first & ~need_start
        steps = state.get("steps") + cont.to(torch.int64)
        local_abs = torch.zeros_like(cont)
        if self.termination is not None:
            local_abs = self.termination(obs).reshape(batch).to(torch.bool)
        local_last = cont & (local_abs | (steps >= self.horizon))
        ends = cont & (last | local_last)
        if cycle.learning:
            absorbing = td.get("terminated", torch.zeros_like(cont)).reshape(batch) | local_abs
            transition = TensorDict(
                observation=self._runs_view(state.get("prev_obs")),
                action=self._runs_view(state.get("action")),
                reward=self._runs_view(r),
                next_observation=self._runs_view(obs),
                absorbing=self._runs_view(absorbing),
                last=self._runs_view(last | local_last),
                batch_size=(self.runs, obs.numel() // (obs.shape[-1] * self.runs)),
            )
            self.agent.store(transition, self._runs_view(cont))
            self._maybe_fit(self._runs_view(cont), self._runs_view(ends))
        self._log_returns(state, r, cont, ends, start)
        self.agent.start_episode(self._runs_view(obs), self._runs_view(start))
        new_action = self.agent.act(self._runs_view(obs)).reshape(*batch, -1)
        if torch.isnan(new_action).any():
            raise GraphError(f"block '{self.name}' produced a NaN action for key '{key_str(self.out_key)}'")
        emit = start | (cont & ~last)
        action = where(emit, new_action.to(state.get("action").dtype), state.get("action"))
        state.set("action", action)
        state.set("prev_obs", where(emit, obs, state.get("prev_obs")))
        state.set("steps", torch.where(start, torch.zeros_like(steps), torch.where(cont, steps, state.get("steps"))))
        state.set("need_start", torch.where(start, torch.zeros_like(need_start), need_start | local_last))
        td.set(self.out_key, action)
        td.set(self.alarm_key, local_last)

    def _init_state(self, td: TensorDictBase, state: TensorDictBase, obs: Tensor) -> None:
        batch = td.batch_size
        probe = self.agent.act(self._runs_view(obs)).reshape(*batch, -1)
        state.set("prev_obs", torch.zeros_like(obs))
        state.set("action", torch.zeros_like(probe))
        state.set("steps", torch.zeros(batch, dtype=torch.int64, device=obs.device))
        state.set("need_start", torch.zeros(batch, dtype=torch.bool, device=obs.device))
        state.set("ret", torch.zeros(batch, dtype=torch.float64, device=obs.device))
        state.set("disc", torch.ones(batch, dtype=torch.float64, device=obs.device))

    def _maybe_fit(self, cont: Tensor, ends: Tensor) -> None:
        if self.episodes_per_fit is not None:
            self._since_fit += ends.sum(-1)
            ready = self._since_fit >= self.episodes_per_fit
        else:
            self._since_fit += cont.sum(-1)
            ready = self._since_fit >= self.steps_per_fit
        if bool(ready.any()):
            if not self.frozen:
                self.agent.fit(ready)
                self.n_fits += ready.to(torch.int64)
            else:
                self.agent.clear()
            self._since_fit = torch.where(ready, torch.zeros_like(self._since_fit), self._since_fit)

    def _log_returns(self, state: TensorDictBase, r: Tensor, cont: Tensor, ends: Tensor, start: Tensor) -> None:
        disc = state.get("disc")
        ret = state.get("ret") + torch.where(cont, disc * r.to(torch.float64), torch.zeros_like(disc))
        disc = torch.where(cont, disc * self.agent.gamma, disc)
        self._returns_sum += self._runs_view(torch.where(ends, ret, torch.zeros_like(ret))).sum(-1)
        self._returns_count += self._runs_view(ends).sum(-1)
        state.set("ret", torch.where(start | ends, torch.zeros_like(ret), ret))
        state.set("disc", torch.where(start | ends, torch.ones_like(disc), disc))

    def describe(self) -> str:
        return f"{type(self.agent).__name__} H={self.horizon}" + (" (frozen)" if self.frozen else "")
