"""PGPE: policy gradient with parameter-based exploration (componentwise optimal baseline)."""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.black_box import BlackBoxAgent, masked_mean
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution, gaussian_grad_log_prob
from hcgl_torch.agents.policies import ParametricPolicy
from hcgl_torch.agents.steps import StepRule, as_step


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

    def _update(self, rows: Tensor, theta: Tensor, j: Tensor, j_max: Tensor, valid: Tensor) -> dict[str, Tensor]:
        omega = self.distribution.get_flat(rows).to(torch.float64)  # [k, 2d]
        d = self.distribution.dim
        origin = self._buf_origin[rows, : j.shape[1]].to(torch.float64)
        origin = torch.where(valid.unsqueeze(-1), origin, omega.unsqueeze(1))  # [k, C, 2d]
        g = gaussian_grad_log_prob(theta.to(torch.float64), origin[..., :d], origin[..., d:])  # [k, C, 2d]
        g2 = g**2
        jj = j.unsqueeze(-1)
        baseline = masked_mean(jj * g2, valid) / masked_mean(g2, valid)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        grad = masked_mean(g * (jj - baseline.unsqueeze(1)), valid)
        self.distribution.set_flat(omega + self.step(grad), rows=rows)
        return {"grad_norm": grad.norm(dim=-1)}
