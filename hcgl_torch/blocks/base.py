"""Block base class and the alarm-gated hold wrapper.

A block reads ``in_keys`` from the cycle tensordict and writes ``out_keys``. Its
per-element state lives in the tensordict under ``("hcgl", "blocks", <name>)`` so that
the whole graph state is explicit, batched, resettable per element and saveable.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from hcgl_torch.keys import (
    BLOCK_STATE,
    FIRST,
    LAST,
    LIVE,
    PREV_ALARMS,
    NestedKey,
    as_keys,
    key_str,
    masked_assign,
    where,
)


class GraphError(ValueError):
    """A control graph is malformed, or a block met bad data at run time."""


@dataclass
class Cycle:
    """Masks of one pass over the graph, all bool ``[*batch]``.

    ``first``: reset semantics (env episode start, or a selector chain's first activation);
    ``last``: the env episode ended at this cycle; ``active``: the block is evaluated
    (elsewhere it holds); ``learning``: learning blocks store and fit.
    """

    first: Tensor
    last: Tensor
    active: Tensor
    learning: bool


class Block(TensorDictModuleBase):
    """Base class of all blocks.

    Parameters
    ----------
    name:
        unique block name (used in errors, state keys and logs).
    in_keys / out_keys:
        data edges: keys read from / written to the cycle tensordict.
    alarm_keys:
        alarm edges (bool keys). With alarms, the block is evaluated only where one of them
        was True on the previous cycle, or at episode start/end, and holds its outputs
        elsewhere.
    """

    #: True for blocks that mask their own state and outputs (learning blocks, selectors).
    masks_itself: bool = False

    def __init__(
        self,
        name: str,
        in_keys: list[NestedKey] | NestedKey,
        out_keys: list[NestedKey] | NestedKey,
        alarm_keys: list[NestedKey] | NestedKey | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(name, str) or not name:
            raise GraphError(f"block name must be a non-empty string, got {name!r}")
        self.name = name
        self.inputs = as_keys(in_keys)
        self.outputs = as_keys(out_keys)
        self.alarm_keys = as_keys(alarm_keys)
        # tensordict's own (normalised) form, for TensorDictSequential
        self.in_keys = list(self.inputs)
        self.out_keys = list(self.outputs)

    # --------------------------------------------------------------- subclass API
    @property
    def read_keys(self) -> list[tuple[str, ...]]:
        """Every key read in the same cycle (data and reward edges): orders the graph."""
        return list(self.inputs)

    @property
    def reset_keys(self) -> list[tuple[str, ...]]:
        """Alarm keys read (previous cycle) that do not gate the block (e.g. accumulator resets)."""
        return []

    def init_state(self, td: TensorDictBase) -> dict[str, Tensor]:
        """Initial per-element state for the batch of ``td`` (empty for stateless blocks)."""
        return {}

    def compute(self, td: TensorDictBase, state: TensorDictBase, cycle: Cycle) -> None:
        """Read inputs from ``td``, write ``out_keys`` into ``td`` for all elements, and
        update ``state`` in place. Values where ``~cycle.active`` are discarded (held)."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line for diagrams and error messages."""
        return type(self).__name__

    # --------------------------------------------------------------- machinery
    @property
    def gated(self) -> bool:
        return bool(self.alarm_keys)

    @property
    def stateful(self) -> bool:
        return self.gated or self._has_state

    _has_state: bool = False

    def prev_alarm(self, td: TensorDictBase, keys: list[tuple[str, ...]]) -> Tensor:
        """OR of the previous cycle's values of ``keys``."""
        prev = td.get(PREV_ALARMS)
        out = None
        for key in keys:
            v = prev.get(key_str(key))
            out = v if out is None else out | v
        return out

    def run(self, td: TensorDictBase, first: Tensor, last: Tensor, live: Tensor, learning: bool) -> None:
        """One evaluation with alarm gating and holds (the hold wrapper)."""
        if self.gated:
            active = live & (first | last | self.prev_alarm(td, self.alarm_keys))
        else:
            active = live
        cycle = Cycle(first=first & live, last=last, active=active, learning=learning)
        if not self.stateful and not self.masks_itself:
            self._compute_checked(td, None, cycle)
            return
        skey = (*BLOCK_STATE, self.name)
        state = td.get(skey, None)
        if state is None:
            state = self._fresh_state(td)
            td.set(skey, state)
        elif not self.masks_itself:
            # reset semantics where first: state starts from its initial value
            masked_assign(state, cycle.first, TensorDict(self.init_state(td), batch_size=td.batch_size))
        if self.masks_itself:
            self._compute_checked(td, state, cycle)
            return
        old = state.clone()
        self._compute_checked(td, state, cycle)
        masked_assign(state, ~active, old)
        held = state.get("held")
        for key in self.outputs:
            value = where(active, td.get(key), held.get(key_str(key)))
            td.set(key, value)
            held.set(key_str(key), value)

    def _fresh_state(self, td: TensorDictBase) -> TensorDictBase:
        state = TensorDict(self.init_state(td), batch_size=td.batch_size, device=td.device)
        if not self.masks_itself:
            state.set("held", TensorDict({}, batch_size=td.batch_size, device=td.device))
            probe = td.clone(recurse=False)
            cycle = Cycle(*(torch.ones(td.batch_size, dtype=torch.bool, device=td.device),) * 3, False)
            self._compute_checked(probe, state.clone(), cycle)
            for key in self.outputs:
                state.get("held").set(key_str(key), torch.zeros_like(probe.get(key)))
        return state

    def _compute_checked(self, td: TensorDictBase, state: TensorDictBase | None, cycle: Cycle) -> None:
        try:
            self.compute(td, state, cycle)
        except KeyError as err:
            missing = [key_str(k) for k in self.read_keys if td.get(k, None) is None]
            raise GraphError(
                f"block '{self.name}' could not read key(s) {missing or err}: not written by any "
                f"earlier block nor provided by the environment"
            ) from err
        for key in self.outputs:
            if td.get(key, None) is None:
                raise GraphError(f"block '{self.name}' did not write its output key '{key_str(key)}'")

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Evaluate the block on a cycle tensordict carrying the runner's flags."""
        self.run(td, td.get(FIRST), td.get(LAST), td.get(LIVE), learning=False)
        return td
