"""The learning block's evaluation in the masked engine: every element, every cycle, no host sync.

:meth:`MaskedLearning.compute` is :meth:`hcgl_torch.blocks.learning.LearningBlock.compute`
with its skips (``bool(mask.any())``) removed and the agent calls replaced by the masked
agent's (:mod:`hcgl_torch.engine.agents`). The order within the evaluation is the same:
store, fit the runs that are due, log returns, start sub-episodes, act. The block's fit
counters and its random stream's counters live in the block's graph state while an engine
call runs (:meth:`enter` / :meth:`exit`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.blocks.base import Cycle
from hcgl_torch.blocks.learning import LearningBlock
from hcgl_torch.engine.agents import MaskedAgent
from hcgl_torch.keys import Frame, flat_cat, where
from hcgl_torch.rng import CounterRNG

COUNTERS = ("n_fits", "since_fit", "returns_sum", "returns_count")


class MaskedLearning:
    """A :class:`~hcgl_torch.blocks.learning.LearningBlock` driven by the masked engine.

    :param block: the block.
    :param agent: its agent's masked protocol.
    """

    def __init__(self, block: LearningBlock, agent: MaskedAgent) -> None:
        self.block, self.agent = block, agent

    def enter(self, state: dict) -> None:
        """Move the agent's statistics, the fit counters and the stream counters into the
        block's graph ``state`` (after the engine call's first, eager pass)."""
        b = self.block
        state["agent"] = self.agent.enter()
        state["rng"] = b._rng.counter.clone()
        state["seeds"] = b._rng.seeds.clone()  # an input of the compiled cycle, not a constant in it
        for k in COUNTERS:
            state[k] = getattr(b, k).clone()
        state["nan"] = torch.zeros((), dtype=torch.bool)
        b.__dict__["_masked"] = self

    def exit(self, state: dict) -> None:
        """Write everything :meth:`enter` moved back into the block and its agent."""
        b = self.block
        self.agent.exit(state.pop("agent"))
        b._rng.counter = state.pop("rng")
        b._rng._keys = None  # its key cache belonged to the old counters
        state.pop("seeds")
        for k in COUNTERS:
            getattr(b, k).copy_(state.pop(k))
        state.pop("nan")
        b.__dict__.pop("_masked", None)

    def lend(self, state: dict) -> None:
        """Copy the fit counters and the agent's parameters into the block and agent (for a
        host hook between cycles: what :func:`~hcgl_torch.run_logging.learn_snapshot`
        reads); the agent's fit statistics stay in ``state`` (GPOMDP's per-step table alone
        is ``[R, horizon, 2 d + 1]``, which :meth:`exit` and :meth:`enter` would convert)."""
        b = self.block
        for k in COUNTERS:
            getattr(b, k).copy_(state[k])
        for k, p in self.agent._params().items():
            p.data.copy_(state["agent"][k])

    def take_back(self, state: dict) -> None:
        """Read what a hook may have changed since :meth:`lend` (the counters, the parameters)."""
        b = self.block
        for k in COUNTERS:
            state[k] = getattr(b, k).clone()
        for k, p in self.agent._params().items():
            state["agent"][k] = p.detach().clone()

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        b, ag = self.block, self.agent
        batch = frame.batch_size
        nb = len(batch)

        def view(x: Tensor) -> Tensor:
            return x.reshape(b._runs, -1, *x.shape[nb:])

        obs = flat_cat([frame.read(k) for k in b.inputs], batch)
        st = state["agent"]
        rng = CounterRNG(state["seeds"], b._rng.salt, state["rng"])
        active, first, last = cycle.active, cycle.first, cycle.last
        need_start = state["need_start"]
        held = state["held_for"] + cycle.live.to(torch.int64) if b._tracks_steps else None
        if cycle.reset_only:
            start = active
            local_last = torch.zeros_like(start)
            emit, ends = start, None
            steps = state["steps"]
        else:
            r = b._reward(frame).reshape(batch)
            start = active & (first | (need_start & ~last))
            cont = active & ~(first | need_start)
            steps = state["steps"] + cont.to(torch.int64)
            local_abs, local_last = b.local_ends(obs, cont, steps, batch)
            sub_last = last | local_last
            ends = cont & sub_last
            learning = cycle.learning
            if learning is not False:
                stores, fits = (cont, ends) if learning is True else (cont & learning, ends & learning)
                tr = b.transition_entries(frame, state, obs, r, local_abs, sub_last, held, view)
                ag.store(st, tr, view(stores))
                self._fit(state, st, view(stores), view(fits))
            self._log_returns(state, r, cont, ends, view)
            emit = start | (cont & ~last)
        restart = start if ends is None else start | ends
        state["ret"] = state["ret"].masked_fill(restart, 0.0)
        state["disc"] = state["disc"].masked_fill(restart, 1.0)
        ag.start(st, view(obs), view(start), rng)
        new_action = ag.act(st, view(obs), view(emit), rng).reshape(*batch, -1)
        action = where(emit, new_action.to(state["action"].dtype), state["action"])
        state["rng"] = rng.counter
        if b.check_nan:
            state["nan"] = state["nan"] | torch.isnan(action).any()
        b.finish(frame, state, obs, action, held, emit, steps, start, local_last)

    def _fit(self, state: dict, st: dict, stores: Tensor, ends: Tensor) -> None:
        """Count toward each run's fit trigger; fit the due runs (frozen ones drop their batch)."""
        b = self.block
        if b.episodes_per_fit is not None:
            since = state["since_fit"] + ends.sum(-1)
            ready = since >= b.episodes_per_fit
        else:
            since = state["since_fit"] + stores.sum(-1)
            ready = since >= b.steps_per_fit
        frozen = b.frozen
        if isinstance(frozen, Tensor):
            fit, drop = ready & ~frozen, ready & frozen
        elif not frozen:
            fit, drop = ready, None
        else:  # the event-driven block then clears every run's statistics
            fit, drop = None, ready.any().expand_as(ready)
        if fit is not None:
            info = self.agent.fit(st, fit)  # a host-side agent's diagnostics (the others' fits return none)
            if info:
                b._record_fit(info)
            state["n_fits"] = state["n_fits"] + fit.to(torch.int64)
        if drop is not None:
            self.agent.clear(st, drop)
        state["since_fit"] = since.masked_fill(ready, 0)

    def _log_returns(self, state: dict, r: Tensor, cont: Tensor, ends: Tensor, view) -> None:  # noqa: ANN001
        disc = state["disc"]
        ret = torch.where(cont, state["ret"] + disc * r.to(torch.float64), state["ret"])
        if self.block.agent.gamma != 1.0:
            state["disc"] = torch.where(cont, disc * self.block.agent.gamma, disc)
        state["ret"] = ret
        state["returns_sum"] = state["returns_sum"] + view(torch.where(ends, ret, 0.0)).sum(-1)
        state["returns_count"] = state["returns_count"] + view(ends).sum(-1)
