"""The one agent form: an agent written once over a state dict that the engine owns.

A :class:`StateAgent` keeps its per-run and per-element statistics as the tensors of one dict
``st`` (:attr:`StateAgent.state` between engine calls) and its learned parameters as
``nn.Parameter`` s, seen by its methods as ``st[key]`` (:meth:`StateAgent.param_keys`). Its
``start_s / act_s / store_s / update_s / after_fit_s / clear_s`` are written once over ``st``;
both engines call them:

* the event-driven :class:`~hcgl_torch.runner.Runner` through the agent protocol of
  :class:`~hcgl_torch.agents.base.Agent` (``start_episode``, ``act``, ``store``, ``fit``,
  ``clear``), which this class derives from them, with ``st`` in the growing
  :class:`Layout` (buffers grow on the host, a fit gathers the fitting runs' rows);
* the masked engine on the whole ``[R, E]`` batch every cycle, eagerly or compiled, with
  ``st`` in a fixed layout (``N + 1`` slots per run, a dense per-step table).

Where the layouts differ (how a buffer is written, which rows a fit computes), the agent
asks its :attr:`StateAgent.layout`; the formulas are written once. Work skipped where a mask
is empty goes through :func:`run_if`: a host branch eagerly, a traced cond when compiled.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from hcgl_torch.agents.base import Agent
from hcgl_torch.rng import CounterRNG, RunRNG

#: a fixed-layout fit computes only the fitting runs' rows when at most this many runs fit in a cycle
FIT_ROWS = 4
#: a draw computes only the drawing elements' rows when at most this many draw in a cycle
#: (:func:`normal_where`)
START_DRAWS = 8


class Layout(NamedTuple):
    """How an agent's growing statistics are laid out.

    :param slots: ``None``: buffers grow on the host as needed (the Runner); ``N``: ``N + 1``
        fixed slots per run, kept as ``[R (N + 1), ...]`` rows (slot ``N`` takes the writes of
        elements that write nothing; a write past it sets ``st["overflow"]``).
    :param steps: ``None``: per-step statistics as growing rows; ``T``: a dense ``[R, T, ...]`` table.
    """

    slots: int | None = None
    steps: int | None = None

    @property
    def fixed(self) -> bool:
        """Fixed shapes (the masked engine): no host sync, no growth."""
        return self.slots is not None

    def valid(self, count: Tensor, do: Tensor) -> Tensor:
        """Fixed layout: ``[R, N + 1]``, the slots below ``count [R]`` of the runs in ``do [R]``."""
        return (torch.arange(self.slots + 1).unsqueeze(0) < count.unsqueeze(1)) & do.unsqueeze(1)

    def slots_of(self, buf: Tensor) -> Tensor:
        """A slot buffer's ``[R, C, ...]`` view (in the fixed layout from its ``[R (N + 1), ...]`` rows)."""
        return buf.reshape(-1, self.slots + 1, *buf.shape[1:]) if self.fixed else buf


GROWING = Layout()


