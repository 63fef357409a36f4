"""The run-stacked networks of a TorchRL loss evaluated without TensorDict module dispatch.

A TorchRL loss calls its networks through ``TensorDictModule`` s with its parameters swapped in
(``params.to_module(network)``) and evaluates its Q-ensemble with ``vmap`` or a Python loop over
the ensemble (``deactivate_vmap``: unbind the parameters, swap each in, stack the outputs),
and ``torch.distributions`` builds and scores the actor's draw through its transform objects.
On the small MLPs of these agents that dispatch costs more than the arithmetic (at R = 1 on
one thread it was about a third of a SAC gradient step). The callables here compute the same
networks from the same parameter tensors with the same ops in the same order, so every
number, gradients included, is bitwise the one of TorchRL's own path:

* :class:`FusedQEnsemble` -- the loss's ``[num_q, R, ...]`` Q-ensemble (SAC's and TD3's), its
  members' parameters unbound and each member's run-stacked MLP called as plain ``baddbmm`` s;
* :class:`FusedTanhNormalActor` -- the SAC actor's ``NoiseTanhNormal`` draw and its
  log-probability (:func:`tanh_normal_draw`), the MLP and ``NormalParamExtractor`` called
  directly.

Both read the parameters through their keys on every call (the TensorDict the loss passes,
or its ``actor_network_params``), so nothing of the parameters is cached: a loaded state, a
k-run copy or a swapped-in parameter set is what they compute with.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor
from torch import Tensor, nn
from torchrl.modules import MLP
from torchrl.modules.distributions.continuous import (
    SafeTanhTransform,
    _PatchedAffineTransform,
    _PatchedComposeTransform,
)

from hcgl_torch.agents.torchrl_batched_nets import NoiseTanhNormal, RunLinear, run_linear

LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
LOG_2 = math.log(2.0)
#: the arguments (and input keys) of the distribution of build_sac's ProbabilisticActor
DIST_KEYS = ("loc", "scale", "noise")


def mlp_plan(mlp: nn.Module, prefix: tuple[str, ...]) -> list[tuple[str, tuple | nn.Module]] | None:
    """The layers of a run-stacked TorchRL ``MLP`` in order: ``("linear", (weight key, bias
    key or None))`` for a :class:`RunLinear` (keys under ``prefix`` in the loss's parameter
    TensorDict), ``("module", m)`` for a parameter-free layer (the activations). None when
    ``mlp`` is not such an MLP (then TorchRL's own evaluation is kept)."""
    if not isinstance(mlp, MLP) or getattr(mlp, "_reshape_out", False):
        return None
    plan: list[tuple[str, tuple | nn.Module]] = []
    for name, layer in mlp.named_children():
        if isinstance(layer, RunLinear):
            bias = None if layer.bias is None else prefix + (name, "bias")
            plan.append(("linear", (prefix + (name, "weight"), bias)))
        elif any(True for _ in layer.parameters()) or any(True for _ in layer.buffers()):
            return None
        else:
            plan.append(("module", layer))
    return plan


def run_plan(plan: list, weights: dict, x: Tensor) -> Tensor:
    """:func:`run_linear` for every linear layer of ``plan``, its weight and bias
    ``weights[key]`` (``[R, out, in]``, ``[R, out]``), the other layers called as they are."""
    for kind, item in plan:
        if kind == "module":
            x = item(x)
            continue
        wkey, bkey = item
        x = run_linear(x, weights[wkey], None if bkey is None else weights[bkey])
    return x


def plan_keys(plan: list) -> list:
    """The parameter keys a :func:`mlp_plan` reads."""
    return [k for kind, item in plan if kind == "linear" for k in item if k is not None]


class FusedQEnsemble:
    """A TorchRL loss's Q-ensemble evaluator (its ``_vmap_qnetworkN0`` / ``_vmap_qvalue_network00``
    with ``deactivate_vmap``): ``f(td, params)`` -> a TensorDict ``[num_q, *td_batch]`` with the
    Q-values under ``out_key``, each Q-net computed on its own from its slice of ``params`` (as
    TorchRL's loop does: batching the Q-nets into one matmul would change the rounding of a
    matmul with one output column).

    :param plan: the Q-net's :func:`mlp_plan` (parameter keys relative to the ensemble's TensorDict).
    :param in_keys: the ValueOperator's inputs (concatenated, as TorchRL's ``MLP`` does).
    :param out_key: its output key.
    :param stacked_input: ``td`` has the ensemble dim in front (TorchRL's ``00`` form: the same
        transitions expanded over the Q-nets), else it is shared by all of them (``N0``).
    """

    def __init__(self, plan: list, in_keys: list, out_key, *, stacked_input: bool) -> None:  # noqa: ANN001
        self.plan, self.in_keys, self.out_key, self.stacked = plan, list(in_keys), out_key, bool(stacked_input)
        self.keys = plan_keys(plan)

    def __call__(self, td: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        xs = [td.get(k) for k in self.in_keys]
        x = xs[0] if len(xs) == 1 else torch.cat(xs, -1)
        q = params.batch_size[0]
        members = [dict(zip(self.keys, ws)) for ws in zip(*(params.get(k).unbind(0) for k in self.keys))]
        xs = x.unbind(0) if self.stacked else [x] * q
        outs = [run_plan(self.plan, w, xi) for w, xi in zip(members, xs)]
        out = torch.stack(outs, 0)
        return TensorDict({self.out_key: out}, batch_size=[q, *out.shape[1:-1]])


class _SafeTanh(torch.autograd.Function):
    """TorchRL's ``safetanh_noeps``: tanh clamped to ``+-(1 - resolution)``, its gradient that
    of tanh at the clamped value; the classic ``forward(ctx, x)`` form, whose ``apply`` skips the
    per-call signature binding of the ``setup_context`` form."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # noqa: ANN001
        lim = 1.0 - torch.finfo(x.dtype).resolution
        out = x.tanh().clamp(-lim, lim)
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # noqa: ANN001
        (out,) = ctx.saved_tensors
        return grad * (1 - out.pow(2))


def tanh_normal_draw(loc: Tensor, scale: Tensor, noise: Tensor, affine: tuple[Tensor, Tensor] | None, *,
                     score: bool = True) -> tuple[Tensor, Tensor | None]:
    """:class:`NoiseTanhNormal`'s ``rsample_and_log_prob`` (with ``score``) or ``rsample``, op for
    op: the draw ``t(loc + scale * noise)`` (``t``: safe tanh, then ``shift + stretch * y`` for
    ``affine = (shift, stretch)``), the Normal's log-density of the pre-image minus the
    transform's log-Jacobian, summed over the action's last dim."""
    pre = loc + scale * noise.to(loc.dtype)
    y = _SafeTanh.apply(pre)
    sample = y if affine is None else affine[0] + affine[1] * y
    if not score:
        return sample, None
    var = scale**2  # torch.distributions.Normal.log_prob
    base = -((pre - loc) ** 2) / (2 * var) - scale.log() - LOG_SQRT_2PI
    ladj = 2.0 * (LOG_2 - pre - nn.functional.softplus(-2.0 * pre))  # TanhTransform's
    if affine is not None:  # ComposeTransform: the terms' sum (AffineTransform's: log |stretch|)
        ladj = ladj + affine[1].abs().log().expand(pre.shape)
    return sample, base.sum(-1) - ladj.sum(-1)


def tanh_affine(transform: object) -> tuple[bool, tuple[Tensor, Tensor] | None]:
    """Whether ``transform`` is one of :meth:`NoiseTanhNormal.transform`'s, and its affine part."""
    if type(transform) is SafeTanhTransform:
        return True, None
    parts = getattr(transform, "parts", None)
    if type(transform) is _PatchedComposeTransform and len(parts) == 2 and type(parts[0]) is SafeTanhTransform \
            and type(parts[1]) is _PatchedAffineTransform and parts[1].event_dim == 0:
        return True, (parts[1].loc, parts[1].scale)
    return False, None


class FusedTanhNormalActor:
    """The ``NoiseTanhNormal`` actor of a run-stacked ``ProbabilisticActor``
    (``MLP -> NormalParamExtractor -> NoiseTanhNormal``) on ``observation`` and ``noise``:
    :meth:`draw` gives what ``actor.get_dist(td).rsample_and_log_prob()`` gives, :meth:`dist`
    the distribution itself. Build it with :meth:`of`.

    :param plan: the MLP's :func:`mlp_plan` (keys in the actor's parameter TensorDict).
    :param extractor: the actor's ``NormalParamExtractor``.
    :param dist_kwargs: the actor's distribution keywords (``low``, ``high``, ``transform``).
    """

    def __init__(self, plan: list, extractor: NormalParamExtractor, dist_kwargs: dict) -> None:
        self.plan, self.extractor, self.dist_kwargs = plan, extractor, dict(dist_kwargs)
        self.keys = plan_keys(plan)
        known, self.affine = tanh_affine(self.dist_kwargs.get("transform"))
        self.direct = known and set(self.dist_kwargs) == {"low", "high", "transform"}

    @classmethod
    def of(cls, actor: nn.Module) -> FusedTanhNormalActor | None:
        """The fused actor of ``actor``, or None where it is not the structure :func:`build_sac` builds."""
        try:
            td_module, prob = actor.module[0], actor.module[1]
            mlp, extractor = td_module.module[0], td_module.module[1]
        except (AttributeError, IndexError, TypeError):
            return None
        if getattr(prob, "distribution_class", None) is not NoiseTanhNormal or len(td_module.module) != 2 \
                or not isinstance(extractor, NormalParamExtractor):
            return None
        if list(td_module.in_keys) != ["observation"] or list(td_module.out_keys) != ["loc", "scale"] \
                or tuple(getattr(prob, "dist_keys", ())) != DIST_KEYS or list(prob.in_keys) != list(DIST_KEYS):
            return None
        plan = mlp_plan(mlp, ("module", "0", "module", "0"))
        return None if plan is None else cls(plan, extractor, prob.distribution_kwargs)

    def loc_scale(self, td: TensorDictBase, params: TensorDictBase) -> tuple[Tensor, Tensor]:
        loc, scale = self.extractor(run_plan(self.plan, {k: params.get(k) for k in self.keys}, td.get("observation")))
        return loc, scale

    def dist(self, td: TensorDictBase, params: TensorDictBase) -> NoiseTanhNormal:
        return NoiseTanhNormal(*self.loc_scale(td, params), td.get("noise"), **self.dist_kwargs)

    def draw(self, td: TensorDictBase, params: TensorDictBase, *, score: bool = True) -> tuple[Tensor, Tensor | None]:
        """The reparameterised draw and (``score``) its log-probability."""
        if not self.direct:
            d = self.dist(td, params)
            return d.rsample_and_log_prob() if score else (d.rsample(), None)
        loc, scale = self.loc_scale(td, params)
        return tanh_normal_draw(loc, scale, td.get("noise"), self.affine, score=score)


def fused_q_ensemble(qvalue_network: nn.Module, pseudo_vmap: bool, *, stacked_input: bool) -> FusedQEnsemble | None:
    """A :class:`FusedQEnsemble` for a loss's Q-net (a ``ValueOperator`` over a run-stacked
    ``MLP``, evaluated by TorchRL's loop: ``deactivate_vmap``), or None to keep TorchRL's."""
    if not pseudo_vmap or len(getattr(qvalue_network, "out_keys", ())) != 1:
        return None
    plan = mlp_plan(getattr(qvalue_network, "module", None), ("module",))
    if plan is None:
        return None
    return FusedQEnsemble(plan, qvalue_network.in_keys, qvalue_network.out_keys[0], stacked_input=stacked_input)
