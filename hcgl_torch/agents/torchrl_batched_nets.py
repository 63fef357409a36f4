"""Run-stacked TorchRL networks: every layer holds ``[R, ...]`` weights and maps inputs whose
leading dim is the run dim, so R independent networks are one module and one call.

* :class:`RunLinear` -- ``R`` linear maps in one ``baddbmm``; TorchRL's ``MLP`` builds
  run-stacked MLPs with it as ``layer_class`` (:func:`run_mlp`).
* :class:`NoiseTanhNormal` -- TorchRL's ``TanhNormal`` whose draw is ``tanh(loc + scale *
  noise)`` with the standard-normal ``noise`` given as an input. The caller draws the noise
  from the run's own stream (:class:`~hcgl_torch.rng.RunRNG`), so a loss evaluated for R runs
  at once draws, per run, exactly what that run would draw alone.
* :class:`BoundedNoisyAction` -- TD3's deterministic policy: ``clamp(mu(s) + noise)`` on
  ``[low, high]``, the additive noise again an input (exploration when acting, target
  smoothing inside ``TD3Loss``, zero in the actor loss).
* :func:`init_run_linears` -- PyTorch's default ``nn.Linear`` initialisation
  (``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``), drawn per run from a ``RunRNG``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch import distributions as D  # noqa: N812
from torch.distributions.utils import _sum_rightmost
from torchrl.modules import MLP, TanhNormal
from torchrl.modules.distributions.continuous import (
    SafeTanhTransform,
    _PatchedAffineTransform,
    _PatchedComposeTransform,
)
from torchrl.modules.distributions.utils import FasterTransformedDistribution

from hcgl_torch.rng import RunRNG


class RunLinear(nn.Module):
    """``R`` independent linear layers: ``y[r] = x[r] @ weight[r].T + bias[r]``.

    :param in_features: input size.
    :param out_features: output size.
    :param bias: whether the layers have a bias.
    :param runs: R, the leading dim of the weights and of every input.
    :param device: device of the weights.

    Inputs are ``[R, *batch, in_features]`` (any number of batch dims); the weights are
    ``[R, out_features, in_features]`` (``nn.Linear``'s layout, stacked) and ``[R, out]``.
    They start at zero: :func:`init_run_linears` draws them.

    Examples:
        >>> layer = RunLinear(3, 2, runs=4)
        >>> layer(torch.zeros(4, 5, 3)).shape
        torch.Size([4, 5, 2])
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, *, runs: int,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self.in_features, self.out_features, self.runs = int(in_features), int(out_features), int(runs)
        self.weight = nn.Parameter(torch.zeros(self.runs, self.out_features, self.in_features, device=device))
        self.bias = nn.Parameter(torch.zeros(self.runs, self.out_features, device=device)) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        return run_linear(x, self.weight, self.bias)


def run_linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """:class:`RunLinear`'s map on given weights: ``y[r] = x[r] @ weight[r].T + bias[r]`` for
    ``x [R, *batch, in]``, ``weight [R, out, in]`` and ``bias [R, out]`` (or None)."""
    lead = x.shape[1:-1]
    flat = x.reshape(x.shape[0], -1, weight.shape[-1])
    if bias is None:
        y = torch.bmm(flat, weight.transpose(1, 2))
    else:
        y = torch.baddbmm(bias.unsqueeze(1), flat, weight.transpose(1, 2))
    return y.reshape(x.shape[0], *lead, weight.shape[-2])


def run_mlp(n_in: int, n_out: int, hidden: tuple[int, ...], runs: int, device: torch.device) -> MLP:
    """TorchRL's ReLU ``MLP`` with :class:`RunLinear` layers (weights ``[R, ...]``)."""
    return MLP(in_features=n_in, out_features=n_out, num_cells=list(hidden), activation_class=nn.ReLU,
               layer_class=RunLinear, layer_kwargs={"runs": runs}, device=device)


def init_run_linears(module: nn.Module, rng: RunRNG) -> None:
    """Draw the weights and biases of every :class:`RunLinear` in ``module`` (in module
    order) uniformly on ``+-1/sqrt(fan_in)``, each run from its own stream."""
    with torch.no_grad():
        for layer in module.modules():
            if not isinstance(layer, RunLinear):
                continue
            bound = 1.0 / math.sqrt(layer.in_features)
            for p in (layer.weight, layer.bias):
                if p is not None:
                    u = rng.uniform(tuple(p.shape), dtype=torch.float64)
                    p.copy_(((2.0 * u - 1.0) * bound).to(p.dtype))


class NoiseTanhNormal(TanhNormal):
    """``TanhNormal(loc, scale)`` on ``[low, high]`` whose sample is ``t(loc + scale * noise)``
    for the given standard-normal ``noise`` (same shape as ``loc``): reparameterised, scored
    exactly (the pre-tanh value is kept), and free of global-generator draws."""

    def __init__(self, loc: Tensor, scale: Tensor, noise: Tensor, low=-1.0, high=1.0,  # noqa: ANN001
                 transform: D.Transform | None = None, **kwargs) -> None:
        self.noise = noise
        if transform is None or kwargs:
            super().__init__(loc, scale, low=low, high=high, **kwargs)
            return
        # TanhNormal's fields with the actor's own transform (tanh, then onto [low, high]) and
        # no argument checks: what TanhNormal(loc, scale, low=low, high=high) builds, without
        # its per-call validation of the bounds and of loc and scale (they come from the network)
        self.tanh_loc, self._event_dims, self.device, self.upscale = False, min(1, loc.ndim), loc.device, 5.0
        self.low, self.high = low, high
        self.non_trivial_max = self.non_trivial_min = True
        self._t, self.loc, self.scale = transform, loc, scale
        base = D.Normal(loc, scale, validate_args=False)
        if self._event_dims > 0:
            base = D.Independent(base, self._event_dims, validate_args=False)
        FasterTransformedDistribution.__init__(self, base, transform, validate_args=False)

    @staticmethod
    def transform(low: Tensor, high: Tensor) -> D.Transform:
        """TanhNormal's transform onto ``[low, high]`` (built once per actor, passed to every
        distribution as ``transform``)."""
        if not bool((high != 1.0).any() or (low != -1.0).any()):  # TanhNormal's case without the affine map
            return SafeTanhTransform()
        return _PatchedComposeTransform([SafeTanhTransform(), _PatchedAffineTransform(loc=(high + low) / 2,
                                                                                       scale=(high - low) / 2)])

    def _preimage(self, sample_shape) -> Tensor:  # noqa: ANN001
        if tuple(sample_shape):
            raise ValueError("NoiseTanhNormal draws one sample (its noise is an input); sample_shape must be ()")
        base = self.root_dist
        return base.loc + base.scale * self.noise.to(base.loc.dtype)

    def rsample(self, sample_shape=()) -> Tensor:  # noqa: ANN001
        return self.transforms[0](self._preimage(sample_shape))

    def sample(self, sample_shape=()) -> Tensor:  # noqa: ANN001
        with torch.no_grad():
            return self.rsample(sample_shape)

    def rsample_and_log_prob(self, sample_shape=()) -> tuple[Tensor, Tensor]:  # noqa: ANN001
        pre = self._preimage(sample_shape)
        t = self.transforms[0]
        sample = t(pre)
        log_prob = self.base_dist.log_prob(pre) - _sum_rightmost(
            t.log_abs_det_jacobian(pre, sample), len(self.event_shape)
        )
        return sample, log_prob

    def sample_and_log_prob(self, sample_shape=()) -> tuple[Tensor, Tensor]:  # noqa: ANN001
        sample, log_prob = self.rsample_and_log_prob(sample_shape)
        return sample.detach(), log_prob


class BoundedNoisyAction(nn.Module):
    """``clamp(low + (tanh(x) + 1) (high - low) / 2 + noise, low, high)``: a deterministic
    policy's action on ``[low, high]`` plus an additive ``noise`` input (action units)."""

    def __init__(self, low: Tensor, high: Tensor) -> None:
        super().__init__()
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def forward(self, x: Tensor, noise: Tensor) -> Tensor:
        mean = self.low + 0.5 * (torch.tanh(x) + 1.0) * (self.high - self.low)
        return torch.maximum(torch.minimum(mean + noise, self.high), self.low)