class StateAgent(Agent):
    """An agent whose statistics are one dict of tensors, its methods written once over it.

    Subclasses give :meth:`param_keys`, :meth:`init_state` and the ``*_s`` methods; the agent
    protocol the Runner drives is derived here. Between engine calls :attr:`state` holds the
    statistics in the growing layout.
    """

    #: state entries with a slot dim (dim 1) that :attr:`Layout.slots` sizes
    slot_keys: tuple[str, ...] = ()
    #: state entries only ``store_s`` and the fit read or write (kept out of the masked reset pass)
    buffer_keys: tuple[str, ...] = ()
    #: the layout the ``*_s`` methods see ``st`` in
    layout: Layout = GROWING
    #: a fit first calls :meth:`cut_s` (the Runner only: the masked engine refuses it)
    fit_partial: bool = False

    def __init__(self, runs: int = 1, gamma: float = 1.0, dtype: torch.dtype | None = None) -> None:
        super().__init__(runs, gamma, dtype)
        self.state: dict[str, Tensor] = {}

    # ------------------------------------------------------------------ to override
    def param_keys(self) -> dict[str, nn.Parameter]:
        """The learned parameters by state key (what a fit writes)."""
        raise NotImplementedError

    def init_state(self, envs: int) -> dict[str, Tensor]:
        """The statistics of ``envs`` elements per run, in :attr:`layout` (the growing one)."""
        raise NotImplementedError

    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        """Elements in ``mask [R, E]`` start a sub-episode."""

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        """Actions ``[R, E, action_dim]`` (those of the elements in ``mask`` are used)."""
        raise NotImplementedError

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        """Accumulate the transitions ``tr`` (``[R, E, ...]`` entries) of the elements in ``mask``."""
        raise NotImplementedError

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """The new values of the parameters (:meth:`param_keys`): the runs in ``run_mask [R]``
        updated, the others unchanged; diagnostics ``[R]`` as ``"info/<name>"`` entries (in the
        growing layout only). A pure function of ``st``."""
        raise NotImplementedError

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        """Drop the batches of the runs in ``run_mask``."""
        raise NotImplementedError

    def clear_s(self, st: dict, runs: Tensor) -> None:
        """Drop what the runs in ``runs [R]`` stored since their last fit."""
        raise NotImplementedError

    def cut_s(self, st: dict, run_mask: Tensor) -> None:
        """With :attr:`fit_partial`, before a fit: the in-flight sub-episodes of the runs in
        ``run_mask`` join this batch as they are and continue afresh (default: nothing)."""

    def relayout(self, st: dict, layout: Layout) -> dict[str, Tensor]:
        """``st`` in ``layout``: to a fixed one, the slot buffers padded or cut to ``N + 1``
        slots (the cut tail must be unused) as rows; to the growing one, back to ``[R, C, ...]``."""
        out = dict(st)
        for k in self.slot_keys:
            buf = self.layout.slots_of(st[k])
            if layout.fixed:
                n, have = layout.slots + 1, buf.shape[1]
                buf = grow_slots(buf, n - have) if have < n else buf[:, :n].clone()
                buf = buf.reshape(-1, *buf.shape[2:])
            out[k] = buf
        return out

    # ------------------------------------------------------------------ the derived protocol
    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        policy_dim = getattr(getattr(self, "policy", None), "action_dim", action_dim)  # a policy that has one
        if action_dim != policy_dim:
            raise ValueError(f"{type(self).__name__}: action_dim {action_dim} != policy's {policy_dim}")
        super().setup(obs_dim, action_dim, envs, rng)
        self.layout = GROWING
        self.state = self.init_state(envs)

    def _open(self) -> dict[str, Tensor]:
        """The state with the parameters, for one call of a ``*_s`` method."""
        return {**self.state, **{k: p.detach() for k, p in self.param_keys().items()}}

    def _close(self, st: dict) -> None:
        self.state = {k: st[k] for k in self.state}

    def _call(self, method: Callable, *args: object) -> object:
        """``method(st, *args)`` on the state opened with the parameters, the state kept after."""
        st = self._open()
        out = method(st, *args)
        self._close(st)
        return out

    def _mask(self, mask: Tensor) -> Tensor:
        return mask.reshape(self.runs, self.envs).to(torch.bool)

    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        self._call(self.start_s, obs, self._mask(mask), self.rng)

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        mask = torch.ones(self.runs, self.envs, dtype=torch.bool) if mask is None else self._mask(mask)
        return self._call(self.act_s, obs, mask, self.rng)

    def store(self, transition, mask: Tensor) -> None:  # noqa: ANN001
        self._call(self.store_s, {k: transition[k] for k in self.transition_keys}, self._mask(mask))

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        """Update the runs in ``run_mask`` (:meth:`update_s` where one is due). Diagnostics are
        ``[R]``: NaN for runs that did not update."""
        run_mask = run_mask.reshape(self.runs).to(torch.bool)
        st, info = self._open(), {}
        if self.fit_partial:
            self.cut_s(st, run_mask)
        if bool(run_mask.any()):
            new = self.update_s(st, run_mask)
            for k, p in self.param_keys().items():
                if k in new:
                    p.data.copy_(new[k])
            info = {k[len("info/"):]: v for k, v in new.items() if k.startswith("info/")}
        self.after_fit_s(st, run_mask)
        self._close(st)
        return info

    def clear(self, runs: Tensor | None = None) -> None:
        if not self.state:
            return
        runs = torch.ones(self.runs, dtype=torch.bool) if runs is None else runs.reshape(self.runs).to(torch.bool)
        self._call(self.clear_s, runs)


