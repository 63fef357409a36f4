"""GPOMDP's statistics in the two layouts of :class:`~hcgl_torch.agents.state.Layout`: one interface.

:class:`~hcgl_torch.agents.gpomdp.GPOMDP` writes its formulas once; what it reads and writes
goes through two small objects chosen by the layout:

* the **elements** a store or a segment end touches (:func:`elements`): in the growing layout
  their rows, gathered (``nonzero``) and written by index; in the fixed one every element,
  written with ``torch.where`` (no host sync);
* the **per-step sums** ``A_t, B_t, C_t`` of each run's batch (:func:`step_sums`). Growing:
  :class:`StepSums`, pool rows for the (run, step) pairs each batch reached, handed back at
  its fit: ``sum_r used_r`` rows, not ``R max_r used_r`` (with E > 1 some run always has a
  segment in flight: a dense ``[R, T, d]`` array of ship big Ghavamzadeh, d = 751, horizon
  5000, was gigabytes). Fixed: one table ``tab [R, T, k d + 1]`` of columns
  ``[A_t | B_t | C_t | tag]`` written in place; row (r, t) is in run r's batch iff its tag is
  the run's generation ``gen[r]``, which a fit or clear advances (a functional update copied
  the 50 x 5000 x 403 table of flat ship small every cycle). A fit reads the first
  :data:`SHORT_STEPS` step indices when every fitting run's batch is that short, and only the
  fitting runs' rows when at most :data:`~hcgl_torch.agents.state.FIT_ROWS` fit.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.state import FIT_ROWS, Layout, grow_slots, pick_rows, put_rows, run_if

#: a fixed-layout fit reads this many step indices of the table when no fitting run's batch is longer
SHORT_STEPS = 256


# ---------------------------------------------------------------------- the elements
class Gathered:
    """The elements of ``mask [R, E]``, growing layout: their rows of the flat ``[R E, ...]``
    state, gathered; writes go to those rows in place."""

    def __init__(self, mask: Tensor) -> None:
        self.rows = mask.reshape(-1).nonzero().squeeze(-1)
        self.run = torch.div(self.rows, mask.shape[1], rounding_mode="floor")
        self.empty, self.runs = self.rows.numel() == 0, self.run  # runs: whose parameters the policy's rows use

    def take(self, x: Tensor) -> Tensor:
        """A transition entry ``[R, E, ...]`` as the policy's ``[n, 1, ...]`` rows."""
        return x.reshape(-1, 1, *x.shape[2:]).index_select(0, self.rows)

    def get(self, x: Tensor) -> Tensor:
        return x.index_select(0, self.rows)

    def put(self, st: dict, key: str, value: Tensor) -> Tensor:
        st[key].index_copy_(0, self.rows, value)
        return value

    def fill(self, st: dict, key: str, value: float) -> None:
        st[key].index_fill_(0, self.rows, value)

    def add_to_runs(self, x: Tensor, value: Tensor) -> Tensor:
        return x.index_add_(0, self.run, value)

    def max_to_runs(self, x: Tensor, value: Tensor) -> Tensor:
        return x.scatter_reduce_(0, self.run, value, reduce="amax")


class Every:
    """The elements of ``mask [R, E]``, fixed layout: all rows, the others' left as they were."""

    empty, runs = False, None

    def __init__(self, mask: Tensor) -> None:
        self.flat = mask.reshape(-1)
        self.run = torch.arange(mask.shape[0]).repeat_interleave(mask.shape[1])  # each element's run

    def keep(self, x: Tensor) -> Tensor:
        """The mask broadcast over a flat ``[R E, ...]`` entry like ``x``."""
        return self.flat.reshape(-1, *([1] * (x.dim() - 1)))

    def take(self, x: Tensor) -> Tensor:
        return x

    def get(self, x: Tensor) -> Tensor:
        return x

    def put(self, st: dict, key: str, value: Tensor) -> Tensor:
        """Write ``value`` where the mask is set; the entry as written."""
        st[key] = torch.where(self.keep(value), value, st[key])
        return st[key]

    def fill(self, st: dict, key: str, value: float) -> None:
        st[key] = st[key].masked_fill(self.keep(st[key]), value)

    def add_to_runs(self, x: Tensor, value: Tensor) -> Tensor:
        # added element by element, in the growing layout's order (index_add)
        return x.index_add(0, self.run, torch.where(self.keep(value), value, 0.0))

    def max_to_runs(self, x: Tensor, value: Tensor) -> Tensor:
        return torch.maximum(x, torch.where(self.flat, value, 0).reshape(x.shape[0], -1).amax(1))


