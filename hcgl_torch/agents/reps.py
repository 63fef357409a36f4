"""Episodic REPS: KL-bounded reweighting of the search distribution.

The dual ``g(eta) = eta eps + eta log mean exp((J_i - Jmax) / eta) + Jmax`` is convex in
``eta`` with ``g'(eta) = eps + log mean w - sum w r / (eta sum w)`` (``r = J - Jmax``,
``w = exp(r / eta)``) increasing from ``eps + log(k / N)`` (``k`` = number of maxima) at
``0+`` to ``eps`` at infinity. The original minimises it with scipy's L-BFGS-B from
``eta0 = 1`` over ``eta >= 1.19e-7`` (float32 eps); here the same minimiser is found batched
over runs by bracketing the sign change of ``g'`` on ``log eta`` (to float64 precision): the
bound if ``g'(bound) >= 0``, else the root ``g'(eta*) = 0``, where
``KL(p || uniform) = eps`` for ``p_i ∝ w_i``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from hcgl_torch.agents.black_box import BlackBoxAgent
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution
from hcgl_torch.agents.policies import ParametricPolicy

#: The lower bound of eta used by the original (``np.finfo(np.float32).eps``).
ETA_MIN = 1.1920928955078125e-07
#: the most times the bracket's upper end is multiplied by 8
EXPANSIONS = 200
#: interior points per cut of the bracket, and the cuts (:func:`solve_eta`)
POINTS, ROUNDS = 255, 8


def _grad_r(eta: Tensor, r: Tensor, valid: Tensor, n: Tensor, eps: float) -> Tensor:
    """``g'(eta)`` from centred returns ``r [R, N]`` (``n [R]`` valid slots per run); with
    ``eta [R, P]``, ``r, valid [R, 1, N]`` and ``n [R, 1]``: at P values per run at once."""
    w = torch.where(valid, torch.exp(r / eta.unsqueeze(-1)), torch.zeros_like(r))
    sum_w = w.sum(-1)
    return eps + torch.log(sum_w / n) - (w * r).sum(-1) / (eta * sum_w)


def solve_eta(j: Tensor, valid: Tensor, eps: float, sync_free: bool = False) -> Tensor:
    """The minimiser ``eta* [R]`` (float64) of the REPS dual over ``eta >= ETA_MIN``, batched over runs.

    The root of the increasing ``g'`` on ``log eta`` is bracketed, then the bracket is cut
    :data:`ROUNDS` times at :data:`POINTS` equally spaced interior points, all evaluated at once
    (255 points and 8 rounds shrink it by ``256^8 = 2^64``, float64 resolution, like 64
    bisection steps but in 8 batched evaluations instead of 64 small ones).

    :param j: returns ``[R, N]``.
    :param valid: which slots hold a return ``[R, N]`` (runs with none get ``eta = 1``).
    :param eps: the KL bound.
    :param sync_free: evaluate all the bracket's expansions at once instead of expanding until
        every run's root is bracketed (no host sync, for a compiled graph; the same bracket).
    """
    j = j.to(torch.float64)
    has = valid.any(1)
    valid = valid | ~has.unsqueeze(1)  # dummy slot for empty runs (result overwritten)
    j_max = torch.where(valid, j, torch.full_like(j, -torch.inf)).max(1).values
    r = torch.where(valid, j - j_max.unsqueeze(1), torch.zeros_like(j))  # r = J - Jmax, 0 on empty slots
    n = valid.sum(1).to(torch.float64)

    def grad(log_eta: Tensor) -> Tensor:
        return _grad_r(log_eta.exp(), r, valid, n, eps)

    lo = torch.full(j.shape[:1], math.log(ETA_MIN), dtype=torch.float64, device=j.device)
    at_bound = grad(lo) >= 0
    hi = torch.log((-r.amin(1)).clamp_min(1.0))  # r spans [min, 0]
    if sync_free:  # hi, hi + log 8, ... summed in the loop's order; the first with g' >= 0
        steps = torch.full((j.shape[0], EXPANSIONS), math.log(8.0), dtype=torch.float64, device=j.device)
        cand = torch.cumsum(torch.cat([hi.unsqueeze(1), steps], 1), 1)  # [R, EXPANSIONS + 1]
        ok = _grad_r(cand.exp(), r.unsqueeze(1), valid.unsqueeze(1), n.unsqueeze(1), eps) >= 0
        last = torch.arange(EXPANSIONS + 1, device=j.device) == EXPANSIONS
        ok = ok | last  # the loop stops after EXPANSIONS expansions either way
        hi = cand.gather(1, ok.to(torch.int8).argmax(1, keepdim=True)).squeeze(1)
    else:
        for _ in range(EXPANSIONS):  # g' -> eps > 0 at infinity: expand until the root is bracketed
            low_hi = grad(hi) < 0
            if not bool(low_hi.any()):
                break
            hi = torch.where(low_hi, hi + math.log(8.0), hi)
    frac = torch.arange(1, POINTS + 1, dtype=torch.float64, device=j.device) / (POINTS + 1)
    rows = torch.arange(j.shape[0], device=j.device)
    r3, valid3, n2 = r.unsqueeze(1), valid.unsqueeze(1), n.unsqueeze(1)
    for _ in range(ROUNDS):
        pts = lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * frac  # [R, P]
        nonneg = _grad_r(pts.exp(), r3, valid3, n2, eps) >= 0
        # first point with g' >= 0 (P if none): the root lies between it and the point before
        first = torch.where(nonneg.any(1), nonneg.to(torch.int8).argmax(1), POINTS)
        new_lo = torch.where(first > 0, pts[rows, (first - 1).clamp(min=0)], lo)
        hi = torch.where(first < POINTS, pts[rows, first.clamp(max=POINTS - 1)], hi)
        lo = new_lo
    eta = torch.where(at_bound, torch.full_like(lo, ETA_MIN), (0.5 * (lo + hi)).exp())
    return torch.where(has, eta, torch.ones_like(eta))


class REPS(BlackBoxAgent):
    """Episodic REPS: ``eta* = argmin g(eta)`` (see :func:`solve_eta`), weights
    ``d_i = exp((J_i - Jmax) / eta*)``, then the weighted MLE of the distribution.

    :param policy: policy bound to each element's ``theta`` (``act_with``).
    :param distribution: Gaussian search distribution.
    :param eps: KL bound of the update.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: see :class:`~hcgl_torch.agents.black_box.BlackBoxAgent`.
    :param dtype: dtype of the parameters (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    def __init__(
        self,
        policy: ParametricPolicy,
        distribution: GaussianDiagonalDistribution,
        eps: float,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(policy, distribution, runs, gamma, fit_partial, dtype)
        self.eps = float(eps)

    def _fit_rows(self, sub: dict[str, Tensor], valid: Tensor, do: Tensor) -> dict[str, Tensor]:
        j, j_max = self._returns(sub, valid, do)
        # [rows, 255, C] exponentials per bracket cut: a fixed-layout fit passes the fitting runs' rows alone
        eta = torch.where(do, solve_eta(j, valid, self.eps, sync_free=self.layout.fixed), 1.0)
        w = torch.where(valid, torch.exp((j - j_max.unsqueeze(1)) / eta.unsqueeze(1)), torch.zeros_like(j))
        return {**self._mle(sub, w, do), "eta": eta}
