"""Step rules turning a per-run gradient ``g [R, d]`` into a parameter update ``[R, d]``."""

from __future__ import annotations

import torch
from torch import Tensor


class StepRule:
    """Base class: ``delta = rule(g)`` per run (row)."""

    def __call__(self, grad: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


class AdaptiveStep(StepRule):
    """A step of fixed norm ``sqrt(eps)`` along the gradient (the original's
    ``AdaptiveParameter(eps)``).

    ``delta = g / (2 lambda)`` with ``lambda = max(sqrt(g.g / (4 eps)), 1e-8)``, i.e.
    ``sqrt(eps) g / ||g||`` with the original's guard (``||g|| = 0`` gives ``delta = 0``). The norm
    is over each run's full gradient vector.

    :param eps: squared step norm.
    """

    def __init__(self, eps: float) -> None:
        self.eps = float(eps)

    def __call__(self, grad: Tensor) -> Tensor:
        g = grad.to(torch.float64)
        lam = torch.sqrt((g * g).sum(-1, keepdim=True) / (4.0 * self.eps)).clamp_min(1e-8)
        return (g / (2.0 * lam)).to(grad.dtype)


class LearningRate(StepRule):
    """A plain step ``delta = alpha g``.

    :param alpha: learning rate.
    """

    def __init__(self, alpha: float) -> None:
        self.alpha = float(alpha)

    def __call__(self, grad: Tensor) -> Tensor:
        return self.alpha * grad


def as_step(step: StepRule | float) -> StepRule:
    """A step rule from a rule or a float (``float`` -> :class:`AdaptiveStep`)."""
    return step if isinstance(step, StepRule) else AdaptiveStep(float(step))


def stepped(params: dict[str, Tensor], step: Tensor, due: Tensor) -> dict[str, Tensor]:
    """Each parameter ``[R, ...]`` of ``params`` moved by its columns of ``step [R, n]`` (in
    order, row-major) where ``due [R]``; the others unchanged. Each one on its own, not sliced
    out of one concatenated result: AOTInductor returned such slices as wrong views."""
    out, at, due = {}, 0, due.unsqueeze(-1)
    for key, p in params.items():
        flat, n = p.reshape(p.shape[0], -1), p[0].numel()
        out[key] = torch.where(due, flat + step[:, at:at + n], flat).reshape(p.shape)
        at += n
    return out