# ---------------------------------------------------------------------- helpers
def run_if(pred: Tensor, then: Callable, otherwise: Callable, operands: tuple) -> object:
    """``then(*operands)`` if ``pred`` (a bool tensor) holds, else ``otherwise(*operands)``:
    :func:`~hcgl_torch.engine.traced_cond.traced_cond` when compiled (``torch.export``; under
    ``torch.compile`` it is ``torch.cond``; both branches return new tensors of the same
    layout), a host branch eagerly."""
    if torch.compiler.is_compiling():
        from hcgl_torch.engine.traced_cond import traced_cond

        return traced_cond(pred, then, otherwise, operands)
    return then(*operands) if bool(pred) else otherwise(*operands)


def grow_slots(buf: Tensor, extra: int) -> Tensor:
    """``buf [R, C, ...]`` with ``extra`` zero slots appended along dim 1."""
    return torch.cat([buf, buf.new_zeros(buf.shape[0], extra, *buf.shape[2:])], 1)


def pick_rows(mask: Tensor, k: int, n: int) -> tuple[Tensor, Tensor]:
    """The indices of the first ``k`` set entries of ``mask [n]`` (``n`` where fewer are set:
    no row) and the same clamped to valid rows, for a fixed-size gather."""
    pick = torch.nonzero_static(mask, size=k, fill_value=n).squeeze(1)
    return pick, pick.clamp(max=n - 1)


def put_rows(base: Tensor, pick: Tensor, values: Tensor) -> Tensor:
    """``base [n, ...]`` with rows ``pick`` (:func:`pick_rows`) replaced by ``values``; the
    filler index ``n`` writes a dropped extra row."""
    n = base.shape[0]
    return torch.cat([base, base.new_zeros(1, *base.shape[1:])]).index_copy(0, pick, values.to(base.dtype))[:n]


def append_slots(st: dict, layout: Layout, end: Tensor, count: str, values: dict[str, Tensor], *,
                 in_place: bool = False) -> bool:
    """Append ``values`` (``[R, E, ...]`` entries) of the elements in ``end [R, E]`` to their runs'
    slot buffers ``st[key]`` from slot ``st[count]`` on (several elements of a run take
    consecutive slots, lowest index first) and add them to ``st[count]``. Growing layout: written by
    index, the buffers grown on the host (at least doubled, to at least 8 slots); ``False`` where
    no element ends.
    Fixed: the buffers ``[R (N + 1), ...]`` (a run's ``N + 1`` slots as consecutive rows) get
    the values by ``index_put`` on those rows, the other elements' writes going to slot ``N`` as
    zeros (the same for all of them: deterministic); a write past slot ``N - 1`` sets
    ``st["overflow"]``. ``in_place``: written into the buffers (which the engine then does not
    copy every cycle), only for buffers that ``store_s`` alone writes: the reset pass runs in a
    cond branch, which may not write its inputs."""
    if not layout.fixed:
        r_idx, e_idx = end.nonzero(as_tuple=True)
        if r_idx.numel() == 0:
            return False
    pos = st[count].unsqueeze(1) + end.to(torch.int64).cumsum(1) - 1
    if layout.fixed:
        (R, E), slots = end.shape, layout.slots
        st["overflow"] = st["overflow"] | (end & (pos >= slots)).any()
        slot = torch.where(end, pos.clamp(max=slots - 1), slots)  # slot N: discarded
        # rows rather than a scatter along a slot dim: AOTInductor vectorised that scatter, and
        # the values' computation fused into it, over a run's E elements (5 lanes of 8, with
        # gathers along every feature)
        rows = (torch.arange(R).unsqueeze(1) * (slots + 1) + slot).reshape(-1)
        for key, v in values.items():
            buf = st[key]
            keep = end.reshape(R * E, *([1] * (buf.dim() - 1)))
            v = torch.where(keep, v.reshape(R * E, *buf.shape[1:]), 0).to(buf.dtype)
            st[key] = buf.index_put_((rows,), v) if in_place else buf.index_put((rows,), v)
    else:
        slot = pos[r_idx, e_idx]
        need, cap = int(slot.max()) + 1, st[next(iter(values))].shape[1]
        if need > cap:
            for key in values:
                st[key] = grow_slots(st[key], max(need, 2 * cap, 8) - cap)
        for key, v in values.items():
            st[key][r_idx, slot] = v[r_idx, e_idx].to(st[key].dtype)
    st[count] = st[count] + end.sum(1)
    return True


