"""TorchRL losses over run-stacked networks (:mod:`~hcgl_torch.agents.torchrl_batched_nets`):
``SACLoss``, ``TD3Loss`` and ``DQNLoss`` evaluated on ``[R, B]`` batches, ``reduction="none"``
so that the caller takes each run's mean over its batch and sums over runs (run r's gradient
is then the gradient it would have alone).

What would couple the runs, and how it is kept per run:

* SAC's entropy coefficient: ``log_alpha`` is ``[R, 1]`` (one per run) instead of a scalar;
  :class:`RunSACLoss` computes the soft target with that shape (TorchRL's own target code
  broadcasts a scalar alpha only).
* Random draws inside the losses (SAC's reparameterised actions, TD3's target smoothing) come
  in as ``noise`` entries the agent draws per run; TD3Loss's own draw is multiplied by
  ``policy_noise=0`` and the smoothing noise enters through the policy's ``noise`` input.
* PPO's advantage normalisation (per run and minibatch, by the agent: the loss's own would
  pool the runs) and gradient clipping (per run, :func:`~hcgl_torch.agents.torchrl_run_optim.clip_grad_norm_per_run`).
* Target entropy (``-action_dim``), the Q-ensembles (``[2, R, ...]`` stacked by the losses),
  TD0 targets with ``gamma ** steps_to_next_obs``: elementwise already.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.data import Bounded, Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, QValueActor, ValueOperator
from torchrl.objectives import ClipPPOLoss, DQNLoss, SACLoss, TD3Loss, ValueEstimators
from torchrl.objectives.sac import compute_rsample_log_prob

from hcgl_torch.agents.torchrl_batched_nets import BoundedNoisyAction, NoiseTanhNormal, init_run_linears, run_mlp
from hcgl_torch.agents.torchrl_fused import FusedTanhNormalActor, fused_q_ensemble
from hcgl_torch.rng import RunRNG

#: the two Q-nets are evaluated one after the other (TorchRL's ``deactivate_vmap``), not vmapped:
#: their run-stacked matmuls are already batched over runs, and vmapping them over the ensemble
#: as well made a SAC step at R = 32 ~15% slower (one thread); the numbers are the same
NO_VMAP = {"deactivate_vmap": True}


class RunSACLoss(SACLoss):
    """``SACLoss`` (version 2, no value network) with one entropy coefficient per run:
    ``log_alpha`` ``[R, 1]`` against losses ``[R, B]``. Its run-stacked networks are evaluated
    by :mod:`~hcgl_torch.agents.torchrl_fused` where they have the structure :func:`build_sac`
    gives them (same numbers as TorchRL's module calls, without their dispatch)."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.fused_actor = FusedTanhNormalActor.of(self.actor_network)

    def _make_vmap(self) -> None:
        super()._make_vmap()
        fused = fused_q_ensemble(self.qvalue_network, self.deactivate_vmap, stacked_input=False)
        if fused is not None:
            self._vmap_qnetworkN0 = fused

    def actor_draw(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """The actor's reparameterised draw on ``tensordict`` (its ``noise``) and its log-probability."""
        if self.fused_actor is not None:
            return self.fused_actor.draw(tensordict, self.actor_network_params)
        with set_exploration_type(ExplorationType.RANDOM), self.actor_network_params.to_module(
            self.actor_network, preserve_module_state=False
        ):
            return compute_rsample_log_prob(self.actor_network.get_dist(tensordict))

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        # SACLoss.actor_loss with the actor drawn by actor_draw (no priority weights:
        # the replay is uniform); its reduction is "none"
        a_reparm, log_prob = self.actor_draw(tensordict)
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, a_reparm)
        td_q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        min_q_logprob = td_q.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        loss_actor = self._reduce_loss(self._alpha * log_prob - min_q_logprob, tensordict=tensordict)
        return loss_actor, {"log_prob": log_prob.detach()}

    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        tensordict = tensordict.clone(False)
        with torch.no_grad():
            next_td = tensordict.get("next").copy()
            next_action, next_log_prob = self.actor_draw(next_td)
            next_td.set(self.tensor_keys.action, next_action)
            q = self._vmap_qnetworkN0(next_td, self.target_qvalue_network_params).get(
                self.tensor_keys.state_action_value
            )  # [num_q, R, B, 1]
            alpha = self._alpha.reshape(-1, *([1] * (next_log_prob.dim() - 1)), 1)  # [R, 1, .., 1]
            next_value = q.min(0)[0] - alpha * next_log_prob.unsqueeze(-1)
            tensordict.set(("next", self.value_estimator.tensor_keys.value), next_value)
            return self.value_estimator.value_estimate(tensordict).squeeze(-1)


class RunTD3Loss(TD3Loss):
    """``TD3Loss`` whose Q-ensemble is evaluated by :class:`~hcgl_torch.agents.torchrl_fused.FusedQEnsemble`
    where it has :func:`build_td3`'s structure (same numbers as TorchRL's loop)."""

    def _make_vmap(self) -> None:
        super()._make_vmap()
        fused = fused_q_ensemble(self.qvalue_network, self.deactivate_vmap, stacked_input=True)
        if fused is not None:
            self._vmap_qvalue_network00 = fused


@dataclass
class RunLosses:
    """One algorithm's pieces for R runs: ``loss``; ``policy`` (what acts: reads
    ``observation`` and ``noise``); optimiser ``groups`` ``{name: [(param, run_dim)]}``;
    target ``pairs`` ``[(online, target, run_dim)]`` per group that drives them."""

    loss: nn.Module
    policy: nn.Module
    groups: dict[str, list[tuple[Tensor, int]]]
    targets: dict[str, list[tuple[Tensor, Tensor, int]]] = field(default_factory=dict)


def _leaves(params, run_dim: int) -> list[tuple[Tensor, int]]:  # noqa: ANN001
    return [(p, run_dim) for p in params.values(True, True) if isinstance(p, nn.Parameter)]


def _pairs(loss: nn.Module, name: str, run_dim: int) -> list[tuple[Tensor, Tensor, int]]:
    loss._has_update_associated[name] = True  # the agent's masked soft update drives these targets
    online, target = getattr(loss, f"{name}_params"), getattr(loss, f"target_{name}_params")
    return [(online.get(k), target.get(k), run_dim) for k, p in online.items(True, True)
            if isinstance(p, nn.Parameter)]


def _q_nets(obs_dim: int, action_dim: int, hidden, runs: int, device, rng: RunRNG) -> list[ValueOperator]:  # noqa: ANN001
    nets = []
    for _ in range(2):
        net = run_mlp(obs_dim + action_dim, 1, hidden, runs, device)
        init_run_linears(net, rng)
        nets.append(ValueOperator(net, in_keys=["observation", "action"]))
    return nets


def build_sac(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, *, hidden, runs: int,  # noqa: ANN001
              device: torch.device, rng: RunRNG, gamma: float, alpha_init: float, loss_kwargs: dict) -> RunLosses:
    """SAC: a ``NoiseTanhNormal`` actor on ``[low, high]``, two Q-nets, :class:`RunSACLoss`."""
    lo, hi = torch.as_tensor(low, device=device), torch.as_tensor(high, device=device)
    actor = _sac_actor(obs_dim, action_dim, lo, hi, hidden, runs, device, rng)
    spec = actor.spec["action"]
    loss = RunSACLoss(actor, _q_nets(obs_dim, action_dim, hidden, runs, device, rng), num_qvalue_nets=2,
                      loss_function="l2", alpha_init=alpha_init, action_spec=spec, delay_qvalue=True,
                      reduction="none", scalar_output_mode="exclude", **{**NO_VMAP, **loss_kwargs})
    loss.log_alpha = nn.Parameter(torch.full((runs, 1), math.log(alpha_init), device=device))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    groups = {"actor": _leaves(loss.actor_network_params, 0),
              "critic": _leaves(loss.qvalue_network_params, 1),
              "alpha": [(loss.log_alpha, 0)]}
    return RunLosses(loss, actor, groups, {"critic": _pairs(loss, "qvalue_network", 1)})


def build_td3(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, *, hidden, runs: int,  # noqa: ANN001
              device: torch.device, rng: RunRNG, gamma: float, loss_kwargs: dict) -> RunLosses:
    """TD3: a deterministic tanh policy plus its ``noise`` input (:class:`BoundedNoisyAction`),
    two Q-nets, ``TD3Loss`` (:class:`RunTD3Loss`; target actor and target Q-nets)."""
    lo, hi = torch.as_tensor(low, device=device), torch.as_tensor(high, device=device)
    net = run_mlp(obs_dim, action_dim, hidden, runs, device)
    init_run_linears(net, rng)
    actor = TensorDictSequential(
        TensorDictModule(net, in_keys=["observation"], out_keys=["action_param"]),
        TensorDictModule(BoundedNoisyAction(lo, hi), in_keys=["action_param", "noise"], out_keys=["action"]),
    )
    loss = RunTD3Loss(actor, _q_nets(obs_dim, action_dim, hidden, runs, device, rng),
                      action_spec=Bounded(lo, hi, (action_dim,), device=device), num_qvalue_nets=2,
                      policy_noise=0.0, noise_clip=0.0, loss_function="l2", delay_actor=True, delay_qvalue=True,
                      reduction="none", **{**NO_VMAP, **loss_kwargs})
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    groups = {"actor": _leaves(loss.actor_network_params, 0), "critic": _leaves(loss.qvalue_network_params, 1)}
    targets = {"actor": _pairs(loss, "actor_network", 0) + _pairs(loss, "qvalue_network", 1)}
    return RunLosses(loss, actor, groups, targets)


def build_dqn(obs_dim: int, n_actions: int, *, hidden, runs: int, device: torch.device, rng: RunRNG,  # noqa: ANN001
              gamma: float, loss_kwargs: dict) -> RunLosses:
    """DQN: a ``QValueActor`` over a run-stacked MLP, ``DQNLoss`` with a target network."""
    net = run_mlp(obs_dim, n_actions, hidden, runs, device)
    init_run_linears(net, rng)
    actor = QValueActor(net, in_keys=["observation"], spec=Categorical(n_actions, device=device))
    loss = DQNLoss(actor, action_space="categorical", delay_value=True, loss_function="l2", reduction="none",
                   **loss_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return RunLosses(loss, actor, {"q": _leaves(loss.value_network_params, 0)},
                     {"q": _pairs(loss, "value_network", 0)})


def _sac_actor(obs_dim: int, action_dim: int, lo: Tensor, hi: Tensor, hidden, runs: int, device,  # noqa: ANN001
               rng: RunRNG) -> ProbabilisticActor:
    net = nn.Sequential(run_mlp(obs_dim, 2 * action_dim, hidden, runs, device), NormalParamExtractor())
    init_run_linears(net, rng)
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys={"loc": "loc", "scale": "scale", "noise": "noise"},
        spec=Bounded(lo, hi, (action_dim,), device=device),
        distribution_class=NoiseTanhNormal,
        distribution_kwargs={"low": lo, "high": hi, "transform": NoiseTanhNormal.transform(lo, hi)},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def build_ppo(obs_dim: int, action_dim: int, n_actions: int | None, low, high, *, hidden, runs: int,  # noqa: ANN001
              device: torch.device, rng: RunRNG, gamma: float, gae_lambda: float, clip_epsilon: float,
              entropy_coeff: float, critic_coeff: float, loss_kwargs: dict) -> RunLosses:
    """PPO: a ``NoiseTanhNormal`` (or ``Categorical`` over ``n_actions``) policy, a critic,
    ``ClipPPOLoss`` with its ``GAE`` estimator; advantages are normalised by the agent."""
    if n_actions is not None:
        net = run_mlp(obs_dim, n_actions, hidden, runs, device)
        init_run_linears(net, rng)
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]), in_keys=["logits"],
            spec=Categorical(n_actions, device=device), distribution_class=torch.distributions.Categorical,
            return_log_prob=True, default_interaction_type=ExplorationType.RANDOM,
        )
    else:
        lo, hi = torch.as_tensor(low, device=device), torch.as_tensor(high, device=device)
        actor = _sac_actor(obs_dim, action_dim, lo, hi, hidden, runs, device, rng)
    critic_net = run_mlp(obs_dim, 1, hidden, runs, device)
    init_run_linears(critic_net, rng)
    critic = ValueOperator(critic_net, in_keys=["observation"])
    kwargs = {"clip_epsilon": clip_epsilon, "entropy_bonus": entropy_coeff > 0, "entropy_coeff": entropy_coeff,
              "critic_coeff": critic_coeff, "loss_critic_type": "l2", "normalize_advantage": False,
              "reduction": "none", **loss_kwargs}
    loss = ClipPPOLoss(actor, critic, **kwargs)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=gae_lambda)
    groups = {"ppo": _leaves(loss.actor_network_params, 0) + _leaves(loss.critic_network_params, 0)}
    return RunLosses(loss, actor, groups)