def elements(layout: Layout, mask: Tensor) -> Gathered | Every:
    """The elements of ``mask [R, E]`` as ``layout`` reads and writes them."""
    return Every(mask) if layout.fixed else Gathered(mask)


# ---------------------------------------------------------------------- the per-step sums

class RowSums:
    """The per-step sums of ``Layout(steps=None)``: ``st["sums"]``, a :class:`StepSums`."""

    keys = ("sums",)

    def __init__(self, runs: int, d: int, k: int) -> None:
        self.runs, self.d, self.k = runs, d, k

    def load(self, arrays: list[Tensor], used: Tensor, dtype: torch.dtype) -> dict:
        """The state entries holding dense ``arrays[i] [R, T, d]`` (zero past ``used``)."""
        sums = StepSums(self.runs, self.d, self.k, dtype, used.device)
        sums.load(arrays, used)
        return {"sums": sums}

    def dense(self, st: dict) -> list[Tensor]:
        return st["sums"].dense(torch.arange(self.runs), int(st["used"].max()))

    def add(self, st: dict, at: Gathered, t: Tensor, columns: list[Tensor],
            entries: tuple[Tensor, Tensor] | None = None) -> None:
        """``columns`` ``[n, d]`` each, or with ``entries = (j, col)`` only those entries of them."""
        st["sums"].add(at.run, t, columns, entries)

    def gradient(self, st: dict, run_mask: Tensor, do: Tensor, rows_gradient) -> Tensor:  # noqa: ANN001
        """The estimate ``[R, d]`` of the runs in ``do`` (zero elsewhere): ``rows_gradient(st, rows,
        sums, live, length)`` on the rows of ``run_mask`` and their sums ``[n, length, d]`` up to
        their longest batch (``live``: ``None``, the sums are zero off the batches)."""
        rows = run_mask.nonzero().squeeze(-1)
        grad = torch.zeros_like(st["p"])
        used = int(st["used"].index_select(0, rows).max()) if rows.numel() else 0
        if used:
            grad.index_copy_(0, rows, rows_gradient(st, rows, st["sums"].dense(rows, used), None, used))
        return torch.where(do.unsqueeze(-1), grad, torch.zeros_like(grad))

    def drop(self, st: dict, runs: Tensor) -> None:
        st["sums"].drop(runs.nonzero().squeeze(-1))


