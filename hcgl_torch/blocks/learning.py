"""The learning block: an agent in its induced environment."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.engine.agents import AgentCalls
from hcgl_torch.keys import Frame, NestedKey, as_key, flat_cat, key_str, where
from hcgl_torch.rng import CounterRNG, RunRNG, seeds_for_runs

#: a learning block's per-run fit and logging counters (buffers, in the graph state during a masked call)
COUNTERS = {"n_fits": torch.int64, "since_fit": torch.int64, "returns_sum": torch.float64,
            "returns_count": torch.int64}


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

    Stored transitions also carry ``duration``: the env steps since the stored action was
    emitted (1 for a block running every cycle; the option length for an alarm-gated one),
    so semi-Markov learners can discount by ``gamma ** duration``. Only the entries the agent
    lists in ``transition_keys`` are built (a black-box learner reads ``reward`` and ``last``).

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
        a frozen (masked) block acts and collects but never fits (a bool, or a bool ``[R]``
        per run; see :meth:`set_frozen`).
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
        frozen: bool | Tensor = False,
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
        # per-step observations/actions are tracked only for agents that read them
        self._tracks_steps = any(k in agent.transition_keys
                                 for k in ("observation", "action", "next_observation", "duration"))
        # per-run counters are buffers, so they travel with the graph's state_dict
        for k, dtype in COUNTERS.items():
            self.register_buffer(k, torch.zeros(agent.runs, dtype=dtype))
        self._fit_log: dict[str, tuple[Tensor, Tensor]] = {}  # diagnostic -> (sum, count) per run, since popped
        # only a deep agent's fit diagnostics are kept (losses, entropy coefficient): the masked
        # engine's compiled fits of the other agents return none, and both engines log the same
        # scalars for the graphs they share (imported here: the deep agents' module imports gymnasium)
        from hcgl_torch.agents.deep_common import DeepAgent

        self._logs_fits = isinstance(agent, DeepAgent)
        self._bound = False
        self._dtype_set = False
        self.runs: int = agent.runs  # a plain int: the hot path skips the agent's lookup
        self.seed(0)

    # ------------------------------------------------------------------ set-up
    @property
    def read_keys(self) -> list[tuple[str, ...]]:
        return [*self.inputs, self.reward_key]

    def seed(self, seed: int) -> None:
        """Seed the agent's per-run random streams (run r uses ``seed + r``)."""
        salt = sum(ord(c) * 131**i for i, c in enumerate(self.name)) & 0xFFFFFFFF
        self._rng = RunRNG(seeds_for_runs(seed, self.runs), salt=salt)
        if self._bound:
            self.agent.rng = self._rng

    def get_extra_state(self) -> dict:
        return {"rng": self._rng.state_dict()}

    def set_extra_state(self, state: dict) -> None:
        self._rng.load_state_dict(state["rng"])

    def adopt_dtype(self, dtype: torch.dtype) -> None:
        """Run the agent in ``dtype`` (the environment's; the control graph calls it when it is
        built, else the first pass with the observation's); a ``GraphError`` naming the block
        where the agent cannot (:meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`)."""
        try:
            self.agent.adopt_dtype(dtype)
        except ValueError as e:
            raise GraphError(f"block '{self.name}': {e}") from None
        self._dtype_set = True

    def _bind(self, obs: Tensor) -> None:
        if not self._dtype_set and obs.is_floating_point():
            self.adopt_dtype(obs.dtype)
        obs_dim = obs.shape[-1]
        batch = tuple(obs.shape[:-1])
        runs_of_batch = batch[0] if len(batch) >= 2 else 1  # the envs' rule: a 0-/1-D batch is one run
        if runs_of_batch != self.runs:
            raise GraphError(f"block '{self.name}': its agent holds R={self.runs} runs, but the batch {batch} has "
                             f"{runs_of_batch} (the leading dim of a batch with 2+ dims is the run dim)")
        envs = obs.numel() // (obs_dim * self.runs)
        action_dim = self.agent.action_dim or getattr(getattr(self.agent, "policy", None), "action_dim", None) or 1
        self.agent.setup(obs_dim, int(action_dim), envs, self._rng)
        self._bound = True

    def set_frozen(self, frozen: bool, runs: Tensor | None = None) -> None:
        """Freeze (or unfreeze) every run, or only the runs in the bool ``[R]`` mask ``runs``
        (the others keep their flag; the flag becomes per run)."""
        if runs is None:
            self.frozen = bool(frozen)
            return
        current = self.frozen
        if not isinstance(current, Tensor):
            current = torch.full((self.runs,), bool(current), dtype=torch.bool)
        self.frozen = torch.where(runs.reshape(self.runs).to(current.device), bool(frozen), current)

    def reset_counters(self) -> None:
        """Drop the partial fit batches and logging sums of every run (a new learn/evaluate call
        starts)."""
        self.since_fit.zero_()
        self.returns_sum.zero_()
        self.returns_count.zero_()
        self.agent.clear()

    def drop_batches(self, state: dict, runs: Tensor) -> None:
        """The runs in the bool ``[R]`` mask ``runs`` start their next phase within a call:
        drop their partial fit batches. ``state``: the block's graph state (which holds the
        counters and the agent's state during a masked call: traced there)."""
        masked = "_masked" in self.__dict__
        calls, st, _, counters = self._calls(state, masked)
        counters["since_fit"] = counters["since_fit"].masked_fill(runs, 0)
        if masked or bool(runs.any()):
            calls.clear(st, runs)

    def drop_returns(self, state: dict, runs: Tensor) -> None:
        """Restart the logged sub-episode returns of the runs in ``runs`` (after the phase-end
        hook read them; on the host)."""
        counters = state if "_masked" in self.__dict__ else self._buffers
        for k in ("returns_sum", "returns_count"):
            counters[k] = counters[k].masked_fill(runs, 0)

    def _record_fit(self, info: dict | None) -> None:
        """Sum the diagnostics a deep agent's fit returned (``[R]`` tensors, NaN for the runs it
        did not update: losses, entropy coefficient) for :meth:`pop_fit_log`."""
        for key, value in (info or {}).items() if self._logs_fits else ():
            if not isinstance(value, Tensor) or value.shape != (self.runs,):
                continue
            value = value.detach().to(torch.float64)
            seen = ~torch.isnan(value)
            total, count = self._fit_log.get(key, (0.0, 0))
            self._fit_log[key] = (total + torch.where(seen, value, 0.0), count + seen.to(torch.int64))

    def pop_fit_log(self) -> dict[str, float]:
        """The mean of each fit diagnostic over the runs and fits since the last call (what the
        runner logs as ``<block>/fit/<name>``), then restart."""
        out = {}
        for key, (total, count) in self._fit_log.items():
            n = int(count.sum())
            if n:
                out[key] = float(total.sum()) / n
        self._fit_log = {}
        return out

    def pop_returns(self, runs: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Mean sub-episode return (own gamma) per run since the last call, and the counts
        (``[R]``); the sums restart for every run, or only for the runs in ``runs``."""
        mean, counts = self.returns_sum / self.returns_count.clamp(min=1), self.returns_count.clone()
        drop = torch.ones(self.runs, dtype=torch.bool) if runs is None else runs.reshape(self.runs)
        self.returns_sum.masked_fill_(drop, 0)  # in place: during a masked call too (a phase-end hook)
        self.returns_count.masked_fill_(drop, 0)
        return mean, counts

    # ------------------------------------------------------------------ cycle
    def _runs_view(self, x: Tensor) -> Tensor:
        return x.reshape(self.runs, -1, *x.shape[self._nb:])

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        # one evaluation for both engines: where the event-driven path skips work on a host
        # branch (``bool(mask.any())``), the masked one (``cycle.masked``: every element,
        # no host sync) computes it under masks
        masked = cycle.masked
        batch = frame.batch_size
        if not masked and self.gated and not cycle.reset_only and "steps" in state and not bool(cycle.active.any()):
            self._hold(frame, state, cycle)  # one host sync; most cycles of a level above another
            return
        if self.__dict__.get("_nb") != len(batch):  # no store in a traced branch: set by an eager pass
            self.__dict__["_nb"] = len(batch)  # not nn.Module.__setattr__ (slow) for a plain int
        obs = flat_cat([frame.read(k) for k in self.inputs], batch)
        if not self._bound:
            self._bind(obs)
        if "steps" not in state:
            self._init_state(state, obs, batch)
        calls, st, rng, counters = self._calls(state, masked)
        view = self._runs_view
        active, first, last = cycle.active, cycle.first, cycle.last
        need_start = state["need_start"]
        held = state["held_for"] + cycle.live.to(torch.int64) if self._tracks_steps else None
        if cycle.reset_only:
            # every live element starts an episode: nothing to store, fit or log
            start = active
            local_last = torch.zeros_like(start)
            emit = start
            steps = state["steps"]
        else:
            r = frame.read(self.reward_key).reshape(batch)
            if cycle.any_first:
                start, cont = first | (need_start & ~last), ~(first | need_start)
            else:
                start, cont = need_start & ~last, ~need_start
            if not (cycle.all_live and not self.gated):  # else every element is active
                start, cont = active & start, active & cont
            steps = state["steps"] + cont.to(torch.int64)
            at_horizon = steps >= self.horizon
            # the sub-episode ends by the termination predicate (None without one) or the horizon
            local_abs = None if self.termination is None else self.termination(obs).reshape(batch).to(torch.bool)
            local_last = cont & (at_horizon if local_abs is None else local_abs | at_horizon)
            sub_last = last | local_last
            ends = cont & sub_last
            any_end = masked or bool(ends.any())
            learning = cycle.learning
            if learning is not False:
                # a mask: only the elements of learning runs store (and so only those runs fit)
                stores, fits = (cont, ends) if learning is True else (cont & learning, ends & learning)
                tr = self.transition_entries(frame, state, obs, r, local_abs, sub_last, held, view)
                calls.store(st, tr, view(stores))
                if any_end or self.steps_per_fit is not None:
                    self._fit(calls, st, counters, view(stores), view(fits), masked)
            self._log_returns(state, counters, r, cont, ends, any_end)
            emit = start | (cont & ~last)
        restart = start if cycle.reset_only else start | ends
        # masked_fill, not torch.where with a Python scalar: one op instead of two
        state["ret"] = state["ret"].masked_fill(restart, 0.0)
        state["disc"] = state["disc"].masked_fill(restart, 1.0)
        action = state["action"]
        if masked or bool(emit.any()):  # the host skips the agent where no element needs an action
            calls.start(st, view(obs), view(start), rng)
            new_action = calls.act(st, view(obs), view(emit), rng).reshape(*batch, -1)
            action = where(emit, new_action.to(action.dtype), action)
            if masked:  # the engine reads the flag after the cycle
                state["rng"] = rng.counter
                state["nan"] = state["nan"] | torch.isnan(action).any()
            elif bool(torch.isnan(action).any()):
                raise GraphError(f"block '{self.name}' produced a NaN action for key '{key_str(self.out_key)}'")
        self.finish(frame, state, obs, action, held, emit, steps, start, local_last)

    def _calls(self, state: dict, masked: bool) -> tuple:
        """What an evaluation calls the agent through, the agent's state, the random stream and
        the dict holding the fit counters (:data:`COUNTERS`). On the masked engine: the agent's
        masked protocol (:mod:`hcgl_torch.engine.agents`) over ``state["agent"]``, a stream on
        the counters in ``state``, and ``state`` (where
        :meth:`~hcgl_torch.engine.masked_path.MaskedEngine._enter` moved them); otherwise the
        agent's own protocol and stream, and the block's buffers."""
        if masked:
            rng = CounterRNG(state["seeds"], self._rng.salt, state["rng"])
            return self.__dict__["_masked"], state["agent"], rng, state
        return AgentCalls(self.agent), None, None, self._buffers

    def finish(self, frame: Frame, state: dict, obs: Tensor, action: Tensor, held: Tensor | None, emit: Tensor,
               steps: Tensor, start: Tensor, local_last: Tensor) -> None:
        """The end of an evaluation (both engines): store the held action and the step
        bookkeeping, write the action and the alarm."""
        state["action"] = action
        if self._tracks_steps:
            state["held_for"] = held.masked_fill(emit, 0)
            state["prev_obs"] = where(emit, obs, state["prev_obs"])
        state["steps"] = steps.masked_fill(start, 0)
        state["need_start"] = (state["need_start"] | local_last) & ~start
        frame.write(self.out_key, action)
        frame.write(self.alarm_key, local_last)

    def _hold(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        """A pass in which no element is active: what :meth:`compute` does then, without its
        ops. Nothing starts, continues, stores, fits or acts; the action is held, the alarm is
        False, and only the steps since the held action was emitted advance."""
        for key in self.read_keys:
            frame.read(key)  # a missing input still fails here, not only on active passes
        if self._tracks_steps:
            state["held_for"] = state["held_for"] + cycle.live.to(torch.int64)
        frame.write(self.out_key, state["action"])
        frame.write(self.alarm_key, cycle.active)  # all False

    def transition_entries(self, frame: Frame, state: dict, obs: Tensor, r: Tensor, local_abs: Tensor | None,
                           sub_last: Tensor, held: Tensor | None, view: Callable[[Tensor], Tensor]) -> dict:
        """This cycle's transitions as ``[R, E, ...]`` tensors (``view`` reshapes a batch tensor),
        only the entries the agent reads (both engines)."""
        entries = {"reward": view(r), "last": view(sub_last)}
        if "absorbing" in self.agent.transition_keys:
            absorbing = frame.get(("terminated",))
            absorbing = absorbing.reshape(sub_last.shape) if absorbing is not None else torch.zeros_like(sub_last)
            entries["absorbing"] = view(absorbing if local_abs is None else absorbing | local_abs)
        if self._tracks_steps:
            entries.update(observation=view(state["prev_obs"]), action=view(state["action"]),
                           next_observation=view(obs), duration=view(held))
        return entries

    def _init_state(self, state: dict, obs: Tensor, batch: torch.Size) -> None:
        probe = self.agent.act(self._runs_view(obs), torch.zeros(self._runs_view(obs).shape[:2], dtype=torch.bool,
                                                                 device=obs.device)).reshape(*batch, -1)
        dev = obs.device
        state["prev_obs"] = torch.zeros_like(obs)
        state["action"] = torch.zeros_like(probe)
        state["steps"] = torch.zeros(batch, dtype=torch.int64, device=dev)
        state["held_for"] = torch.zeros(batch, dtype=torch.int64, device=dev)
        state["need_start"] = torch.zeros(batch, dtype=torch.bool, device=dev)
        state["ret"] = torch.zeros(batch, dtype=torch.float64, device=dev)
        state["disc"] = torch.ones(batch, dtype=torch.float64, device=dev)

    def _fit(self, calls: AgentCalls, st: dict | None, counters: dict, stores: Tensor, ends: Tensor,
             masked: bool) -> None:
        """Count toward each run's fit trigger; fit the due runs (frozen ones drop their batch)."""
        if self.episodes_per_fit is not None:
            since = counters["since_fit"] + ends.sum(-1)
            ready = since >= self.episodes_per_fit
        else:
            since = counters["since_fit"] + stores.sum(-1)
            ready = since >= self.steps_per_fit
        if masked or bool(ready.any()):
            frozen = self.frozen
            if isinstance(frozen, Tensor):  # per run: the frozen runs drop their batch
                fit, drop = ready & ~frozen, ready & frozen
            elif frozen:  # every run drops its batch
                fit, drop = None, ready.any().expand_as(ready)
            else:
                fit, drop = ready, None
            if fit is not None and (masked or fit is ready or bool(fit.any())):
                self._record_fit(calls.fit(st, fit))  # a compiled agent's fit returns no diagnostics
                counters["n_fits"] = counters["n_fits"] + fit.to(torch.int64)
            if drop is not None and (masked or bool(drop.any())):
                calls.clear(st, drop)
            since = since.masked_fill(ready, 0)
        counters["since_fit"] = since

    def _log_returns(self, state: dict, counters: dict, r: Tensor, cont: Tensor, ends: Tensor, any_end: bool) -> None:
        disc = state["disc"]
        ret = torch.where(cont, state["ret"] + disc * r.to(torch.float64), state["ret"])
        if self.agent.gamma != 1.0:  # an undiscounted return keeps disc = 1
            state["disc"] = torch.where(cont, disc * self.agent.gamma, disc)
        state["ret"] = ret
        if any_end:
            counters["returns_sum"] = counters["returns_sum"] + self._runs_view(torch.where(ends, ret, 0.0)).sum(-1)
            counters["returns_count"] = counters["returns_count"] + self._runs_view(ends).sum(-1)

    def describe(self) -> str:
        frozen = bool(self.frozen.any()) if isinstance(self.frozen, Tensor) else self.frozen
        return f"{type(self.agent).__name__} H={self.horizon}" + (" (frozen)" if frozen else "")
