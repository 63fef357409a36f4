"""Masked agents: the store / act / fit of GPOMDP, PGPE, RWR and REPS without host syncs or growth.

The masked engine (:mod:`hcgl_torch.masked.engine`) keeps every tensor an agent updates in
its own state dict ``st`` and calls these functions on the whole ``[R, E]`` batch every
cycle, with masks where the event-driven agents gather rows (``nonzero``) or skip calls
(``mask.any()``). The formulas are the agents' own (:mod:`hcgl_torch.agents.gpomdp`,
:mod:`hcgl_torch.agents.pgpe`); what changes is the layout:

* GPOMDP's per-step sums ``A_t, B_t, C_t`` are one ``[R, T, k d + 1]`` table from the start,
  with ``T`` the longest possible segment (the block's horizon, at most the env's), written
  in place and reset by generation tags (:mod:`hcgl_torch.masked.gpomdp`), and the 2018
  estimator's per-segment records are ``N + 1`` slots per run (``N``: the most segments a
  batch can hold; slot ``N`` takes the zeros of elements that did not end a segment), kept
  as ``[R (N + 1), d]`` rows (:func:`put_slots`).
* The black-box agents' (PGPE's, RWR's, REPS') sample buffer is laid out the same way and
  written in place (:mod:`hcgl_torch.masked.black_box`).
* A fit is computed on cycles where some run is due (``torch.cond`` when compiled, a host
  branch eagerly: :func:`run_if`), on the due runs' rows alone where at most
  :data:`FIT_ROWS` are (:func:`pick_rows`, :func:`put_rows`), for every run otherwise, and
  applied where the run is due (``torch.where``).

A run's numbers are those of the event-driven agent up to float rounding (sums over more,
zero-padded slots reduce in another order). A buffer that would overflow sets
``st["overflow"]``, which the engine checks.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import BlackBoxAgent, grow_slots
from hcgl_torch.agents.gpomdp import GPOMDP
from hcgl_torch.agents.pgpe import PGPE
from hcgl_torch.agents.reps import REPS
from hcgl_torch.agents.rwr import RWR
from hcgl_torch.masked.traced_cond import traced_cond
from hcgl_torch.rng import CounterRNG, RunRNG

#: a fit computes only the fitting runs' rows when at most this many runs fit in a cycle
FIT_ROWS = 4
#: a draw computes only the drawing elements' rows when at most this many draw in a cycle
#: (:func:`normal_where`)
START_DRAWS = 8


def _fit_to(buf: Tensor, slots: int) -> Tensor:
    """``buf [R, C, ...]`` with exactly ``slots`` slots along dim 1 (zero-padded; the
    dropped tail must be unused)."""
    have = buf.shape[1]
    return grow_slots(buf, slots - have) if have < slots else buf[:, :slots].clone()


def run_if(pred: Tensor, then: Callable, otherwise: Callable, operands: tuple) -> object:
    """``then(*operands)`` if ``pred`` (a bool tensor) holds, else ``otherwise(*operands)``:
    :func:`~hcgl_torch.masked.traced_cond.traced_cond` when compiled (``torch.export``; under
    ``torch.compile`` it is ``torch.cond``; both branches return new tensors of the same
    layout), a host branch eagerly."""
    if torch.compiler.is_compiling():
        return traced_cond(pred, then, otherwise, operands)
    return then(*operands) if bool(pred) else otherwise(*operands)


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


def put_slots(buf: Tensor, slot: Tensor, write: Tensor, values: Tensor, in_place: bool = False) -> Tensor:
    """``buf [R (N + 1), ...]`` (a run's N + 1 slots as consecutive rows) with ``values
    [R, E, ...]`` of the elements in ``write [R, E]`` at their run's slot ``slot [R, E]``;
    the others' slot is N, which gets zeros (the same for all of them: deterministic).

    ``index_put`` on the rows rather than a ``scatter`` along a slot dim: AOTInductor
    vectorised that scatter, and the values' computation fused into it, over the E
    elements of a run (5 lanes of 8, with gathers along every feature). ``in_place``:
    written into ``buf`` (which the engine then does not copy every cycle)."""
    R, E = write.shape
    rows = (torch.arange(R).unsqueeze(1) * (buf.shape[0] // R) + slot).reshape(-1)
    keep = write.reshape(R * E, *([1] * (buf.dim() - 1)))
    vals = torch.where(keep, values.reshape(R * E, *buf.shape[1:]), 0).to(buf.dtype)
    return buf.index_put_((rows,), vals) if in_place else buf.index_put((rows,), vals)


class MaskedAgent:
    """One agent's masked protocol for an engine call (``envs`` elements per run).

    :param agent: the agent; its attributes are read by :meth:`enter` and written back by
        :meth:`exit`, so between engine calls it is the usual agent.
    :param envs: E.
    :param steps: the longest segment a sub-episode can have (GPOMDP's ``T``).
    :param segments: the most sub-episodes a fit batch can hold (``N``).
    """

    #: the agent's attributes taken as they are, and those padded to a number of slots
    _keys: tuple[str, ...] = ()

    def __init__(self, agent: Agent, envs: int, steps: int, segments: int) -> None:
        self.agent, self.runs, self.envs = agent, agent.runs, int(envs)
        self.steps, self.slots = int(steps), int(segments)
        if getattr(agent, "fit_partial", False):
            raise NotImplementedError(f"the masked engine does not support {type(agent).__name__}(fit_partial=True)")

    def _padded(self) -> dict[str, int]:
        """Attributes with a slot dim (dim 1) and the slots they get in the engine."""
        return {}

    def _params(self) -> dict[str, Tensor]:
        """The learned parameters (``nn.Parameter`` s of the agent), by state key."""
        raise NotImplementedError

    def buffers(self) -> tuple[str, ...]:
        """The state entries that only :meth:`store` and :meth:`fit` read or write (not
        :meth:`start` or :meth:`act`): the engine keeps them out of its reset pass."""
        return ()

    #: the state entries a fit's update writes (small: the learned parameters)
    _fit_writes: tuple[str, ...] = ()

    def fit(self, st: dict, run_mask: Tensor) -> None:
        """Fit the runs in ``run_mask [R]``. The update (:meth:`_update`) is computed only on
        cycles where some run is due; then :meth:`_after_fit` drops the due runs' batches."""
        def unchanged(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return {k: st[k].clone() for k in self._fit_writes}

        def update(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return {k: v.contiguous() for k, v in self._update(st, run_mask).items()}

        st.update(run_if(run_mask.any(), update, unchanged, (st, run_mask)))
        self._after_fit(st, run_mask)

    def _update(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """The new values of :attr:`_fit_writes` (the due runs updated, the others unchanged),
        a pure function of ``st``."""
        raise NotImplementedError

    def _after_fit(self, st: dict, run_mask: Tensor) -> None:
        """Drop the batches of the runs that fitted."""
        raise NotImplementedError

    def enter(self) -> dict[str, Tensor]:
        """The agent's statistics and parameters as the engine's state dict; the slot
        buffers (:meth:`_padded`) as ``[R (N + 1), ...]`` rows (:func:`put_slots`)."""
        a = self.agent
        st = {k: getattr(a, k) for k in self._keys}
        for k, n in self._padded().items():
            buf = _fit_to(getattr(a, k), n)
            st[k] = buf.reshape(-1, *buf.shape[2:])
        st.update({k: p.detach().clone() for k, p in self._params().items()})
        st["overflow"] = torch.zeros((), dtype=torch.bool)
        return st

    def exit(self, st: dict[str, Tensor]) -> None:
        """Write the state back into the agent (the event-driven agent's layout)."""
        for k in self._keys:
            setattr(self.agent, k, st[k])
        for k in self._padded():
            setattr(self.agent, k, self.slots_of(st[k]))
        for k, p in self._params().items():
            p.data.copy_(st[k])

    def slots_of(self, buf: Tensor) -> Tensor:
        """A slot buffer's ``[R, N + 1, ...]`` view (or ``[n, N + 1, ...]`` of n runs' rows)."""
        return buf.reshape(-1, self.slots + 1, *buf.shape[1:])


def masked_agent(agent: Agent, envs: int, steps: int, segments: int) -> MaskedAgent:
    """The masked protocol of ``agent``, or a ``NotImplementedError`` naming what is missing."""
    from hcgl_torch.masked.black_box import MaskedPGPE, MaskedREPS, MaskedRWR  # they build on MaskedAgent
    from hcgl_torch.masked.gpomdp import MaskedGPOMDP

    # the exact class: a subclass may change what its parent's masked twin computes
    twin = {GPOMDP: MaskedGPOMDP, PGPE: MaskedPGPE, RWR: MaskedRWR, REPS: MaskedREPS}.get(type(agent))
    if twin is not None:
        return twin(agent, envs, steps, segments)
    kind = "black-box " if isinstance(agent, BlackBoxAgent) else ""
    sub = next((f", a subclass of {c.__name__}" for c in (GPOMDP, PGPE, RWR, REPS) if isinstance(agent, c)), "")
    raise NotImplementedError(f"the masked engine has no masked version of the {kind}agent "
                              f"{type(agent).__name__}{sub} (GPOMDP, PGPE, RWR and REPS only)")