def fit_rows(run_mask: Tensor, reads: dict[str, Tensor], fn: Callable, view: Callable | None = None
             ) -> dict[str, Tensor]:
    """``fn(sub, due)`` for the runs in ``run_mask [R]`` without a host sync: on their rows alone
    where at most :data:`FIT_ROWS` are set (most fit cycles, once runs go at their own pace),
    on every run's otherwise (a fit computes over ``[rows, N + 1, ...]``). ``sub`` holds the
    entries ``[R, ...]`` of ``view(reads)`` on those rows (``view``, if given, is applied
    inside the branches: dynamo failed on a cond over views of buffers written in place), ``due``
    which of them are in ``run_mask``; ``fn`` returns ``[rows, ...]`` entries. The runs not
    computed keep the entry of the same name in ``reads`` (zero where there is none)."""
    R = run_mask.shape[0]
    k = min(FIT_ROWS, R)

    def every(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
        return fn(view(reads) if view else reads, run_mask)

    def few(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
        pick, rows = pick_rows(run_mask, k, R)
        sub = {key: v.index_select(0, rows) for key, v in (view(reads) if view else reads).items()}
        out = fn(sub, run_mask.index_select(0, rows) & (pick < R))
        return {key: put_rows(reads[key] if key in reads else v.new_zeros(R, *v.shape[1:]), pick, v)
                for key, v in out.items()}

    return run_if(run_mask.sum() > k, every, few, (reads, run_mask))


def normal_where(base: Tensor, loc: Tensor, scale: Tensor, mask: Tensor, rng: RunRNG, shape: tuple[int, int, int],
                 index_hashes: Tensor) -> Tensor:
    """``base [R, E, d]`` with the rows of the elements in ``mask [R, E]`` replaced by ``loc +
    scale * z``, ``z`` those rows of ``rng.normal(shape, mask.any(1))``; ``rng`` advances as
    that draw would. ``loc``: ``[R, E, d]`` or ``[R, 1, d]``; ``scale``: ``[R, d]``; z in
    ``loc``'s dtype, the result in ``base``'s.

    Where no element draws, nothing is computed; where at most :data:`START_DRAWS` do, only
    their rows (:meth:`~hcgl_torch.rng.RunRNG.normal_at`, the same numbers). ``shape`` and
    ``index_hashes`` (:meth:`~hcgl_torch.rng.RunRNG.row_index_hashes` of ``shape``, made once
    outside the traced code) come from the caller: export passes a tensor's sizes to a nested
    cond as ints it cannot name, and a table computed in the cycle is inlined into every number."""
    R, E, d = shape
    n, k, salt = R * E, min(START_DRAWS, R * E), rng.salt

    def rows_of(element: Tensor, mask: Tensor, seeds: Tensor, counter: Tensor, key: Tensor,
                loc: Tensor, scale: Tensor) -> Tensor:
        rows, cols = element // E, element % E
        z = CounterRNG(seeds, salt, counter).normal_at(shape, rows, cols, mask.any(1), dtype=loc.dtype, key=key,
                                                      index_hashes=index_hashes)
        return loc[rows, cols if loc.shape[1] > 1 else torch.zeros_like(cols)] + scale[rows] * z

    def every(base: Tensor, *operands: Tensor) -> Tensor:
        new = rows_of(torch.arange(n), *operands).reshape(R, E, d)
        return torch.where(operands[0].unsqueeze(-1), new.to(base.dtype), base)

    def few(base: Tensor, *operands: Tensor) -> Tensor:
        pick, element = pick_rows(operands[0].reshape(-1), k, n)
        return put_rows(base.reshape(n, d), pick, rows_of(element, *operands)).reshape(base.shape)

    def some(*operands: Tensor) -> Tensor:
        return run_if(operands[1].sum() > k, every, few, operands)

    def none(base: Tensor, *_: Tensor) -> Tensor:
        return base.clone()

    # Both draws advance the counters one step per drawing run, so that is done here. The
    # key is computed out here: a branch's operand is a buffer of its own (RunRNG.normal_at)
    out = run_if(mask.any(), some, none, (base, mask, rng.seeds, rng.counter, rng._key(), loc, scale))
    rng._advance(mask.any(1))
    return out
