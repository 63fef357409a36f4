"""Per-run, per-step-index sums kept only for the step indices each run's batch reached.

GPOMDP's baseline needs, per run r and step index t of its current batch, sums of ``d``
numbers (``A_t``, ``B_t``, ``C_t``). A dense ``[R, T, d]`` array must be as long as the
longest segment of *any* run, and with E > 1 elements some run always has a segment in
flight, so it never shrinks: on ship big Ghavamzadeh (d = 751, horizon 5000) one long
sub-episode made every run's array that long (100 runs: gigabytes per array).

Here the numbers live in pool rows ``[M, d]`` (one pool per sum), found through a table
``rows [R, T]`` of row numbers (0: no row; pool row 0 stays zero). A store takes rows for the
(run, step) pairs that have none; a fit hands the fitting runs' rows back (zeroed) for reuse.
The pool holds ``sum_r used_r`` rows, not ``R max_r used_r``. Values are added with the same
``index_put_`` in the same order as into a dense array, so every sum is bitwise the same.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.black_box import grow_slots


class StepSums:
    """``k`` sums of ``d`` numbers per (run, step index), stored as pool rows.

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

    def add(self, run: Tensor, t: Tensor, values: list[Tensor]) -> None:
        """Add ``values[i] [n, d]`` to sum i at the pairs ``(run [n], t [n])`` (repeats add up)."""
        self._reach(int(t.max()) + 1)
        row = self.rows[run, t]
        new = row == 0
        if bool(new.any()):
            key = run[new] * self.rows.shape[1] + t[new]
            pairs = torch.unique(key)
            self.rows.view(-1)[pairs] = self._take(pairs.numel())
            row = self.rows[run, t]
        for pool, v in zip(self.pools, values):
            pool.index_put_((row,), v, accumulate=True)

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
