"""TorchRL pieces of :class:`~hcgl_torch.agents.torchrl_agents.TorchRLAgent`: the transition
batches it stores (:func:`replay_tensordict`, :func:`element_sequences`) and the networks,
losses, optimizers and replay buffer of one run (:func:`build_run_modules`).

Network initialisation draws from the global torch generator: the agent calls
:func:`build_run_modules` inside run r's streams, and the construction order here is what
fixes run r's initial parameters for a given seed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.data import Bounded, Categorical, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, EGreedyModule, ProbabilisticActor, QValueActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, DQNLoss, SACLoss, SoftUpdate, ValueEstimators

# ---------------------------------------------------------------------------- transition batches


def replay_tensordict(rows: dict[str, Tensor], discrete: bool = False) -> TensorDict:
    """Rows of :func:`~hcgl_torch.agents.deep_common.run_rows` as a TorchRL transition batch
    ``[N]``: ``observation``, ``action``, ``("next", observation | reward | done | terminated)``,
    ``steps_to_next_obs`` (= duration)."""
    n = rows["reward"].shape[0]
    action = rows["action"].round().long().reshape(n) if discrete else rows["action"].float()
    return TensorDict(
        {
            "observation": rows["observation"],
            "action": action,
            "steps_to_next_obs": rows["duration"].reshape(n, 1),
            "next": {
                "observation": rows["next_observation"],
                "reward": rows["reward"].reshape(n, 1),
                "done": rows["last"].reshape(n, 1),
                "terminated": rows["absorbing"].reshape(n, 1),
            },
        },
        batch_size=[n],
    )


def element_sequences(batches: list[TensorDict], masks: list[Tensor], envs: int) -> tuple[TensorDict, Tensor]:
    """Per-element time sequences ``[E, T]`` from per-cycle row batches.

    ``batches[c]`` holds the rows stored at cycle c by the elements ``masks[c]`` (``[E]``).
    Element e's rows are packed left in time order; padding (``valid`` False) is terminal.
    The last valid row of every element gets ``done`` (GAE's trace stops at the end of the
    batch; it still bootstraps unless terminated).
    """
    rows = torch.cat(batches)
    eid = torch.cat([torch.nonzero(m).flatten() for m in masks])
    counts = torch.zeros(envs, dtype=torch.int64)
    pos = []
    for m in masks:
        pos.append(counts[m].clone())
        counts = counts + m.to(torch.int64)
    pos_t = torch.cat(pos)
    t_max = int(counts.max())
    out = rows[:1].expand(envs, t_max).clone().zero_()  # a [E, T] tensordict of zeros, same keys
    out[eid, pos_t] = rows
    valid = torch.zeros(envs, t_max, dtype=torch.bool)
    valid[eid, pos_t] = True
    out.set(("next", "done"), out.get(("next", "done")) | ~valid.unsqueeze(-1))
    out.set(("next", "terminated"), out.get(("next", "terminated")) | ~valid.unsqueeze(-1))
    last_pos = (counts - 1).clamp(min=0)
    has = counts > 0
    done = out.get(("next", "done"))
    done[torch.arange(envs)[has], last_pos[has]] = True
    steps = out.get("steps_to_next_obs")
    out.set("steps_to_next_obs", torch.where(valid.unsqueeze(-1), steps, torch.ones_like(steps)))
    return out, valid


# ---------------------------------------------------------------------------- networks


class RunModules(nn.Module):
    """Everything of one run (a plain container; not registered in the agent)."""


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...], device: torch.device) -> nn.Module:
    """A ReLU MLP with the ``hidden`` layer sizes."""
    return MLP(
        in_features=n_in,
        out_features=n_out,
        num_cells=list(hidden),
        activation_class=nn.ReLU,
        device=device,
    )


def continuous_actor(
    obs_dim: int,
    action_dim: int,
    low: np.ndarray,
    high: np.ndarray,
    hidden: tuple[int, ...],
    device: torch.device,
) -> ProbabilisticActor:
    """A ``TanhNormal`` policy on ``[low, high]`` (SAC, continuous PPO)."""
    lo = torch.as_tensor(low, device=device)
    hi = torch.as_tensor(high, device=device)
    net = nn.Sequential(mlp(obs_dim, 2 * action_dim, hidden, device), NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Bounded(lo, hi, (action_dim,), device=device),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": lo, "high": hi},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def build_run_modules(
    algo: str,
    obs_dim: int,
    action_dim: int,
    n_actions: int | None,
    low: np.ndarray | None,
    high: np.ndarray | None,
    *,
    hidden: tuple[int, ...],
    device: torch.device,
    gamma: float,
    lr: float,
    batch_size: int,
    buffer_size: int,
    tau: float,
    alpha_init: float,
    clip_epsilon: float,
    gae_lambda: float,
    entropy_coeff: float,
    critic_coeff: float,
    eps_init: float,
    eps_end: float,
    eps_steps: int,
    loss_kwargs: dict[str, Any],
) -> RunModules:
    """One run's ``actor`` (+ ``qvalue`` / ``critic`` / ``egreedy`` and ``policy``), ``loss``
    with its value estimator, ``optimizers`` and, off-policy, ``updater`` and ``buffer``
    (see :class:`~hcgl_torch.agents.torchrl_agents.TorchRLAgent` for the parameters)."""
    m = RunModules()
    if algo == "SAC":
        m.actor = continuous_actor(obs_dim, action_dim, low, high, hidden, device)
        m.action_spec = m.actor.spec["action"]
        qnet = mlp(obs_dim + action_dim, 1, hidden, device)
        m.qvalue = ValueOperator(qnet, in_keys=["observation", "action"])
        m.loss = SACLoss(
            m.actor,
            m.qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            alpha_init=alpha_init,
            action_spec=m.action_spec,
            delay_qvalue=True,
            **loss_kwargs,
        )
        m.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        m.optimizers = {
            "actor": torch.optim.Adam(list(m.loss.actor_network_params.flatten_keys().values()), lr=lr),
            "critic": torch.optim.Adam(list(m.loss.qvalue_network_params.flatten_keys().values()), lr=lr),
            "alpha": torch.optim.Adam([m.loss.log_alpha], lr=lr),
        }
    elif algo == "DQN":
        spec = m.action_spec = Categorical(n_actions, device=device)
        m.actor = QValueActor(mlp(obs_dim, n_actions, hidden, device), in_keys=["observation"], spec=spec)
        m.egreedy = EGreedyModule(spec=spec, eps_init=eps_init, eps_end=eps_end, annealing_num_steps=eps_steps)
        m.policy = TensorDictSequential(m.actor, m.egreedy)
        m.loss = DQNLoss(
            m.actor, action_space="categorical", delay_value=True, loss_function="l2", **loss_kwargs
        )
        m.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        m.optimizers = {"q": torch.optim.Adam(m.loss.parameters(), lr=lr)}
    else:  # PPO
        if n_actions is not None:
            m.actor = ProbabilisticActor(
                TensorDictModule(
                    mlp(obs_dim, n_actions, hidden, device), in_keys=["observation"], out_keys=["logits"]
                ),
                in_keys=["logits"],
                spec=Categorical(n_actions, device=device),
                distribution_class=torch.distributions.Categorical,
                return_log_prob=True,
                default_interaction_type=ExplorationType.RANDOM,
            )
        else:
            m.actor = continuous_actor(obs_dim, action_dim, low, high, hidden, device)
        m.critic = ValueOperator(mlp(obs_dim, 1, hidden, device), in_keys=["observation"])
        kwargs = {
            "clip_epsilon": clip_epsilon,
            "entropy_bonus": entropy_coeff > 0,
            "entropy_coeff": entropy_coeff,
            "critic_coeff": critic_coeff,
            "loss_critic_type": "l2",
            "normalize_advantage": True,
            **loss_kwargs,
        }
        m.loss = ClipPPOLoss(m.actor, m.critic, **kwargs)
        m.loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=gae_lambda)
        m.optimizers = {"ppo": torch.optim.Adam(m.loss.parameters(), lr=lr)}
    if algo in ("SAC", "DQN"):
        m.updater = SoftUpdate(m.loss, tau=tau)
        m.buffer = ReplayBuffer(
            storage=LazyTensorStorage(buffer_size, device=device),
            sampler=RandomSampler(),
            batch_size=batch_size,
        )
    return m
