"""GPOMDP with the per-step componentwise baseline, memory-bounded for long episodes.

For segment i (a sub-episode, or the part of one between fits) and its step t (counted from
the segment start): ``rho_it = gamma^t r_it``, ``G_it = sum_{k<=t} grad log pi(a_ik | s_ik)``,
``b_t = sum_i rho_it G_it^2 / sum_i G_it^2`` (over segments that reached t; non-finite -> 0).

``estimator="correct"``: ``grad = (1/N) sum_i sum_t G_it (rho_it - b_t)``, accumulated online
per run and step index as ``A_t = sum_i rho_it G_it^2``, ``B_t = sum_i G_it^2``,
``C_t = sum_i G_it`` and ``P = sum_it G_it rho_it``, so that
``grad = (P - sum_t (A_t / B_t) C_t) / N``. Memory: ``3 d`` numbers per (run, step index)
that the run's current batch reached (:class:`~hcgl_torch.agents.step_sums.StepSums`: ``3 d
sum_r T_r``, ``T_r`` the longest segment of run r's batch), plus ``3 n T d`` at a fit of n runs,
never ``R N T d``.

``estimator="2018"``: the estimator the original executed (a missing array copy made every
stored partial score alias the final one): ``grad = (1/N) sum_i G_{i,T_i} sum_t (rho_it - b_t)``;
per segment ``G_{i,T_i}``, ``sum_t rho_it`` and ``T_i`` are kept and ``sum_{t<T_i} b_t`` is a
cumulative sum of ``b`` once the batch is complete. ``b_t`` still uses the correct partial
scores (``A_t``, ``B_t``), as in the original.

``N`` counts the segments of the batch. Sub-episodes still in flight at a fit (with E > 1
elements, or fits on step counts) are by default not cut (``fit_partial=False``): they keep
their score and step index and count as a segment of the batch in which they end ("correct":
the terms of their steps before the fit are already in this batch's sums, the rest go to the
next; "2018": the whole segment goes to the batch where it ends). ``fit_partial=True`` cuts
them instead: the head counts as a segment of this batch, the rest continues as a fresh
segment (score, step index and discount restart). The original kept such a cut head only in
the baseline sums, not in the gradient or ``N``. The paper's settings (fit on episode counts,
one element) never have a segment in flight at a fit, so all of these agree there.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import as_mask, grow_slots, transition_reward
from hcgl_torch.agents.policies import DiagonalGaussianPolicy
from hcgl_torch.agents.step_sums import StepSums
from hcgl_torch.agents.steps import StepRule, as_step
from hcgl_torch.rng import RunRNG

ESTIMATORS = ("correct", "2018")


class GPOMDP(Agent):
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
        super().__init__(runs, gamma)
        if estimator not in ESTIMATORS:
            raise ValueError(f"GPOMDP: estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.dtype_given, dtype = dtype, dtype or torch.float32
        policy.build(self.runs, dtype)
        self.policy = policy
        self.step = as_step(step)
        self.estimator = estimator
        self.fit_partial = bool(fit_partial)
        self.dtype = dtype
        self._ready = False

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        super().setup(obs_dim, action_dim, envs, rng)
        if action_dim != self.policy.action_dim:
            raise ValueError(f"GPOMDP: action_dim {action_dim} != policy's {self.policy.action_dim}")
        self._ready = True
        self.clear()

    def _device(self) -> torch.device:
        return self.policy.weights.device

    def clear(self, runs: Tensor | None = None) -> None:
        if not self._ready:
            return
        if runs is not None:  # those runs' in-flight segments and batch statistics only
            runs = runs.reshape(self.runs).to(self._t.device)
            in_flight = runs.unsqueeze(1).expand_as(self._t)
            self._g.masked_fill_(in_flight.unsqueeze(-1), 0.0)
            self._t.masked_fill_(in_flight, 0)
            self._s.masked_fill_(in_flight, 0.0)
            self._disc.masked_fill_(in_flight, 1.0)
            self._reset_runs(runs, runs.nonzero().squeeze(-1))
            return
        R, E, d, dev, dt = self.runs, self.envs, self.policy.n_params, self._device(), self.dtype
        self._g = torch.zeros(R, E, d, dtype=dt, device=dev)  # running score G per element
        self._t = torch.zeros(R, E, dtype=torch.int64, device=dev)  # step index in the segment
        self._disc = torch.ones(R, E, dtype=dt, device=dev)
        self._s = torch.zeros(R, E, dtype=dt, device=dev)  # sum_t rho_t of the segment
        self._segments = torch.zeros(R, dtype=torch.int64, device=dev)
        # per run: step indices < _used hold data in A, B, C (what a fit reads and resets)
        self._used = torch.zeros(R, dtype=torch.int64, device=dev)
        self.sums = StepSums(R, d, 3 if self.estimator == "correct" else 2, dt, dev)  # A, B (, C)
        self._p = torch.zeros(R, d, dtype=dt, device=dev)
        self._cap = 0  # 2018: per-segment buffers
        self._seg_g = torch.zeros(R, 0, d, dtype=dt, device=dev)
        self._seg_s = torch.zeros(R, 0, dtype=dt, device=dev)
        self._seg_t = torch.zeros(R, 0, dtype=torch.int64, device=dev)

    # ------------------------------------------------------------------ protocol
    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        active = None if mask is None else RunRNG.active_from(mask, self.runs)
        return self.policy.sample(obs, self.rng, self.deterministic, active)

    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        mask = as_mask(mask, self.runs, self.envs)
        self._close(mask & (self._t > 0))  # an unfinished segment still counts

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        R, E = self.runs, self.envs
        mask = as_mask(mask, R, E)
        # only the rows of elements that stored a transition are touched (with a selector or
        # an alarm-gated level, few of them per cycle), never the whole [R, E, d] state
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        if rows.numel() == 0:
            return  # nothing stored (e.g. a reset pass)
        run = torch.div(rows, E, rounding_mode="floor")
        obs = transition["observation"].reshape(R * E, 1, -1).index_select(0, rows)
        action = transition["action"].reshape(R * E, 1, -1).index_select(0, rows)
        g = self.policy.grad_log_prob(obs, action, runs=run)[:, 0]  # [n, d]
        r = transition_reward(transition, R, E).reshape(-1).index_select(0, rows).to(self.dtype)
        g_all = self._g.view(R * E, -1)
        g = g_all.index_select(0, rows) + g  # G_t of each stored element
        g_all.index_copy_(0, rows, g)
        t = self._t.view(-1).index_select(0, rows)
        disc = self._disc.view(-1).index_select(0, rows)
        rho = disc * r
        g2 = g**2
        correct = self.estimator == "correct"
        self.sums.add(run, t, [rho.unsqueeze(-1) * g2, g2] + ([g] if correct else []))
        if correct:
            self._p.index_add_(0, run, g * rho.unsqueeze(-1))
        self._s.view(-1).index_add_(0, rows, rho)
        self._used.scatter_reduce_(0, run, t + 1, reduce="amax")
        self._t.view(-1).index_add_(0, rows, torch.ones_like(t))
        self._disc.view(-1).index_copy_(0, rows, disc * self.gamma)
        self._close(mask & as_mask(transition["last"], R, E))

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        run_mask = run_mask.reshape(self.runs).to(torch.bool).to(self._t.device)
        if self.fit_partial:
            self._close((self._t > 0) & run_mask.unsqueeze(1))  # cut segments restart
        n = self._segments.to(self.dtype)
        do = run_mask & (self._segments > 0)
        # runs fit at different cycles: only the fitting runs' [T, d] statistics are read
        rows = run_mask.nonzero().squeeze(-1)
        grad = torch.zeros_like(self._p)
        grad.index_copy_(0, rows, self.gradient(rows))
        grad = torch.where(do.unsqueeze(-1), grad, torch.zeros_like(grad))
        self.policy.set_flat(self.policy.get_flat() + self.step(grad), do)
        info = {"segments": torch.where(run_mask, n, torch.zeros_like(n)), "grad_norm": grad.norm(dim=-1)}
        self._reset_runs(run_mask, rows)
        return info

    def gradient(self, runs: Tensor | None = None) -> Tensor:
        """The current batch's gradient estimate ``[R, d]`` (without closing segments).

        :param runs: optional run indices ``[n]``; the estimate of those runs only, ``[n, d]``.
        """
        if runs is None:
            runs = torch.arange(self.runs, device=self._p.device)
        segments = self._segments.index_select(0, runs)
        n = segments.to(self.dtype).unsqueeze(-1)
        p = self._p.index_select(0, runs)
        if runs.numel() == 0:
            return torch.zeros_like(p)
        used = int(self._used.index_select(0, runs).max())
        if used == 0:
            return torch.zeros_like(p)
        a, b, *c = self.sums.dense(runs, used)  # [n, T, d] each
        base = a.div_(b)
        base.masked_fill_(~torch.isfinite(base), 0.0)
        if c:
            return (p - base.mul_(c[0]).sum(1)) / n
        seg_g, seg_t = self._seg_g.index_select(0, runs), self._seg_t.index_select(0, runs)
        valid = torch.arange(self._cap, device=n.device).unsqueeze(0) < segments.unsqueeze(1)
        cum = base.cumsum_(1)  # cum[t] = sum_{k<=t} b_k
        idx = (seg_t - 1).clamp(0, cum.shape[1] - 1).unsqueeze(-1).expand_as(seg_g)
        inner = self._seg_s.index_select(0, runs).unsqueeze(-1) - torch.gather(cum, 1, idx)
        terms = torch.where(valid.unsqueeze(-1), seg_g * inner, torch.zeros_like(seg_g))
        return terms.sum(1) / n

    def parameter_norm(self) -> Tensor:
        return self.policy.get_flat().norm(dim=-1)

    # ------------------------------------------------------------------ helpers
    def _close(self, end: Tensor) -> None:
        """End the segments of the elements in ``end [R, E]`` and restart their statistics."""
        r_idx, e_idx = end.nonzero(as_tuple=True)
        if r_idx.numel() == 0:
            return
        if self.estimator == "2018":  # keep (G_T, sum rho, T) per segment
            k = end.sum(1)
            need = int((self._segments + k).max())
            if need > self._cap:
                new = max(need, 2 * self._cap, 8)
                pad = new - self._cap
                self._seg_g = grow_slots(self._seg_g, pad)
                self._seg_s = grow_slots(self._seg_s, pad)
                self._seg_t = grow_slots(self._seg_t, pad)
                self._cap = new
            pos = self._segments.unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
            p = pos[r_idx, e_idx]
            self._seg_g[r_idx, p] = self._g[r_idx, e_idx]
            self._seg_s[r_idx, p] = self._s[r_idx, e_idx]
            self._seg_t[r_idx, p] = self._t[r_idx, e_idx]
        self._segments = self._segments + end.sum(1)
        self._g[r_idx, e_idx] = 0.0
        self._t[r_idx, e_idx] = 0
        self._s[r_idx, e_idx] = 0.0
        self._disc[r_idx, e_idx] = 1.0

    def _reset_runs(self, run_mask: Tensor, rows: Tensor) -> None:
        """Clear the batch statistics of the runs in ``run_mask`` (``rows``: their indices)."""
        self.sums.drop(rows)
        self._p.index_fill_(0, rows, 0.0)
        self._used.index_fill_(0, rows, 0)
        self._segments = torch.where(run_mask, torch.zeros_like(self._segments), self._segments)
