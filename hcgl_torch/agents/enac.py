"""Episodic natural actor-critic (eNAC; Peters & Schaal 2008, as MushroomRL defines it).

With the segments of :mod:`hcgl_torch.agents.reinforce` (score ``S_i``, discounted return
``J_i``), eNAC regresses the returns on ``psi_i = [S_i, 1]``::

    [w, v] = pinv(Psi) J        Psi = [psi_1; ...; psi_N]  (N x (d + 1)),  J = [J_1 .. J_N]

``w`` is the natural gradient (the least-squares fit of ``J_i - v`` by ``S_i . w`` is
``F^+ g`` for the Fisher matrix ``F = Psi^T Psi``, so no Fisher matrix is formed) and ``v``
the baseline; the step rule then moves ``[W, std]`` by ``step(w)``. ``pinv`` is the
minimum-norm least-squares solution, so a batch with fewer segments than ``d + 1``
or collinear scores (a singular Fisher matrix) still has one; singular values up to
``1e-15`` times the largest count as zero (NumPy's ``pinv`` default, which MushroomRL calls).
MushroomRL's optional critic features (``psi_i = [S_i, phi_c(s_i0)]``) are not ported: the
critic is the constant 1.

A run's least squares is the one it would solve alone: on the Runner the base class hands the
estimator the runs with the same segment count as one batch of equal-sized matrices, never
padded; in the masked engine's fixed layout every run's ``N + 1`` slots, the unused ones as
zero rows of ``Psi`` and ``J`` (the same minimum-norm solution, to float rounding: a zero row
changes no singular value), with no host sync.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.reinforce import EpisodicPolicyGradient

#: singular values at most this fraction of the largest are zero (NumPy's pinv default)
RCOND = 1e-15


class ENAC(EpisodicPolicyGradient):
    """Episodic natural actor-critic: ``[w, v] = pinv([S, 1]) J`` and a step rule on ``[W, std]``
    along the natural gradient ``w`` (:mod:`hcgl_torch.agents.enac`).

    :param policy: the Gaussian policy whose ``[W, std]`` is learned.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: cut in-flight segments at a fit (:mod:`hcgl_torch.agents.reinforce`).
    :param dtype: dtype of the parameters and scores (default: the environment's).

    Examples:
        >>> import torch
        >>> from hcgl_torch.agents import ENAC, LearningRate, DiagonalGaussianPolicy, Identity
        >>> agent = ENAC(DiagonalGaussianPolicy(Identity(1), std_init=0.5), LearningRate(0.1), gamma=0.99)
        >>> score = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]], dtype=torch.float64)
        >>> ret = torch.tensor([[3.0, 4.0, 6.0]], dtype=torch.float64)  # J = S . [2, 3] + 1
        >>> agent.estimate(score, ret).round(decimals=6)
        tensor([[2., 3.]], dtype=torch.float64)
    """

    def estimate(self, score: Tensor, ret: Tensor, valid: Tensor | None = None) -> Tensor:
        one = torch.ones_like(score[..., :1]) if valid is None else valid.unsqueeze(-1).to(score.dtype)
        psi = torch.cat([score, one], -1)  # [S_i, 1]; zero rows on unused slots
        w_v = torch.linalg.pinv(psi, rtol=RCOND) @ ret.unsqueeze(-1)  # [k, d + 1, 1]
        return w_v[:, :-1, 0]
