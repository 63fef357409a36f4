"""PGPE: policy gradient with parameter-based exploration (componentwise optimal baseline)."""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.black_box import BlackBoxAgent, masked_mean
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution, gaussian_grad_log_prob
from hcgl_torch.agents.policies import ParametricPolicy
from hcgl_torch.agents.steps import StepRule, as_step, stepped


class PGPE(BlackBoxAgent):
    """PGPE with the componentwise baseline of the original.

    With ``g_i = grad log p(theta_i)`` (w.r.t. ``[mu, sigma]``, at the parameters theta_i was
    drawn from: the current ones with one element; with E > 1 a sub-episode that began
    before the last fit keeps the score of its own sampling distribution):
    ``b = mean(J_i g_i^2) / mean(g_i^2)`` (non-finite -> 0), ``grad = mean(g_i (J_i - b))``,
    ``[mu, sigma] += step(grad)``. Computed in float64.

    :param policy: policy bound to each element's ``theta`` (``act_with``).
    :param distribution: Gaussian search distribution.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: see :class:`~hcgl_torch.agents.black_box.BlackBoxAgent`.
    :param dtype: dtype of the parameters (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    records_origin = True

    def __init__(
        self,
        policy: ParametricPolicy,
        distribution: GaussianDiagonalDistribution,
        step: StepRule | float,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(policy, distribution, runs, gamma, fit_partial, dtype)
        self.step = as_step(step)

    def _fit_rows(self, sub: dict[str, Tensor], valid: Tensor, do: Tensor) -> dict[str, Tensor]:
        mu, sigma = sub["mu"].to(torch.float64), sub["sigma"].to(torch.float64)
        vd = valid.unsqueeze(-1)
        origin_mu = torch.where(vd, sub["_buf_origin_mu"].to(torch.float64), mu.unsqueeze(1))  # [k, C, d]
        origin_sigma = torch.where(vd, sub["_buf_origin_sigma"].to(torch.float64), sigma.unsqueeze(1))
        g = gaussian_grad_log_prob(sub["_buf_theta"].to(torch.float64), origin_mu, origin_sigma)  # [k, C, 2d]
        g2 = g**2
        jj = sub["_buf_j"].to(torch.float64).unsqueeze(-1)
        baseline = masked_mean(jj * g2, valid) / masked_mean(g2, valid)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        grad = masked_mean(g * (jj - baseline.unsqueeze(1)), valid)
        grad = torch.where(do.unsqueeze(-1), grad, 0.0)  # the others' 0/0 must not reach the step rule
        new = stepped({"mu": mu, "sigma": sigma}, self.step(grad), do)
        return {"mu": new["mu"].to(sub["mu"].dtype), "sigma": new["sigma"].to(sub["sigma"].dtype),
                "grad_norm": grad.norm(dim=-1)}