def step_losses(algo: str, loss: nn.Module, batch: TensorDictBase, update_index: Tensor, policy_delay: int,
                mask: Tensor) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor], dict[str, Tensor]]:
    """SAC's, TD3's or DQN's TorchRL loss for one gradient step of the runs in ``mask`` (bool
    ``[k]``) of ``batch`` (``[k, B]``, its noise entries set): the total to back-propagate
    (each run's batch mean, summed over the runs in ``mask``), the per-run losses ``[k]``, the
    optimiser group masks and the per-run diagnostics (SAC: ``alpha``, ``entropy``). TD3's
    actor updates where ``update_index`` ``[k]`` is a multiple of ``policy_delay``."""
    k = batch.shape[0]
    if algo == "SAC":
        loss_q, _ = loss.qvalue_v2_loss(batch)
        loss_pi, meta = loss.actor_loss(batch)
        loss_alpha = loss.alpha_loss(meta["log_prob"])
        per_run = {"loss_qvalue": loss_q.mean(1), "loss_actor": loss_pi.mean(1), "loss_alpha": loss_alpha.mean(1)}
        total = sum(torch.where(mask, v, 0.0).sum() for v in per_run.values())
        diag = {"alpha": loss.log_alpha.detach().exp().reshape(k), "entropy": -meta["log_prob"].mean(1)}
        return total, per_run, {"actor": mask, "critic": mask, "alpha": mask}, diag
    if algo == "TD3":
        actor = mask & (update_index % policy_delay == 0)
        # TD3Loss draws randn_like for its own (zeroed) smoothing noise: keep the global generator as it was
        with torch.random.fork_rng(devices=[batch.device] if batch.device.type == "cuda" else []):
            loss_q, _ = loss.value_loss(batch)
        loss_pi, _ = loss.actor_loss(batch)
        per_run = {"loss_qvalue": loss_q.mean(1), "loss_actor": loss_pi.mean(1)}
        total = torch.where(mask, per_run["loss_qvalue"], 0.0).sum() + torch.where(
            actor, per_run["loss_actor"], 0.0).sum()
        return total, per_run, {"actor": actor, "critic": mask}, {}
    per_run = {"loss": loss(batch)["loss"].mean(1)}
    return torch.where(mask, per_run["loss"], 0.0).sum(), per_run, {"q": mask}, {}