class TableSums:
    """The per-step sums of ``Layout(steps=T)``: ``st["tab"] [R, T, k d + 1]`` and ``st["gen"] [R]``."""

    keys = ("tab", "gen")

    def __init__(self, runs: int, d: int, k: int, steps: int) -> None:
        self.runs, self.d, self.k, self.steps = runs, d, k, steps

    def load(self, arrays: list[Tensor], used: Tensor, dtype: torch.dtype) -> dict:
        d, have = self.d, min(arrays[0].shape[1], self.steps)
        tab = torch.zeros(self.runs, self.steps, self.k * d + 1, dtype=dtype)  # all tags 0: generation 0
        for i, x in enumerate(arrays):
            tab[:, :have, i * d:(i + 1) * d] = x[:, :have]
        return {"tab": tab, "gen": torch.zeros(self.runs, dtype=dtype)}

    def dense(self, st: dict) -> list[Tensor]:
        d, tab = self.d, st["tab"][:, :int(st["used"].max())]
        live = (tab[..., -1] == st["gen"].unsqueeze(1)).unsqueeze(-1)
        return [torch.where(live, tab[..., i * d:(i + 1) * d], 0.0) for i in range(self.k)]

    def add(self, st: dict, at: Every, t: Tensor, columns: list[Tensor]) -> None:
        """Add ``columns`` (``[R E, d]`` each) of the elements ``at`` to the rows ``(run, t)``, in
        place: the stale rows first become zeros of the current batch (every element's row:
        for those that store nothing that changes no value a fit reads)."""
        st["overflow"] = st["overflow"] | (at.flat & (t >= self.steps)).any()
        columns = [torch.where(at.keep(c), c, 0.0) for c in columns]
        d, tab, run, t = self.d, st["tab"], at.run, t.clamp(max=self.steps - 1)
        tag = st["gen"].index_select(0, run)
        row = tab[run, t]
        # column by column, not one concatenated row: AOTInductor computed a concatenation's
        # inputs once per column
        tab.index_put_((run, t), torch.where((row[:, -1] == tag).unsqueeze(-1), row, 0.0))
        tab.index_put_((run, t, torch.full_like(t, len(columns) * d)), tag)
        span = torch.arange(d)
        for i, c in enumerate(columns):
            tab.index_put_((run.unsqueeze(1), t.unsqueeze(1), span + i * d), c, accumulate=True)

    def gradient(self, st: dict, run_mask: Tensor, do: Tensor, rows_gradient) -> Tensor:  # noqa: ANN001
        """As :meth:`RowSums.gradient` (``live [n, length, 1]``: the rows of the batches): on the
        rows of ``do`` alone where at most FIT_ROWS fit, on the first SHORT_STEPS step indices
        where their batches are that short."""
        R, k = self.runs, min(FIT_ROWS, self.runs)
        used = torch.where(do, st["used"], 0).amax()

        def rows_of(st: dict, rows: Tensor, length: int) -> Tensor:
            tab = st["tab"][:, :length].index_select(0, rows)
            live = (tab[..., -1] == st["gen"].index_select(0, rows).unsqueeze(1)).unsqueeze(-1)
            sums = [tab[..., i * self.d:(i + 1) * self.d] for i in range(self.k)]
            return rows_gradient(st, rows, sums, live, length)

        def on_rows(st: dict, rows: Tensor, used: Tensor) -> Tensor:
            if self.steps <= SHORT_STEPS:
                return rows_of(st, rows, self.steps)
            return run_if(used <= SHORT_STEPS, lambda st, rows: rows_of(st, rows, SHORT_STEPS),
                          lambda st, rows: rows_of(st, rows, self.steps), (st, rows))

        def every(st: dict, do: Tensor, used: Tensor) -> Tensor:
            return torch.where(do.unsqueeze(-1), on_rows(st, torch.arange(R), used), 0.0)

        def few(st: dict, do: Tensor, used: Tensor) -> Tensor:
            pick, rows = pick_rows(do, k, R)
            grad = on_rows(st, rows, used)
            return put_rows(torch.zeros(R, self.d, dtype=grad.dtype), pick, grad)

        return run_if(do.sum() > k, every, few, (st, do, used))

    def drop(self, st: dict, runs: Tensor) -> None:
        st["gen"] = st["gen"] + runs.to(st["gen"].dtype)


def step_sums(layout: Layout, runs: int, d: int, k: int) -> RowSums | TableSums:
    """``k`` per-step sums of ``d`` numbers per run as ``layout`` keeps them."""
    return RowSums(runs, d, k) if layout.steps is None else TableSums(runs, d, k, layout.steps)


