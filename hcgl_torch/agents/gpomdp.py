"""GPOMDP with the per-step componentwise baseline, memory-bounded for long episodes.

For segment i (a sub-episode, or the part of one between fits) and its step t (counted from
the segment start): ``rho_it = gamma^t r_it``, ``G_it = sum_{k<=t} grad log pi(a_ik | s_ik)``,
``b_t = sum_i rho_it G_it^2 / sum_i G_it^2`` (over segments that reached t; non-finite -> 0).

``estimator="correct"``: ``grad = (1/N) sum_i sum_t G_it (rho_it - b_t)``, accumulated online
per run and step index as ``A_t = sum_i rho_it G_it^2``, ``B_t = sum_i G_it^2``,
``C_t = sum_i G_it`` and ``P = sum_it G_it rho_it``, so that
``grad = (P - sum_t (A_t / B_t) C_t) / N``. Memory (:mod:`~hcgl_torch.agents.step_sums`):
``3 d`` numbers per (run, step index) that the run's batch reached on the Runner, a
``[R, T, 3 d + 1]`` table in the masked engine, plus ``3 n T d`` at a fit of n runs.

``estimator="2018"``: the estimator the original executed (a missing array copy made every
stored partial score alias the final one): ``grad = (1/N) sum_i G_{i,T_i} sum_t (rho_it - b_t)``;
per segment ``G_{i,T_i}``, ``sum_t rho_it`` and ``T_i`` are kept (slots of the
:class:`~hcgl_torch.agents.state.Layout`) and ``sum_{t<T_i} b_t`` is a cumulative sum of ``b``
once the batch is complete. ``b_t`` still uses the correct partial scores (``A_t``, ``B_t``),
as in the original.

``N`` counts the segments of the batch. Sub-episodes still in flight at a fit (with E > 1
elements, or fits on step counts) are by default not cut (``fit_partial=False``): they keep
their score and step index and count as a segment of the batch in which they end ("correct":
the terms of their steps before the fit are already in this batch's sums, the rest go to the
next; "2018": the whole segment goes to the batch where it ends). ``fit_partial=True`` cuts
them instead (the Runner only): the head counts as a segment of this batch, the rest continues
as a fresh segment (score, step index and discount restart). The original kept such a cut head
only in the baseline sums, not in the gradient or ``N``. The paper's settings (fit on episode
counts, one element) never have a segment in flight at a fit, so all of these agree there.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.policies import DiagonalGaussianPolicy, LearnsGaussianPolicy
from hcgl_torch.agents.state import Layout, StateAgent, append_slots, normal_where
from hcgl_torch.agents.step_sums import Gathered, elements, step_sums
from hcgl_torch.agents.steps import StepRule, as_step, stepped
from hcgl_torch.rng import RunRNG

ESTIMATORS = ("correct", "2018")
#: per element, and its value at a segment start: the running score G (kept as [R E, d] rows),
#: the step index in the segment, the discount and sum_t rho_t of the segment
RESTART = {"g": 0.0, "t": 0, "disc": 1.0, "s": 0.0}
#: the 2018 estimator's per-segment records (G_T, sum rho, T)
SEGMENT_KEYS = ("seg_g", "seg_s", "seg_t")


class GPOMDP(LearnsGaussianPolicy, StateAgent):
    """GPOMDP policy gradient with a per-step baseline and a step rule on ``[W, std]``.

    :param policy: the Gaussian policy whose ``[W, std]`` is learned.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount.
    :param estimator: ``"correct"`` (default) or ``"2018"`` (the original's executed estimator).
    :param fit_partial: cut in-flight segments at a fit (see the module docstring).
    :param dtype: dtype of the parameters and accumulators (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("observation", "action", "reward", "last")
    #: the masked reset pass leaves these out (the fixed layout's per-step table and batch sums)
    buffer_keys = ("tab", "gen", "p", "used")

    def __init__(
        self,
        policy: DiagonalGaussianPolicy,
        step: StepRule | float,
        runs: int = 1,
        gamma: float = 1.0,
        estimator: str = "correct",
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(runs, gamma, dtype)
        if estimator not in ESTIMATORS:
            raise ValueError(f"GPOMDP: estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.policy = policy
        self._rebuild(self.dtype)
        self.step = as_step(step)
        self.estimator = estimator
        self.correct = estimator == "correct"
        self._k = 3 if self.correct else 2  # per-step sums: A_t, B_t (, C_t)
        self.slot_keys = () if self.correct else SEGMENT_KEYS
        self.fit_partial = bool(fit_partial)

    # ------------------------------------------------------------------ set-up
    def init_state(self, envs: int) -> dict[str, Tensor]:
        R, E, d, dt = self.runs, envs, self.policy.n_params, self.dtype
        dev = self.policy.weights.device
        # a Gaussian policy's noise is drawn for the emitting elements alone in the fixed layout
        # (act_s): constants of the compiled cycle, the draw's shape and index hashes
        self._noise_shape = None
        if type(self.policy).sample is DiagonalGaussianPolicy.sample:
            self._noise_shape = (R, E, self.policy.action_dim)
            self._index_hashes = RunRNG.row_index_hashes(self._noise_shape)
        st = {"g": torch.zeros(R * E, d, dtype=dt, device=dev), "t": torch.zeros(R * E, dtype=torch.int64, device=dev),
              "disc": torch.ones(R * E, dtype=dt, device=dev), "s": torch.zeros(R * E, dtype=dt, device=dev),
              "segments": torch.zeros(R, dtype=torch.int64, device=dev),
              # step indices < used[r] hold data of run r's batch in the per-step sums
              "used": torch.zeros(R, dtype=torch.int64, device=dev), "p": torch.zeros(R, d, dtype=dt, device=dev)}
        if not self.correct:
            st.update(seg_g=torch.zeros(R, 0, d, dtype=dt, device=dev), seg_s=torch.zeros(R, 0, dtype=dt, device=dev),
                      seg_t=torch.zeros(R, 0, dtype=torch.int64, device=dev))
        st.update(self._sums(self.layout).load([torch.zeros(R, 0, d, dtype=dt)] * self._k, st["used"], dt))
        return st

    def relayout(self, st: dict, layout: Layout) -> dict[str, Tensor]:
        out = super().relayout(st, layout)
        old, new = self._sums(self.layout), self._sums(layout)
        if layout.steps != self.layout.steps:
            arrays = old.dense(st)
            for k in old.keys:
                del out[k]
            out.update(new.load(arrays, st["used"], self.dtype))
        return out

    def _sums(self, layout: Layout):  # noqa: ANN202
        return step_sums(layout, self.runs, self.policy.n_params, self._k)

    # ------------------------------------------------------------------ the agent, over st
    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._close_segments(st, mask & (st["t"] > 0).reshape(mask.shape))  # an unfinished segment still counts

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        """The policy's actions; in the fixed layout only the ``mask`` elements' noise is drawn
        (the others' rows are the engine's to discard: for a Gaussian policy they are its mean)."""
        policy = self.policy
        if not self.deterministic and self._noise_shape is not None:
            if not self.layout.fixed:
                return self._act_rows(st, obs, mask, rng)
            mu = policy.mean(obs, st["W"])
            # ship small H's high level emits on a few of its 500 elements per cycle; the float64
            # Box-Muller of every element's noise was ~10% of the cycle's time
            return normal_where(mu, mu, st["std"], mask, rng, self._noise_shape, self._index_hashes)
        return policy.sample(obs, rng, self.deterministic, mask.any(1), weights=st["W"], std=st["std"])

    def _act_rows(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        """Growing layout: the means and noise of the ``mask`` elements' rows alone (the others'
        rows are zero), the numbers of a draw for every element. A selector's chain emits on
        a few of its elements (ship big Ghavamzadeh: ~1/6 of 2,500): the tile indices, means
        and Box-Muller of all of them were ~1/5 of the cycle."""
        R, E, A = self._noise_shape
        flat = mask.reshape(-1).nonzero().squeeze(-1)
        run, col = torch.div(flat, E, rounding_mode="floor"), flat % E
        rows = obs.reshape(R * E, 1, -1).index_select(0, flat)
        mu = self.policy.mean(rows, st["W"], runs=run).reshape(-1, A)
        z = rng.normal_at(self._noise_shape, run, col, mask.any(1), dtype=mu.dtype, index_hashes=self._index_hashes)
        a = mu + st["std"].index_select(0, run) * z
        return a.new_zeros(R * E, A).index_copy_(0, flat, a).reshape(R, E, A)

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        at = elements(self.layout, mask)  # only the rows of elements that store (growing layout)
        if at.empty:
            return  # nothing stored (e.g. a reset pass)
        r = at.take(tr["reward"]).reshape(-1).to(self.dtype)
        t, disc = at.get(st["t"]), at.get(st["disc"])
        rho = disc * r
        same_dtype = tr["observation"].dtype == tr["action"].dtype == self.dtype
        if not self.layout.fixed and self.policy.sparse_scores and same_dtype:
            self._store_entries(st, tr, at, t, rho)
        else:
            d = self.policy.n_params
            g = self.policy.grad_log_prob(at.take(tr["observation"]), at.take(tr["action"]), runs=at.runs,
                                          weights=st["W"], std=st["std"]).reshape(-1, d)
            G = at.put(st, "g", at.get(st["g"]) + g)  # G_t of each stored element
            G2, r2 = G * G, rho.reshape(-1, 1)
            self._sums(self.layout).add(st, at, t, [r2 * G2, G2] + ([G] if self.correct else []))
            if self.correct:
                st["p"] = at.add_to_runs(st["p"], G * r2)
        at.put(st, "s", at.get(st["s"]) + rho)
        st["used"] = at.max_to_runs(st["used"], t + 1)
        at.put(st, "t", t + 1)
        at.put(st, "disc", disc * self.gamma)
        self._close_segments(st, mask & tr["last"].reshape(mask.shape))

    def _store_entries(self, st: dict, tr: dict, at: Gathered, t: Tensor, rho: Tensor) -> None:
        """:meth:`store_s`'s score and sums in the growing layout on tiles, entry by entry.

        A score ``g`` has ``T A + A`` entries that can be non-zero (a tile per tiling, the std),
        ``G`` those of the tiles its segment visited: ship big Ghavamzadeh's d = 751 columns,
        computed densely, were ~1/3 of its cycle. The numbers are the dense ones: the same ops
        on the same entries, the sums' ``index_put_`` in the same order, and the entries left
        out are zeros whose adds change nothing (``G`` and the sums are never -0.0)."""
        cols, g = self.policy.score_entries(at.take(tr["observation"]), at.take(tr["action"]), at.runs, st["W"],
                                            st["std"])
        rows = at.rows.unsqueeze(1)
        st["g"].index_put_((rows, cols), st["g"][rows, cols] + g)
        G = at.get(st["g"])
        j, c = G.nonzero(as_tuple=True)  # row-major: each sum entry gets its adds in element order
        Gv, r2 = G[j, c], rho.index_select(0, j)
        G2 = Gv * Gv
        self._sums(self.layout).add(st, at, t, [r2 * G2, G2] + ([Gv] if self.correct else []), (j, c))
        if self.correct:
            st["p"].index_put_((at.run.index_select(0, j), c), Gv * r2, accumulate=True)

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        do = run_mask & (st["segments"] > 0)
        grad = self._sums(self.layout).gradient(st, run_mask, do, self._rows_gradient)
        out = stepped({"W": st["W"], "std": st["std"]}, self.step(grad), do)
        if not self.layout.fixed:
            n = st["segments"].to(self.dtype)
            out.update({"info/segments": torch.where(run_mask, n, torch.zeros_like(n)),
                        "info/grad_norm": grad.norm(dim=-1)})
        return out

    def gradient(self) -> Tensor:
        """The current batches' gradient estimates ``[R, d]`` (segments in flight not closed; zero
        for a run without a segment)."""
        st, every = self._open(), torch.ones(self.runs, dtype=torch.bool)
        return self._sums(self.layout).gradient(st, every, st["segments"] > 0, self._rows_gradient)

    def _rows_gradient(self, st: dict, rows: Tensor, sums: list[Tensor], live: Tensor | None, length: int) -> Tensor:
        """The estimate ``[n, d]`` of the runs ``rows [n]`` from their per-step sums ``[n, length, d]``."""
        a, b, *c = sums
        base = a / b
        base = torch.where(torch.isfinite(base) if live is None else live & torch.isfinite(base), base, 0.0)
        segments = st["segments"].index_select(0, rows)
        n = segments.clamp(min=1).to(base.dtype).unsqueeze(-1)
        if c:
            return (st["p"].index_select(0, rows) - (base * c[0]).sum(1)) / n
        seg = {k: self.layout.slots_of(st[k]).index_select(0, rows) for k in SEGMENT_KEYS}
        valid = torch.arange(seg["seg_g"].shape[1]).unsqueeze(0) < segments.unsqueeze(1)
        cum = base.cumsum(1)  # cum[t] = sum_{k<=t} b_k
        idx = (seg["seg_t"] - 1).clamp(0, length - 1).unsqueeze(-1).expand_as(seg["seg_g"])
        inner = seg["seg_s"].unsqueeze(-1) - torch.gather(cum, 1, idx)
        return torch.where(valid.unsqueeze(-1), seg["seg_g"] * inner, torch.zeros_like(seg["seg_g"])).sum(1) / n

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        self._drop_batches(st, run_mask)

    def clear_s(self, st: dict, runs: Tensor) -> None:
        at = elements(self.layout, runs.unsqueeze(1).expand(self.runs, self.envs))
        if not at.empty:
            for k, v in RESTART.items():
                at.fill(st, k, v)
        self._drop_batches(st, runs)

    def cut_s(self, st: dict, run_mask: Tensor) -> None:
        self._close_segments(st, (st["t"] > 0).reshape(self.runs, -1) & run_mask.reshape(self.runs, 1))

    # ------------------------------------------------------------------ helpers
    def _close_segments(self, st: dict, end: Tensor) -> None:
        """End the segments of the elements in ``end [R, E]`` and restart their statistics."""
        at = elements(self.layout, end)
        if at.empty:
            return
        if self.correct:
            st["segments"] = st["segments"] + end.sum(1)
        else:  # keep (G_T, sum rho, T) per segment; not in place: the masked reset pass closes segments too
            R, E = end.shape
            values = (st["g"].reshape(R, E, -1), st["s"].reshape(R, E), st["t"].reshape(R, E))
            append_slots(st, self.layout, end, "segments", dict(zip(SEGMENT_KEYS, values)))
        for k, v in RESTART.items():
            at.fill(st, k, v)

    def _drop_batches(self, st: dict, runs: Tensor) -> None:
        """Clear the batch statistics of the runs in ``runs [R]``."""
        self._sums(self.layout).drop(st, runs)
        st["p"] = st["p"].masked_fill(runs.unsqueeze(-1), 0.0)
        st["used"] = st["used"].masked_fill(runs, 0)
        st["segments"] = st["segments"].masked_fill(runs, 0)
