"""Block base class and the alarm-gated hold wrapper.

A block reads ``in_keys`` and writes ``out_keys``. Inside a graph pass the data is a
:class:`~hcgl_torch.keys.Frame` (a flat dict of tensors) and every block's per-element
state is a plain dict of tensors, owned by the graph; in a tensordict the same state
lives under ``("hcgl", "blocks", <name>)``. Blocks never modify a tensor in place: they
bind new tensors, so a shallow copy of a state dict is a snapshot.
"""

from __future__ import annotations

from dataclasses import KW_ONLY, dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from hcgl_torch.keys import (
    FIRST,
    LAST,
    LIVE,
    Frame,
    NestedKey,
    as_keys,
    key_str,
    where,
    where_value,
)


class GraphError(ValueError):
    """A control graph is malformed, or a block met bad data at run time."""


@dataclass
class Pass:
    """What one graph pass shares between blocks.

    ``states``: block name -> state dict; ``prev_alarms``: alarm key -> bool ``[*batch]``
    of the previous cycle; ``reset_only``: every live element is at episode start (the
    runner's reset pass), so no transition can be stored; ``masked``: the masked engine's
    pass (learning blocks compute every element, without host syncs).
    """

    frame: Frame
    states: dict[str, dict]
    prev_alarms: dict[tuple[str, ...], Tensor]
    learning: bool | Tensor
    _: KW_ONLY
    reset_only: bool = False
    masked: bool = False


@dataclass
class Cycle:
    """Masks of one block evaluation, all bool ``[*batch]``.

    ``first``: reset semantics (env episode start, or a selector chain's first activation);
    ``last``: the env episode ended at this cycle; ``active``: the block is evaluated
    (elsewhere it holds); ``learning``: learning blocks store and fit (a bool for the whole
    batch, or a bool ``[*batch]`` mask: only those elements store, only their runs fit);
    ``prev_alarms``: alarm values of the previous cycle; ``live``: elements taking part in
    this pass at all; ``all_live``: a Python-level fact, every element of the batch is live;
    ``masked``: see :class:`Pass`; ``owner``: the pass itself (a selector runs its chains in it).
    """

    first: Tensor
    last: Tensor
    active: Tensor
    learning: bool | Tensor
    prev_alarms: dict = field(default_factory=dict)
    _: KW_ONLY
    any_first: bool = True
    live: Tensor | None = None
    reset_only: bool = False
    all_live: bool = False
    masked: bool = False
    owner: Pass | None = None

    def alarm(self, keys: list[tuple[str, ...]]) -> Tensor:
        """OR of the previous cycle's values of ``keys``."""
        return any_alarm(self.prev_alarms, keys)


def any_alarm(prev_alarms: dict, keys: list[tuple[str, ...]]) -> Tensor:
    """OR of the previous cycle's values of alarm ``keys``."""
    out = prev_alarms[keys[0]]
    for k in keys[1:]:
        out = out | prev_alarms[k]
    return out


