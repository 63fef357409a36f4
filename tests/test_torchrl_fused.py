"""The fused network evaluators of the run-stacked SAC and TD3 losses (:mod:`hcgl_torch.agents.torchrl_fused`)
give TorchRL's own numbers bitwise: the Q-ensemble against TorchRL's ensemble loop, the actor's
draw and log-probability against ``actor.get_dist(td).rsample_and_log_prob()``, values and
gradients, saturated tanh included; they follow parameters changed in place or loaded; a
structure they do not know keeps TorchRL's path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives.utils import _vmap_func

from hcgl_torch.agents.torchrl_batched_losses import RunSACLoss, build_sac, build_td3
from hcgl_torch.agents.torchrl_fused import FusedQEnsemble, FusedTanhNormalActor, fused_q_ensemble, mlp_plan
from hcgl_torch.rng import RunRNG, seeds_for_runs


def _sac(runs: int, seed: int = 0, low: float = -2.0, high: float = 2.0):  # noqa: ANN202
    return build_sac(3, 2, np.full(2, low, dtype=np.float32), np.full(2, high, dtype=np.float32), hidden=(16, 16),
                     runs=runs, device=torch.device("cpu"), rng=RunRNG(seeds_for_runs(seed, runs)), gamma=0.99,
                     alpha_init=1.0, loss_kwargs={})


def _batch(runs: int, n: int = 32) -> TensorDict:
    g = torch.Generator().manual_seed(runs)
    # noise of 6 sigma: some pre-images reach the tanh clamp (|tanh| rounds to 1 past ~9)
    return TensorDict(observation=torch.randn(runs, n, 3, generator=g) * 3,
                      action=torch.rand(runs, n, 2, generator=g) * 4 - 2,
                      noise=torch.randn(runs, n, 2, generator=g) * 6, batch_size=[runs, n])


def _grads(out: torch.Tensor, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    weights = torch.linspace(-1.0, 1.0, out.numel()).reshape(out.shape)
    return list(torch.autograd.grad((out * weights).sum(), inputs))


@pytest.mark.parametrize("runs", [1, 3])
def test_fused_q_ensemble_is_torchrls_loop_bitwise(runs):  # noqa: ANN001
    loss = _sac(runs).loss
    assert isinstance(loss._vmap_qnetworkN0, FusedQEnsemble)
    td3 = build_td3(3, 2, np.full(2, -1.0), np.full(2, 1.0), hidden=(8,), runs=runs, device=torch.device("cpu"),
                    rng=RunRNG(seeds_for_runs(0, runs)), gamma=0.9, loss_kwargs={})
    assert isinstance(td3.loss._vmap_qvalue_network00, FusedQEnsemble)
    torchrl = _vmap_func(loss.qvalue_network, (None, 0), randomness=loss.vmap_randomness, pseudo_vmap=True)
    td = _batch(runs).select("observation", "action")
    action = td["action"].requires_grad_(True)
    params = list(loss.qvalue_network_params.values(True, True))
    ours = loss._vmap_qnetworkN0(td, loss.qvalue_network_params)["state_action_value"]
    theirs = torchrl(td, loss.qvalue_network_params)["state_action_value"]
    assert ours.shape == (2, runs, 32, 1)
    assert torch.equal(ours, theirs)
    assert all(torch.equal(a, b) for a, b in zip(_grads(ours, [action, *params]), _grads(theirs, [action, *params])))
    # the TD3 form: transitions expanded over the ensemble
    fused00 = fused_q_ensemble(loss.qvalue_network, True, stacked_input=True)
    torchrl00 = _vmap_func(loss.qvalue_network, randomness=loss.vmap_randomness, pseudo_vmap=True)
    td2 = td.expand(2, *td.batch_size)
    ours, theirs = (f(td2, loss.qvalue_network_params)["state_action_value"] for f in (fused00, torchrl00))
    assert torch.equal(ours, theirs)
    assert all(torch.equal(a, b) for a, b in zip(_grads(ours, [action, *params]), _grads(theirs, [action, *params])))


@pytest.mark.parametrize("bounds", [(-2.0, 2.0), (-1.0, 1.0)])
@pytest.mark.parametrize("runs", [1, 3])
def test_fused_actor_draw_is_the_actors_distribution_bitwise(runs, bounds):  # noqa: ANN001
    loss = _sac(runs, low=bounds[0], high=bounds[1]).loss
    fused = loss.fused_actor
    assert fused is not None and fused.direct
    td = _batch(runs)
    params = list(loss.actor_network_params.values(True, True))
    with loss.actor_network_params.to_module(loss.actor_network, preserve_module_state=False):
        dist = loss.actor_network.get_dist(td)
    saturated = (dist.root_dist.loc + dist.root_dist.scale * td["noise"]).tanh().abs() == 1.0
    assert bool(saturated.any()) and not bool(saturated.all())
    a, lp = dist.rsample_and_log_prob()
    b, lq = fused.draw(td, loss.actor_network_params)
    assert torch.equal(a, b) and torch.equal(lp, lq)
    assert all(torch.equal(x, y) for x, y in zip(_grads(a + lp.unsqueeze(-1), params),
                                                 _grads(b + lq.unsqueeze(-1), params)))
    sample, none = fused.draw(td, loss.actor_network_params, score=False)
    assert none is None and torch.equal(sample, a)
    assert torch.equal(fused.dist(td, loss.actor_network_params).deterministic_sample, dist.deterministic_sample)


def test_fused_evaluators_follow_parameters_changed_or_loaded():
    nets, other = _sac(2), _sac(2, seed=1)
    loss = nets.loss
    td = _batch(2)
    before = loss._vmap_qnetworkN0(td, loss.qvalue_network_params)["state_action_value"]
    draw = loss.fused_actor.draw(td, loss.actor_network_params)[0]
    loss.load_state_dict(other.loss.state_dict())
    with torch.no_grad():
        after = loss._vmap_qnetworkN0(td, loss.qvalue_network_params)["state_action_value"]
        assert not torch.equal(before, after)
        theirs = other.loss._vmap_qnetworkN0(td, other.loss.qvalue_network_params)["state_action_value"]
        assert torch.equal(after, theirs)
        assert torch.equal(loss.fused_actor.draw(td, loss.actor_network_params)[0],
                           other.loss.fused_actor.draw(td, other.loss.actor_network_params)[0])
        assert not torch.equal(draw, loss.fused_actor.draw(td, loss.actor_network_params)[0])
        next(iter(loss.actor_network_params.values(True, True))).mul_(0.5)  # an optimiser's in-place step
        with loss.actor_network_params.to_module(loss.actor_network, preserve_module_state=False):
            expected = loss.actor_network.get_dist(td).rsample()
        assert torch.equal(loss.fused_actor.draw(td, loss.actor_network_params, score=False)[0], expected)


def test_an_unknown_structure_keeps_torchrls_path():
    assert mlp_plan(nn.Sequential(nn.Linear(2, 2)), ("module",)) is None
    nets = _sac(1)
    assert fused_q_ensemble(nets.loss.qvalue_network, False, stacked_input=False) is None  # vmap: TorchRL's
    assert FusedTanhNormalActor.of(nets.loss.qvalue_network) is None
    loss = RunSACLoss(nets.policy, nets.loss.qvalue_network, num_qvalue_nets=2, loss_function="l2",
                      action_spec=nets.policy.spec["action"], delay_qvalue=True, reduction="none",
                      scalar_output_mode="exclude")  # TorchRL's vmap over the ensemble
    assert not isinstance(loss._vmap_qnetworkN0, FusedQEnsemble)
