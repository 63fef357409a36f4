"""Deep-RL adapters: the semi-Markov discount inside the TD targets and GAE (gamma to the
power of a transition's duration), hand-checked against constant target networks, and the
durations an alarm-gated block hands its learner."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from hcgl_torch import ControlGraph, LearningBlock, Runner
from hcgl_torch.agents.sb3 import SB3Agent
from hcgl_torch.agents.sb3_buffers import SemiMarkovReplayBuffer, semi_markov_gae
from hcgl_torch.agents.torchrl_agents import TorchRLAgent
from hcgl_torch.rng import RunRNG, seeds_for_runs
from hcgl_torch.testing import CounterEnv, RecordingAgent
from tests.deep_toys import (
    SMALL,
    constant_net,
    constant_td_params,
    make_agent,
    one_transition,
)

# ---------------------------------------------------------------------------- semi-Markov targets


def _setup(agent, obs_dim: int = 2, envs: int = 1) -> None:  # noqa: ANN001
    agent.setup(obs_dim, agent.action_dim, envs, RunRNG(seeds_for_runs(0, agent.runs)))


@pytest.mark.parametrize("algo", ["SAC", "TD3", "DQN"])
@pytest.mark.parametrize("absorbing", [False, True])
def test_sb3_td_target_uses_gamma_to_the_duration(algo, absorbing, monkeypatch):
    gamma, k, c, reward = 0.9, 3, 2.0, 1.5
    kw = {"n_actions": 2} if algo == "DQN" else {"action_low": -1.0, "action_high": 1.0}
    agent = SB3Agent(
        algo,
        gamma=gamma,
        learning_starts=0,
        gradient_steps=1,
        batch_size=4,
        policy_kwargs={"net_arch": [8, 8]},
        **kw,
    )
    _setup(agent)
    model = agent.models[0]
    if algo == "DQN":
        constant_net(list(model.q_net_target.parameters()), c)
    else:
        for q in model.critic_target.q_networks:
            constant_net(list(q.parameters()), c)
    if algo == "SAC":
        with torch.no_grad():
            model.log_ent_coef.fill_(-30.0)  # entropy term ~ 1e-13
    agent.store(
        one_transition([0.1, 0.2], [1.0] if algo == "DQN" else [0.5], reward, [0.3, 0.4], absorbing, k),
        torch.ones(1, 1, dtype=torch.bool),
    )
    assert model.replay_buffer.discounts[0, 0] == pytest.approx(gamma**k)
    targets = []

    def record(inp, target, *a, **kw):  # noqa: ANN001, ANN002, ANN003
        targets.append(target.detach().clone())
        return getattr(F, name)(inp, target, *a, **kw)

    name = "smooth_l1_loss" if algo == "DQN" else "mse_loss"
    module = {
        "SAC": "stable_baselines3.sac.sac",
        "TD3": "stable_baselines3.td3.td3",
        "DQN": "stable_baselines3.dqn.dqn",
    }
    monkeypatch.setattr(f"{module[algo]}.F", SimpleNamespace(**{name: record}))
    agent.fit(torch.tensor([True]))
    expected = reward + (0.0 if absorbing else gamma**k * c)
    assert targets and torch.allclose(targets[0], torch.full_like(targets[0], expected), atol=1e-5)


def test_semi_markov_replay_buffer_extend_wraps_and_samples_discounts():
    from gymnasium import spaces

    buf = SemiMarkovReplayBuffer(4, spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)), device="cpu", gamma=0.5)
    n = 6
    x = np.arange(n, dtype=np.float32).reshape(n, 1)
    buf.extend(x, x + 1, x / 10, x[:, 0], np.zeros(n, np.float32), 0.5 ** (x[:, 0] + 1))
    assert buf.full and buf.pos == 2
    assert sorted(buf.observations[:, 0, 0].tolist()) == [2.0, 3.0, 4.0, 5.0]
    s = buf.sample(16)
    assert torch.allclose(s.discounts, 0.5 ** (s.observations + 1))
    buf.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    assert buf.discounts[2, 0] == 0.5


@pytest.mark.parametrize("algo", ["SAC", "TD3", "DQN"])
@pytest.mark.parametrize("absorbing", [False, True])
def test_torchrl_td_target_uses_steps_to_next_obs(algo, absorbing):
    gamma, k, c, reward = 0.9, 3, 2.0, 1.5
    kw = {"n_actions": 2} if algo == "DQN" else {"action_low": -1.0, "action_high": 1.0}
    agent = TorchRLAgent(algo, gamma=gamma, learning_starts=0, batch_size=4, hidden=(8, 8), **kw)
    _setup(agent)
    loss = agent.nets.loss
    online, target = ("value_network", "target_value_network") if algo == "DQN" else (
        "qvalue_network", "target_qvalue_network")
    constant_td_params(getattr(loss, f"{online}_params"), 0.0)
    constant_td_params(getattr(loss, f"{target}_params"), c)
    if algo == "SAC":
        with torch.no_grad():
            loss.log_alpha.fill_(-30.0)  # entropy term ~ 1e-13
    agent.store(
        one_transition([0.1, 0.2], [1.0] if algo == "DQN" else [0.5], reward, [0.3, 0.4], absorbing, k),
        torch.ones(1, 1, dtype=torch.bool),
    )
    batch = agent.replay.batch(agent.replay.sample(4, agent.stream), discrete=agent.discrete)
    assert torch.all(batch["steps_to_next_obs"] == k)
    noise = torch.zeros(1, 4, 1)
    batch.set("noise", noise)
    batch.set(("next", "noise"), noise)
    # the online Q is 0, so the td error is the target (SAC: |.|, DQN: squared)
    if algo == "SAC":
        target = loss.qvalue_v2_loss(batch)[1]["td_error"]
    elif algo == "TD3":
        target = loss.value_loss(batch)[1]["target_value"]
    else:
        loss(batch)
        target = batch["td_error"].sqrt()
    expected = reward + (0.0 if absorbing else gamma**k * c)
    assert torch.allclose(target.reshape(-1), torch.full((4,), expected), atol=1e-5)


def _two_cycles(agent) -> None:  # noqa: ANN001
    """E = 2: cycle 1 both elements store (e0: r=1, k=2; e1: r=3, k=1, absorbing), cycle 2
    only e0 (r=2, k=3)."""
    obs = torch.zeros(1, 2, 1)
    both, first = torch.ones(1, 2, dtype=torch.bool), torch.tensor([[True, False]])
    agent.start_episode(obs, both)
    agent.act(obs, both)

    def transition(reward: list, absorbing: list, last: list, duration: list) -> TensorDict:
        return TensorDict(observation=obs, action=torch.zeros(1, 2, 1), reward=torch.tensor([reward]),
                          next_observation=obs, absorbing=torch.tensor([absorbing]), last=torch.tensor([last]),
                          duration=torch.tensor([duration]), batch_size=(1, 2))

    agent.store(transition([1.0, 3.0], [False, True], [False, True], [2, 1]), both)
    agent.act(obs, first)
    agent.store(transition([2.0, 0.0], [False, False], [False, False], [3, 1]), first)


def _hand_gae(gamma: float, lam: float, c: float) -> list[float]:
    a1 = 2 + gamma**3 * c - c  # e0, second transition: end of batch, bootstraps
    a0 = (1 + gamma**2 * c - c) + gamma**2 * lam * a1
    return [a0, a1, 3 - c]  # e1: absorbing


def test_torchrl_ppo_gae_uses_steps_to_next_obs():
    gamma, lam, c = 0.9, 0.8, 2.0
    agent = TorchRLAgent("PPO", gamma=gamma, gae_lambda=lam, hidden=(8, 8), action_low=-1.0, action_high=1.0)
    _setup(agent, obs_dim=1, envs=2)
    constant_td_params(agent.nets.loss.critic_network_params, c)
    _two_cycles(agent)
    seq, valid = agent.rollouts.sequences(torch.tensor([True]), discrete=False, action_dim=1, device="cpu")
    assert valid[0].tolist() == [[True, True], [True, False]]
    assert seq["steps_to_next_obs"][valid].reshape(-1).tolist() == [2, 3, 1]
    out = agent.nets.loss.value_estimator(seq)
    assert torch.allclose(
        out["advantage"][valid].reshape(-1), torch.tensor(_hand_gae(gamma, lam, c)), atol=1e-5
    )
    assert torch.isfinite(seq["action_log_prob"][valid]).all() and bool((seq["action_log_prob"][valid] != 0).all())


def test_sb3_ppo_gae_is_semi_markov():
    gamma, lam, c = 0.9, 0.8, 2.0
    agent = SB3Agent("PPO", gamma=gamma, gae_lambda=lam, action_low=-1.0, action_high=1.0, **SMALL)
    _setup(agent, obs_dim=1, envs=2)
    model = agent.models[0]
    with torch.no_grad():
        model.policy.value_net.weight.zero_()
        model.policy.value_net.bias.fill_(c)
    _two_cycles(agent)
    batch = agent.ppo_batch(0)
    # rows in cycle order: (c1, e0), (c1, e1), (c2, e0)
    a0, a1, a_e1 = _hand_gae(gamma, lam, c)
    assert torch.allclose(batch["advantage"], torch.tensor([a0, a_e1, a1]), atol=1e-5)
    assert torch.allclose(batch["returns"], batch["advantage"] + c)
    assert torch.isfinite(batch["log_prob"]).all()


def test_semi_markov_gae_equals_sb3_rollout_buffer_when_durations_are_one():
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer

    steps, envs, gamma, lam = 7, 3, 0.95, 0.9
    g = torch.Generator().manual_seed(0)
    rewards = torch.randn(steps, envs, generator=g)
    values = torch.randn(steps, envs, generator=g)
    last_values = torch.randn(envs, generator=g)
    starts = torch.rand(steps, envs, generator=g) < 0.3
    dones = torch.rand(envs, generator=g) < 0.5
    buf = RolloutBuffer(steps, spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)), "cpu", lam, gamma, envs)
    buf.rewards[:] = rewards.numpy()
    buf.values[:] = values.numpy()
    buf.episode_starts[:] = starts.float().numpy()
    buf.compute_returns_and_advantage(last_values, dones.numpy())
    # SB3's layout: episode_starts[t + 1] ends transition t (terminal, no bootstrap)
    ends = torch.cat([starts[1:], dones[None]])
    next_values = torch.cat([values[1:], last_values[None]])
    adv = semi_markov_gae(
        values,
        next_values,
        rewards,
        torch.full_like(rewards, gamma),
        ends,
        ends,
        torch.ones(steps, envs, dtype=torch.bool),
        lam,
    )
    assert torch.allclose(adv, torch.as_tensor(buf.advantages), atol=1e-5)


def _gated_graph(high_agent, horizon: int = 13):  # noqa: ANN001, ANN201
    """High level alarmed by a low level of horizon 3: its options last 4 env steps."""
    env = CounterEnv((1, 1), horizon=horizon)
    low = LearningBlock(
        "low",
        RecordingAgent(scale=0.0),
        ["observation", "setpoint"],
        "action",
        "reward",
        horizon=3,
        steps_per_fit=100,
    )
    fit = 2 if high_agent.algo == "PPO" else 1
    high = LearningBlock(
        "high",
        high_agent,
        ["observation"],
        "setpoint",
        "reward",
        alarm_keys=[("low", "alarm")],
        steps_per_fit=fit,
    )
    return env, ControlGraph([high, low], env=env)


@pytest.mark.parametrize("case", ["sb3-sac", "torchrl-sac", "sb3-ppo", "torchrl-ppo"])
def test_alarm_gated_block_durations_reach_the_learner(case):
    gamma = 0.9
    agent = (
        make_agent(case, gamma=gamma) if "ppo" in case else make_agent(case, gamma=gamma, learning_starts=0)
    )
    env, graph = _gated_graph(agent)
    seen: list[torch.Tensor] = []
    store = agent.store
    agent.store = lambda t, m: (seen.append(t["duration"][m].clone()), store(t, m))[1]
    Runner(env, graph).learn(2)
    durations = torch.cat(seen).tolist()
    assert durations[:3] == [4, 4, 4]
    model = agent.models[0] if agent.models else None
    if case == "sb3-sac":
        n = model.replay_buffer.pos
        assert np.allclose(
            model.replay_buffer.discounts[:n, 0], gamma ** np.array(durations, dtype=np.float64)
        )
    elif case == "torchrl-sac":
        stored = agent.replay.data["duration"][0, : int(agent.replay.size[0])].tolist()
        assert stored == durations
    else:
        assert (
            agent.fit is not None
            and (agent.models[0]._n_updates if case == "sb3-ppo" else agent.n_updates[0]) > 0
        )