class Block(TensorDictModuleBase):
    """Base class of all blocks.

    Parameters
    ----------
    name:
        unique block name (used in errors, state keys and logs).
    in_keys / out_keys:
        data edges: keys read from / written to the cycle data.
    alarm_keys:
        alarm edges (bool keys). With alarms, the block is evaluated only where one of them
        was True on the previous cycle, or at episode start/end, and holds its outputs
        elsewhere.
    """

    #: True for blocks that mask their own state and outputs (learning blocks, selectors).
    masks_itself: bool = False
    #: True for blocks with state of their own (besides held outputs).
    has_state: bool = False
    #: True for blocks whose pass has no host sync and no data-dependent shape, so a graph of
    #: such blocks can be compiled as one graph (``ControlGraph(compile_pass=True)``).
    sync_free: bool = False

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

    def init_state(self, frame: Frame) -> dict[str, Tensor]:
        """Initial per-element state for the batch of ``frame`` (blocks with ``has_state``)."""
        return {}

    def compute(self, frame: Frame, state: dict | None, cycle: Cycle) -> None:
        """Read inputs from ``frame``, write ``outputs`` for all elements, rebind entries of
        ``state``. Values where ``~cycle.active`` are discarded (held) by the wrapper."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line for diagrams and error messages."""
        return type(self).__name__

    # --------------------------------------------------------------- machinery
    @property
    def gated(self) -> bool:
        return bool(self.alarm_keys)

    def run(self, p: Pass, first: Tensor, last: Tensor, live: Tensor, *, any_first: bool, all_live: bool) -> None:
        """One evaluation with alarm gating and holds (the hold wrapper). Callers pass
        ``first`` already restricted to ``live`` (one op per pass, not one per block)."""
        if self.gated:
            # live & (first | last | alarm), without the terms the Python-level facts rule out
            active = any_alarm(p.prev_alarms, self.alarm_keys) | last
            if any_first:
                active = active | first
            if not all_live:
                active = active & live
        else:
            active = live
        cycle = Cycle(first, last, active, p.learning, p.prev_alarms, any_first=any_first, live=live,
                      reset_only=p.reset_only, all_live=all_live, masked=p.masked, owner=p)
        frame = p.frame
        if not (self.has_state or self.gated or self.masks_itself):
            self._compute_checked(frame, None, cycle)
            return
        state = p.states.get(self.name)
        if state is None:
            state = self._fresh_state(frame)
            p.states[self.name] = state
        elif any_first and not self.masks_itself:
            for k, v in self.init_state(frame).items():
                state[k] = where(cycle.first, v, state[k])
        if self.masks_itself:
            self._compute_checked(frame, state, cycle)
            return
        held = state["held"]
        if all_live and not self.gated:
            self._compute_checked(frame, state, cycle)
            for key in self.outputs:
                held[key] = frame[key]
            return
        old = dict(state)
        self._compute_checked(frame, state, cycle)
        for k, v in old.items():
            if k != "held":
                state[k] = where(active, state[k], v)
        for key in self.outputs:
            value = where_value(active, frame[key], held[key])
            frame.write(key, value)
            held[key] = value

    def _fresh_state(self, frame: Frame) -> dict:
        state = dict(self.init_state(frame))
        if not self.masks_itself:
            probe = Frame(frame.batch_size, frame.device)
            probe.update(frame)
            ones = torch.ones(frame.batch_size, dtype=torch.bool, device=frame.device)
            cycle = Cycle(ones, ~ones, ones, False, {k: ~ones for k in self.alarm_keys + self.reset_keys})
            self._compute_checked(probe, dict(state), cycle)
            state["held"] = {k: probe[k] for k in self.outputs}
        return state

    def _compute_checked(self, frame: Frame, state: dict | None, cycle: Cycle) -> None:
        try:
            self.compute(frame, state, cycle)
        except KeyError as err:
            missing = [key_str(k) for k in self.read_keys if not _readable(frame, k)]
            raise GraphError(
                f"block '{self.name}' could not read key(s) {missing or [str(err)]}: not written by any "
                f"earlier block nor provided by the environment"
            ) from err
        for key in self.outputs:
            if key not in frame:
                raise GraphError(f"block '{self.name}' did not write its output key '{key_str(key)}'")

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Evaluate this block alone on a tensordict carrying the runner's flags and state."""
        from hcgl_torch.graph import frame_state_from_td, write_back

        frame, state = frame_state_from_td(td)
        for k in self.alarm_keys + self.reset_keys:
            state["prev_alarms"].setdefault(k, torch.zeros(td.batch_size, dtype=torch.bool, device=td.device))
        p = Pass(frame, state["blocks"], state["prev_alarms"], learning=False)
        live = td.get(LIVE)
        self.run(p, td.get(FIRST) & live, td.get(LAST), live, any_first=True, all_live=False)
        write_back(td, frame, state, self.outputs)
        return td


def _readable(frame: Frame, key: tuple[str, ...]) -> bool:
    try:
        frame.read(key)
        return True
    except KeyError:
        return False


__all__ = ["Block", "Cycle", "GraphError", "Pass"]
