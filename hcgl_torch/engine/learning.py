"""A learning block's state hand-over to the masked engine.

The block's evaluation is :meth:`hcgl_torch.blocks.learning.LearningBlock.compute` on both
paths; on the masked one (``cycle.masked``) it computes every element under masks and calls
its agent's masked protocol (:mod:`hcgl_torch.engine.agents`). While an engine call runs,
the block's fit counters and its random stream's counters live in the block's graph state
(:meth:`MaskedLearning.enter` / :meth:`MaskedLearning.exit`).
"""

from __future__ import annotations

import torch

from hcgl_torch.blocks.learning import COUNTERS, LearningBlock
from hcgl_torch.engine.agents import MaskedAgent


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