# ---------------------------------------------------------------------- the growing layout's pool rows
class StepSums:
    """``k`` sums of ``d`` numbers per (run, step index), stored as pool rows ``[M, d]`` (one pool
    per sum) found through a table ``rows [R, T]`` (0: no row; pool row 0 stays zero). Values are
    added with the same ``index_put_`` in the same order as into a dense array: the same bits.

    :param runs: R.
    :param d: numbers per sum and step.
    :param k: number of sums (one pool each).
    :param dtype: dtype of the sums.
    :param device: their device.
    """

    def __init__(self, runs: int, d: int, k: int, dtype: torch.dtype, device: torch.device) -> None:
        self.runs, self.d, self.k, self.dtype, self.device = runs, d, k, dtype, device
        self.clear()

    def clear(self) -> None:
        """Forget everything and free the pools."""
        self.rows = torch.zeros(self.runs, 0, dtype=torch.int64, device=self.device)
        self.pools = [torch.zeros(1, self.d, dtype=self.dtype, device=self.device) for _ in range(self.k)]
        self._end = 1  # pool rows [1, _end) have been handed out at some time
        self._free = torch.zeros(0, dtype=torch.int64, device=self.device)  # rows handed back

    @property
    def rows_in_use(self) -> int:
        """Pool rows that hold some run's sums."""
        return self._end - 1 - self._free.numel()

    @property
    def capacity(self) -> int:
        """Pool rows allocated (including the zero row)."""
        return self.pools[0].shape[0]

    def add(self, run: Tensor, t: Tensor, values: list[Tensor], at: tuple[Tensor, Tensor] | None = None) -> None:
        """Add ``values[i] [n, d]`` to sum i at the pairs ``(run [n], t [n])`` (repeats add up).

        With ``at = (j [m], col [m])``, ``values[i] [m]`` are only the entries ``(j, col)`` of
        those ``[n, d]`` arrays (the others zero): added in the same order, so the same bits."""
        self._reach(int(t.max()) + 1)
        row = self.rows[run, t]
        new = row == 0
        if bool(new.any()):
            key = run[new] * self.rows.shape[1] + t[new]
            pairs = torch.unique(key)
            self.rows.view(-1)[pairs] = self._take(pairs.numel())
            row = self.rows[run, t]
        index = (row,) if at is None else (row.index_select(0, at[0]), at[1])
        for pool, v in zip(self.pools, values):
            pool.index_put_(index, v, accumulate=True)

    def dense(self, runs: Tensor, length: int) -> list[Tensor]:
        """The sums of ``runs [n]`` at step indices ``< length`` as ``[n, length, d]`` arrays
        (zero where a run has no row)."""
        have = min(length, self.rows.shape[1])
        idx = self.rows.index_select(0, runs)[:, :have].reshape(-1)
        out = [pool.index_select(0, idx).view(runs.numel(), have, self.d) for pool in self.pools]
        if have < length:
            out = [torch.cat([x, x.new_zeros(x.shape[0], length - have, self.d)], 1) for x in out]
        return out

    def drop(self, runs: Tensor) -> None:
        """Hand back the rows of the runs ``runs [n]`` (indices), zeroed."""
        if runs.numel() == 0 or self.rows.shape[1] == 0:
            return
        table = self.rows.index_select(0, runs)
        freed = table[table > 0]
        if freed.numel():
            for pool in self.pools:
                pool.index_fill_(0, freed, 0.0)
            self._free = torch.cat([self._free, freed])
            self.rows.index_fill_(0, runs, 0)
        if self.rows_in_use == 0:
            self.clear()  # nothing stored: free the pools

    def load(self, arrays: list[Tensor], used: Tensor) -> None:
        """Replace everything by dense ``arrays[i] [R, T, d]``: rows for run r's first
        ``used[r]`` step indices where some sum is not zero (the others must be zero)."""
        self.clear()
        T = arrays[0].shape[1]
        keep = torch.arange(T, device=self.device).unsqueeze(0) < used.reshape(-1, 1).clamp(max=T)
        keep &= torch.stack([(x != 0).any(-1) for x in arrays]).any(0)
        if not bool(keep.any()):
            return
        self._reach(T)
        run, t = keep.nonzero(as_tuple=True)
        row = self._take(run.numel())
        self.rows[run, t] = row
        for pool, x in zip(self.pools, arrays):
            pool[row] = x[run, t].to(self.dtype)

    # ------------------------------------------------------------------ helpers
    def _reach(self, length: int) -> None:
        """Grow the table to at least ``length`` step indices (doubling)."""
        have = self.rows.shape[1]
        if length > have:
            new = max(length, 2 * have, 16)
            self.rows = grow_slots(self.rows, new - have)

    def _take(self, n: int) -> Tensor:
        """``n`` zero pool rows: handed-back ones first, then new ones (the pools grow by doubling)."""
        reuse = min(n, self._free.numel())
        rows = self._free[self._free.numel() - reuse:]
        self._free = self._free[:self._free.numel() - reuse]
        fresh = n - reuse
        if fresh:
            need = self._end + fresh
            if need > self.capacity:
                grow = max(need, 2 * self.capacity) - self.capacity
                self.pools = [torch.cat([p, p.new_zeros(grow, self.d)]) for p in self.pools]
            rows = torch.cat([rows, torch.arange(self._end, need, device=self.device)])
            self._end = need
        return rows
