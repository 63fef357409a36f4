"""RWR: reward-weighted regression of the search distribution."""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.black_box import BlackBoxAgent
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution
from hcgl_torch.agents.policies import ParametricPolicy


class RWR(BlackBoxAgent):
    """Episodic RWR: weights ``d_i = exp(beta (J_i - max J))``, then the weighted MLE
    (:func:`~hcgl_torch.agents.distributions.guarded_mle`).

    :param policy: policy bound to each element's ``theta`` (``act_with``).
    :param distribution: Gaussian search distribution.
    :param beta: inverse temperature.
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
        beta: float,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(policy, distribution, runs, gamma, fit_partial, dtype)
        self.beta = float(beta)

    def _fit_rows(self, sub: dict[str, Tensor], valid: Tensor, do: Tensor) -> dict[str, Tensor]:
        j, j_max = self._returns(sub, valid, do)
        w = torch.where(valid, torch.exp(self.beta * (j - j_max.unsqueeze(1))), torch.zeros_like(j))
        return self._mle(sub, w, do)
