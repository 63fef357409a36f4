"""Search distributions over policy parameters, batched over runs (``mu, sigma [R, d]``)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.rng import RunRNG


def _expand(p: Tensor, theta: Tensor) -> Tensor:
    """``p [R, d]`` viewed to broadcast against ``theta [R, ..., d]`` (per-sample ``p`` as is)."""
    if p.dim() == theta.dim():
        return p
    return p.reshape(p.shape[0], *([1] * (theta.dim() - 2)), p.shape[-1])


def gaussian_grad_log_prob(theta: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """``[d/dmu, d/dsigma] log N(theta; mu, diag sigma^2)`` for ``theta [R, ..., d]``, ``mu, sigma [R, d]``
    (or per sample, shaped like ``theta``).

    ``d/dmu = (theta - mu) / sigma^2``; ``d/dsigma = (theta - mu)^2 / sigma^3 - 1 / sigma``.
    """
    mu, sigma = _expand(mu, theta), _expand(sigma, theta)
    delta = theta - mu
    return torch.cat([delta / sigma**2, delta**2 / sigma**3 - 1.0 / sigma], dim=-1)


def weighted_mle(theta: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted Gaussian MLE of the original (unbiased normaliser), per run.

    ``mu = sum d theta / sum d``; ``sigma = sqrt(sum d (theta - mu)^2 / Z)`` with
    ``Z = sum d - sum d^2 / sum d``. Slots with zero weight do not count.

    :param theta: samples ``[R, N, d]``.
    :param weights: non-negative weights ``[R, N]``.
    :return: ``mu [R, d]``, ``sigma [R, d]`` (NaN where ``Z <= 0``) and ``Z [R]``.
    """
    w = weights.unsqueeze(-1)
    sum_d = weights.sum(-1)
    z = sum_d - (weights**2).sum(-1) / sum_d
    mu = (w * theta).sum(1) / sum_d.unsqueeze(-1)
    var = (w * (theta - mu.unsqueeze(1)) ** 2).sum(1) / z.unsqueeze(-1)
    return mu, var.sqrt(), z


def guarded_mle(theta: Tensor, weights: Tensor, old_mu: Tensor, old_sigma: Tensor, do: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
    """The weighted MLE update: :func:`weighted_mle` in float64 with its guards. Runs outside
    ``do`` or with no positive weight keep both parameters; where ``Z`` is not positive (a
    single effective sample; NaN in the original) or ``sigma`` not finite the old ``sigma``
    stays, where ``mu`` is not finite the old ``mu``.

    :param theta: samples ``[R, N, d]``.
    :param weights: weights ``[R, N]`` (zero for empty slots).
    :param old_mu: the current ``mu [R, d]``.
    :param old_sigma: the current ``sigma [R, d]``.
    :param do: the runs to update ``[R]`` (default all).
    :return: the new ``mu`` and ``sigma`` (in the old ones' dtypes) and ``Z [R]``.
    """
    w = weights.to(torch.float64)
    mu, sigma, z = weighted_mle(theta.to(torch.float64), w)
    sigma_ok = (z > 0).unsqueeze(-1) & torch.isfinite(sigma)
    sigma = torch.where(sigma_ok, sigma, old_sigma.to(torch.float64))
    mu = torch.where(torch.isfinite(mu), mu, old_mu.to(torch.float64))
    ok = w.sum(-1) > 0
    ok = (ok if do is None else ok & do).unsqueeze(-1)
    return torch.where(ok, mu.to(old_mu.dtype), old_mu), torch.where(ok, sigma.to(old_sigma.dtype), old_sigma), z


def init_tensor(value) -> Tensor:  # noqa: ANN001
    """An init value as a tensor: a tensor as given, anything else (floats, lists) in float64,
    so that building the parameters in float64 keeps the given values exactly (in float32 the
    rounding is that of a float32 tensor made from them)."""
    return value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=torch.float64)


def per_run(value: Tensor, runs: int, shape: tuple[int, ...], name: str) -> Tensor:
    """An init value as ``[R, *shape]``: given per run (``[R, *shape]``), or one value for every
    run (``shape``, flat, or a scalar for every entry)."""
    if value.dim() == len(shape) + 1:
        if value.shape[0] != runs:
            raise ValueError(f"{name}: leading dim {value.shape[0]} is not the run count {runs}")
        return value.reshape(runs, *shape).clone()
    return value.reshape(() if value.numel() == 1 else shape).expand(runs, *shape).clone()


class GaussianDiagonalDistribution(nn.Module):
    """``theta ~ N(mu, diag(sigma^2))`` per run; ``sigma`` is raw (it may cross zero).

    The parameter vector is ``[mu, sigma]`` (size ``2 d``).

    :param mu: initial mean ``[d]`` (or ``[R, d]``).
    :param sigma: initial std ``[d]`` (or ``[R, d]``, or a scalar).
    """

    def __init__(self, mu: Tensor | list[float], sigma: Tensor | list[float] | float) -> None:
        super().__init__()
        self._mu_init = init_tensor(mu)
        self._sigma_init = init_tensor(sigma)
        self.dim = int(self._mu_init.shape[-1]) if self._mu_init.dim() else 1
        self.build(1)

    def build(self, runs: int, dtype: torch.dtype = torch.float32) -> None:
        """(Re)allocate ``mu, sigma [R, d]`` from the init values (called by the agent)."""
        self.mu = nn.Parameter(per_run(self._mu_init.to(dtype), runs, (self.dim,), "mu"), requires_grad=False)
        self.sigma = nn.Parameter(per_run(self._sigma_init.to(dtype), runs, (self.dim,), "sigma"), requires_grad=False)
        self.runs = int(runs)

    # ------------------------------------------------------------------ draws
    def sample(self, rng: RunRNG, envs: int, active: Tensor | None = None, mu: Tensor | None = None,
               sigma: Tensor | None = None) -> Tensor:
        """``theta [R, envs, d]``; run r's stream advances iff ``active[r]`` (default all).
        ``mu`` / ``sigma``: use these instead of the distribution's own."""
        mu = self.mu if mu is None else mu
        sigma = self.sigma if sigma is None else sigma
        z = rng.normal((self.runs, envs, self.dim), active, dtype=mu.dtype)
        return mu.unsqueeze(1) + sigma.unsqueeze(1) * z.to(mu.device)

    # ------------------------------------------------------------------ parameters
    def get_flat(self) -> Tensor:
        """``[mu, sigma]`` ``[R, 2d]``."""
        return torch.cat([self.mu.detach(), self.sigma.detach()], dim=-1).clone()
