"""The agent calls of a learning block's evaluation
(:meth:`~hcgl_torch.blocks.learning.LearningBlock.compute`): :class:`AgentCalls` on the
event-driven path (the agent's own protocol), :class:`MaskedAgent` on the masked one.

The masked engine (:mod:`hcgl_torch.engine.masked_path`) keeps every tensor an agent updates in
its own state dict ``st`` and calls the agent on the whole ``[R, E]`` batch every cycle, with
masks where the Runner gathers rows (``nonzero``) or skips calls (``mask.any()``). An agent in
the one agent form (:class:`~hcgl_torch.agents.state.StateAgent`) runs as it is
(:class:`StateAgentAdapter`, with its layout fixed: ``N + 1`` slots per run, GPOMDP's per-step
sums a ``[R, T, k d + 1]`` table); its fit is computed on cycles where some run is due
(:func:`run_if`) and applied where the run is due (``torch.where``). Any other agent runs on
the host (:class:`HostAgentAdapter`). A run's numbers are those of the Runner up to float
rounding (sums over more, zero-padded slots reduce in another order). A buffer that would
overflow sets ``st["overflow"]``, which the engine checks.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.state import Layout, StateAgent, run_if
from hcgl_torch.rng import CounterRNG, RunRNG

__all__ = ["AgentCalls", "HostAgentAdapter", "MaskedAgent", "StateAgentAdapter", "masked_agent", "run_if"]


class AgentCalls:
    """The agent calls of a learning block's evaluation, ``start / act / store / fit / clear``
    over an agent state ``st``, here the agent's own protocol (``st`` unused, the agent draws
    from its own stream): the event-driven path. The masked engine's protocols
    (:class:`MaskedAgent`) take the same calls.

    :param agent: the agent.
    """

    __slots__ = ("agent",)

    def __init__(self, agent: Agent) -> None:
        self.agent = agent

    def start(self, st: dict | None, obs: Tensor, mask: Tensor, rng: object) -> None:
        self.agent.start_episode(obs, mask)

    def act(self, st: dict | None, obs: Tensor, mask: Tensor, rng: object) -> Tensor:
        return self.agent.act(obs, mask)

    def store(self, st: dict | None, tr: dict, mask: Tensor) -> None:
        self.agent.store(TensorDict(tr, batch_size=mask.shape), mask)

    def fit(self, st: dict | None, run_mask: Tensor) -> dict[str, Tensor] | None:
        return self.agent.fit(run_mask)

    def clear(self, st: dict | None, runs: Tensor) -> None:
        self.agent.clear(runs)


class MaskedAgent(AgentCalls):
    """An agent's protocol in the masked engine for one engine call (``envs`` elements per run):
    the calls of :class:`AgentCalls` on the state dict ``st`` the engine keeps in the block's
    graph state, and the state's hand-over.

    :param agent: the agent; between engine calls it is the usual agent.
    :param envs: E.
    :param steps: the longest segment a sub-episode can have (GPOMDP's ``T``).
    :param segments: the most sub-episodes a fit batch can hold (``N``).
    """

    def __init__(self, agent: Agent, envs: int, steps: int, segments: int) -> None:
        super().__init__(agent)
        self.runs, self.envs = agent.runs, int(envs)
        self.steps, self.slots = int(steps), int(segments)

    def _params(self) -> dict[str, Tensor]:
        """The learned parameters (``nn.Parameter`` s of the agent) held in ``st``, by key."""
        return {}

    def buffers(self) -> tuple[str, ...]:
        """The state entries that only :meth:`store` and :meth:`fit` read or write (not
        :meth:`start` or :meth:`act`): the engine keeps them out of its reset pass."""
        return ()

    def enter(self) -> dict[str, Tensor]:
        """The agent's part of the engine's state (with an ``overflow`` flag)."""
        return {"overflow": torch.zeros((), dtype=torch.bool)}

    def exit(self, st: dict[str, Tensor]) -> None:
        """Hand ``st`` back to the agent."""


class StateAgentAdapter(MaskedAgent):
    """The masked protocol of a :class:`~hcgl_torch.agents.state.StateAgent`: its own
    methods, called on the engine's state dict with the agent's layout fixed
    (``Layout(slots=N, steps=T)``) while an engine call runs."""

    def __init__(self, agent: StateAgent, envs: int, steps: int, segments: int) -> None:  # noqa: D107
        super().__init__(agent, envs, steps, segments)
        self._fit_writes = tuple(agent.param_keys())
        self.layout = Layout(slots=self.slots, steps=self.steps)

    def _params(self) -> dict[str, Tensor]:
        return self.agent.param_keys()

    def buffers(self) -> tuple[str, ...]:
        return self.agent.buffer_keys

    def enter(self) -> dict[str, Tensor]:
        a = self.agent
        st = a.relayout(a.state, self.layout)
        a.layout = self.layout
        st.update({k: p.detach().clone() for k, p in self._params().items()})
        return {**st, **super().enter()}

    def exit(self, st: dict[str, Tensor]) -> None:
        a = self.agent
        for k, p in self._params().items():
            p.data.copy_(st[k])
        stats = {k: v for k, v in st.items() if k not in self._fit_writes and k != "overflow"}  # keys may change
        a.state = a.relayout(stats, Layout())
        a.layout = Layout()

    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: CounterRNG) -> None:
        self.agent.start_s(st, obs, mask, rng)

    def act(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        return self.agent.act_s(st, obs, mask, rng)

    def store(self, st: dict, tr: dict, mask: Tensor) -> None:
        self.agent.store_s(st, tr, mask)

    def fit(self, st: dict, run_mask: Tensor) -> None:
        """The agent's update, computed only on cycles where some run is due (:func:`run_if`),
        then :meth:`~hcgl_torch.agents.state.StateAgent.after_fit_s`."""
        def unchanged(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return {k: st[k].clone() for k in self._fit_writes}

        def update(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            new = self.agent.update_s(st, run_mask)
            return {k: new[k].contiguous() for k in self._fit_writes}

        st.update(run_if(run_mask.any(), update, unchanged, (st, run_mask)))
        self.agent.after_fit_s(st, run_mask)

    def clear(self, st: dict, runs: Tensor) -> None:
        self.agent.clear_s(st, runs)


class HostAgentAdapter(MaskedAgent):
    """An agent that runs on the host (SB3 and TorchRL deep agents, and any agent not in the
    one agent form): its own protocol, called as on the Runner (skipped where its mask is
    empty), outside the compiled code. Under ``torch.compile`` each call is a graph break
    (:func:`torch.compiler.disable`): the blocks before and after it stay compiled, in
    segments. Ahead-of-time export takes one graph, so ``compile="aot"`` refuses it.

    Its random stream is the block's: the counters the engine holds are handed to the
    agent's :class:`~hcgl_torch.rng.RunRNG` for the call and read back after it. Its
    parameters and everything else stay in the agent."""

    def _on_stream(self, rng: CounterRNG, call: Callable, *args: object) -> object:
        """``call(*args)`` with the engine's stream counters lent to the agent's stream, read back after."""
        self.agent.rng.counter = rng.counter.clone()
        self.agent.rng._keys = None  # its key cache belonged to other counters
        out = call(*args)
        rng.counter = self.agent.rng.counter.clone()
        return out

    @torch.compiler.disable
    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: CounterRNG) -> None:
        if bool(mask.any()):
            self._on_stream(rng, self.agent.start_episode, obs, mask)

    @torch.compiler.disable
    def act(self, st: dict, obs: Tensor, mask: Tensor, rng: CounterRNG) -> Tensor:
        if not bool(mask.any()):  # nobody uses it: the Runner would not have asked
            return torch.zeros(*mask.shape, self.agent.action_dim, dtype=self.agent.dtype)
        return self._on_stream(rng, self.agent.act, obs, mask)

    @torch.compiler.disable
    def store(self, st: dict, tr: dict, mask: Tensor) -> None:
        if bool(mask.any()):
            super().store(st, tr, mask)

    @torch.compiler.disable
    def fit(self, st: dict, run_mask: Tensor) -> dict[str, Tensor] | None:
        """The agent's fit of the runs in ``run_mask``; its diagnostics, for the block's log."""
        return super().fit(st, run_mask) if bool(run_mask.any()) else None

    @torch.compiler.disable
    def clear(self, st: dict, runs: Tensor) -> None:
        if bool(runs.any()):
            super().clear(st, runs)


def masked_agent(agent: Agent, envs: int, steps: int, segments: int) -> MaskedAgent:
    """The masked protocol of ``agent``: its own methods over the engine's state for an agent
    in the one agent form, its host-side protocol otherwise."""
    if isinstance(agent, StateAgent):
        return StateAgentAdapter(agent, envs, steps, segments)
    return HostAgentAdapter(agent, envs, steps, segments)
