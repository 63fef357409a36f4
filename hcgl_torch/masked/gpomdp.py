"""GPOMDP in the masked engine: the per-step sums in one table written in place, reset by tags.

The formulas are :class:`~hcgl_torch.agents.gpomdp.GPOMDP`'s (both estimators); the layout:

* ``_tab [R, T, k d + 1]`` holds run r's per-step sums at step index t as the columns
  ``[A_t | B_t | C_t | tag]`` (``C_t`` for the correct estimator only, k = 2 or 3; T the
  longest possible segment, the block's horizon). Row (r, t) belongs to the run's current
  batch iff its tag equals the run's generation ``_gen[r]``; otherwise it is stale and reads
  as zero.
* A store writes the rows of the elements' step indices in place (``index_put_``): it first
  turns the stale ones into zeros of the current generation, then adds. A fit or a clear
  drops a run's batch by advancing its generation: no pass over its T x d numbers.
* A fit reads the first :data:`SHORT_STEPS` step indices when every fitting run's batch is
  that short (most fits: episodes end long before the horizon), and only the fitting runs'
  rows when at most :data:`~hcgl_torch.masked.agents.FIT_ROWS` fit.

Why: on flat ship small the table is 50 x 5000 x 403 floats per shard (horizon 5000, 200
tile features). A functional update (``scatter_add`` into a new tensor) copied it every
cycle, and zeroing a fitting run's rows read and wrote T x d numbers.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.policies import DiagonalGaussianPolicy
from hcgl_torch.masked.agents import FIT_ROWS, MaskedAgent, normal_where, pick_rows, put_rows, put_slots, run_if
from hcgl_torch.rng import RunRNG

#: a fit reads this many step indices of the table when no fitting run's batch is longer
SHORT_STEPS = 256


class MaskedGPOMDP(MaskedAgent):
    """:class:`~hcgl_torch.agents.gpomdp.GPOMDP`, masked (both estimators)."""

    _keys = ("_g", "_t", "_disc", "_s", "_segments", "_used", "_p")
    _fit_writes = ("W", "std")

    def __init__(self, agent, envs: int, steps: int, segments: int) -> None:  # noqa: ANN001, D107
        super().__init__(agent, envs, steps, segments)
        self.d = agent.policy.n_params
        self.correct = agent.estimator == "correct"  # C_t too
        self.k = 3 if self.correct else 2  # sums per step: A_t, B_t (, C_t)
        # a Gaussian policy's noise is drawn for the emitting elements alone (act): constants
        # of the compiled cycle, the draw's shape and index hashes (RunRNG.normal_at)
        policy = agent.policy
        self._noise_shape = None
        if isinstance(policy, DiagonalGaussianPolicy) and type(policy).sample is DiagonalGaussianPolicy.sample:
            self._noise_shape = (self.runs, self.envs, policy.action_dim)
            self._index_hashes = RunRNG.row_index_hashes(self._noise_shape)

    def _padded(self) -> dict[str, int]:
        if self.agent.estimator == "2018":
            return {k: self.slots + 1 for k in ("_seg_g", "_seg_s", "_seg_t")}
        return {}

    def _params(self) -> dict[str, Tensor]:
        return {"W": self.agent.policy.weights, "std": self.agent.policy.std}

    def buffers(self) -> tuple[str, ...]:
        return ("_tab", "_gen", "_p", "_used")

    def enter(self) -> dict[str, Tensor]:
        st = super().enter()
        a, d = self.agent, self.d
        tab = a._p.new_zeros(self.runs, self.steps, self.k * d + 1)  # all tags 0: generation 0
        used = min(int(a._used.max()), self.steps)
        for i, have in enumerate(a.sums.dense(torch.arange(self.runs), used)):
            tab[:, :used, i * d:(i + 1) * d] = have
        st["_tab"], st["_gen"] = tab, torch.zeros(self.runs, dtype=tab.dtype)
        st["_g"] = st["_g"].reshape(self.runs * self.envs, d)  # see store
        return st

    def exit(self, st: dict[str, Tensor]) -> None:
        super().exit(st)
        a, d = self.agent, self.d
        a._g = st["_g"].reshape(self.runs, self.envs, d)
        # the event-driven agent keeps each run's sums up to its batch's longest segment
        tab = st["_tab"][:, :int(st["_used"].max())]
        live = (tab[..., -1] == st["_gen"].unsqueeze(1)).unsqueeze(-1)
        a.sums.load([torch.where(live, tab[..., i * d:(i + 1) * d], 0.0) for i in range(self.k)], a._used)
        if a.estimator == "2018":
            a._cap = self.slots + 1

    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._close(st, mask & (st["_t"] > 0))  # an unfinished segment still counts

    def act(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        """The policy's actions of the ``mask`` elements (the others' rows are the engine's to
        discard: for a Gaussian policy they are its mean, their noise is not drawn)."""
        a = self.agent
        if a.deterministic or self._noise_shape is None:
            return a.policy.sample(obs, rng, a.deterministic, mask.any(1), weights=st["W"], std=st["std"])
        mu = a.policy.mean(obs, st["W"])
        # ship small H's high level emits on a few of its 500 elements per cycle; the float64
        # Box-Muller of every element's noise was ~10% of the cycle's time
        return normal_where(mu, mu, st["std"], mask, rng, self._noise_shape, self._index_hashes)

    def store(self, st: dict, tr: dict, mask: Tensor) -> None:
        a, R, E = self.agent, self.runs, self.envs
        g = a.policy.grad_log_prob(tr["observation"], tr["action"], weights=st["W"], std=st["std"])
        m = mask.reshape(-1, 1)
        # the running scores are kept as [R E, d]: computed as [R, E, d], AOTInductor
        # vectorised them over the E elements of a run (5 of 8 lanes, gathers along d)
        G = torch.where(m, st["_g"] + g.reshape(R * E, -1), st["_g"])
        t, disc = st["_t"], st["_disc"]
        rho = disc * tr["reward"].reshape(R, E).to(a.dtype)
        st["overflow"] = st["overflow"] | (mask & (t >= self.steps)).any()
        G2 = G * G
        r2 = rho.reshape(-1, 1)
        columns = [r2 * G2, G2] + ([G] if self.correct else [])
        owner = torch.arange(R).repeat_interleave(E)  # each element's run
        self._add(st, owner, t.clamp(max=self.steps - 1), [torch.where(m, c, 0.0) for c in columns])
        if self.correct:
            # added element by element, in the event-driven agent's order (index_add_)
            st["_p"] = st["_p"].index_add(0, owner, torch.where(m, G * r2, 0.0))
        st["_s"] = torch.where(mask, st["_s"] + rho, st["_s"])
        st["_used"] = torch.maximum(st["_used"], torch.where(mask, t + 1, 0).amax(1))
        st["_t"] = t + mask.to(torch.int64)
        st["_disc"] = torch.where(mask, disc * a.gamma, disc)
        st["_g"] = G
        self._close(st, mask & tr["last"].reshape(R, E))

    def _add(self, st: dict, run: Tensor, t: Tensor, columns: list[Tensor]) -> None:
        """Add ``columns`` (``[R E, d]`` each: rho G^2, G^2 and G; zero for elements that
        store nothing) to the rows ``(run [R E], t [R, E])`` of ``_tab``, in place."""
        d, tab = self.d, st["_tab"]
        t = t.reshape(-1)
        tag = st["_gen"].index_select(0, run)
        row = tab[run, t]
        # stale rows become zeros of the current batch (every element's row: for those that
        # store nothing that changes no value a fit reads). Column by column, not one
        # concatenated row: AOTInductor computed a concatenation's inputs once per column.
        tab.index_put_((run, t), torch.where((row[:, -1] == tag).unsqueeze(-1), row, 0.0))
        tab.index_put_((run, t, torch.full_like(t, len(columns) * d)), tag)
        span = torch.arange(d)
        for i, c in enumerate(columns):
            tab.index_put_((run.unsqueeze(1), t.unsqueeze(1), span + i * d), c, accumulate=True)

    def _update(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        a = self.agent
        do = run_mask & (st["_segments"] > 0)
        grad = self._gradient(st, do)
        W, std = st["W"], st["std"]
        n_w, due = W[0].numel(), do.unsqueeze(-1)
        # each parameter updated on its own rather than sliced out of one concatenated
        # result: AOTInductor returned such slices as wrong views (the same numbers)
        step = a.step(grad)
        w = W.reshape(self.runs, -1)
        return {"W": torch.where(due, w + step[:, :n_w], w).reshape(W.shape).to(W.dtype),
                "std": torch.where(due, std + step[:, n_w:], std).to(std.dtype)}

    def _gradient(self, st: dict, do: Tensor) -> Tensor:
        """The gradient estimate ``[R, d]`` of the runs in ``do`` (zero elsewhere): their rows
        alone where at most FIT_ROWS fit, the first SHORT_STEPS step indices where their
        batches are that short."""
        R, k = self.runs, min(FIT_ROWS, self.runs)
        used = torch.where(do, st["_used"], 0).amax()

        def on_rows(st: dict, rows: Tensor, used: Tensor) -> Tensor:
            if self.steps <= SHORT_STEPS:
                return self._rows_gradient(st, rows, self.steps)
            return run_if(used <= SHORT_STEPS, lambda st, rows: self._rows_gradient(st, rows, SHORT_STEPS),
                          lambda st, rows: self._rows_gradient(st, rows, self.steps), (st, rows))

        def every(st: dict, do: Tensor, used: Tensor) -> Tensor:
            grad = on_rows(st, torch.arange(R), used)
            return torch.where(do.unsqueeze(-1), grad, 0.0)

        def few(st: dict, do: Tensor, used: Tensor) -> Tensor:
            pick, rows = pick_rows(do, k, R)
            grad = on_rows(st, rows, used)
            return put_rows(torch.zeros(R, self.d, dtype=grad.dtype), pick, grad)

        return run_if(do.sum() > k, every, few, (st, do, used))

    def _rows_gradient(self, st: dict, rows: Tensor, length: int) -> Tensor:
        """The gradient estimate ``[n, d]`` of the runs ``rows [n]`` from the first ``length``
        step indices of the table (all their batch's)."""
        d = self.d
        tab = st["_tab"][:, :length].index_select(0, rows)
        live = (tab[..., -1] == st["_gen"].index_select(0, rows).unsqueeze(1)).unsqueeze(-1)
        base = tab[..., :d] / tab[..., d:2 * d]
        base = torch.where(live & torch.isfinite(base), base, 0.0)  # stale rows: 0 / 0
        segments = st["_segments"].index_select(0, rows)
        n = segments.clamp(min=1).to(base.dtype).unsqueeze(-1)
        if self.correct:
            return (st["_p"].index_select(0, rows) - (base * tab[..., 2 * d:3 * d]).sum(1)) / n
        seg_g = self.slots_of(st["_seg_g"]).index_select(0, rows)
        valid = torch.arange(seg_g.shape[1]).unsqueeze(0) < segments.unsqueeze(1)
        cum = base.cumsum(1)  # cum[t] = sum_{k<=t} b_k
        seg_t = self.slots_of(st["_seg_t"]).index_select(0, rows)
        idx = (seg_t - 1).clamp(0, length - 1).unsqueeze(-1).expand_as(seg_g)
        inner = self.slots_of(st["_seg_s"]).index_select(0, rows).unsqueeze(-1) - torch.gather(cum, 1, idx)
        return torch.where(valid.unsqueeze(-1), seg_g * inner, torch.zeros_like(seg_g)).sum(1) / n

    def _after_fit(self, st: dict, run_mask: Tensor) -> None:
        self._reset_runs(st, run_mask)

    def clear(self, st: dict, runs: Tensor) -> None:
        flight = runs.unsqueeze(1)
        st["_g"] = st["_g"].masked_fill(flight.expand(-1, self.envs).reshape(-1, 1), 0.0)
        st["_t"] = st["_t"].masked_fill(flight, 0)
        st["_s"] = st["_s"].masked_fill(flight, 0.0)
        st["_disc"] = st["_disc"].masked_fill(flight, 1.0)
        self._reset_runs(st, runs)

    def _close(self, st: dict, end: Tensor) -> None:
        """End the segments of the elements in ``end [R, E]`` (as ``GPOMDP._close``)."""
        k = end.sum(1)
        if "_seg_g" in st:  # 2018: keep (G_T, sum rho, T) per segment
            pos = st["_segments"].unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
            st["overflow"] = st["overflow"] | (end & (pos >= self.slots)).any()
            slot = torch.where(end, pos.clamp(max=self.slots - 1), self.slots)  # slot N: discarded
            # not in place: the reset pass (a torch.cond branch, which may not write into its
            # inputs) closes segments too
            for key, v in (("_seg_g", st["_g"]), ("_seg_s", st["_s"]), ("_seg_t", st["_t"])):
                st[key] = put_slots(st[key], slot, end, v)
        st["_segments"] = st["_segments"] + k
        st["_g"] = st["_g"].masked_fill(end.reshape(-1, 1), 0.0)
        st["_t"] = st["_t"].masked_fill(end, 0)
        st["_s"] = st["_s"].masked_fill(end, 0.0)
        st["_disc"] = st["_disc"].masked_fill(end, 1.0)

    def _reset_runs(self, st: dict, runs: Tensor) -> None:
        """Drop the batches of ``runs [R]``: their table rows become stale."""
        st["_gen"] = st["_gen"] + runs.to(st["_gen"].dtype)
        st["_p"] = st["_p"].masked_fill(runs.unsqueeze(-1), 0.0)
        st["_used"] = st["_used"].masked_fill(runs, 0)
        st["_segments"] = st["_segments"].masked_fill(runs, 0)

