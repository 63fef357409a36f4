"""Deep-RL adapters (SB3 and TorchRL) driven through real learning blocks.

Shapes and learning on the counter env, the semi-Markov discount inside the TD targets /
GAE (hand-checked against constant target networks), save/load through the graph's
state_dict, per-run reproducibility, TensorBoard tags, and (slow) Pendulum learning.
"""

from __future__ import annotations

import copy
import importlib.util
import math
import random
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from hcgl_torch import ControlGraph, LearningBlock, Runner
from hcgl_torch.agents.deep_common import action_bounds, scale_action, unscale_action
from hcgl_torch.agents.deep_seeding import GlobalStreams
from hcgl_torch.agents.sb3 import SB3Agent
from hcgl_torch.agents.sb3_buffers import SemiMarkovReplayBuffer, semi_markov_gae
from hcgl_torch.agents.torchrl_agents import TorchRLAgent
from hcgl_torch.agents.torchrl_modules import element_sequences
from hcgl_torch.rng import RunRNG, seeds_for_runs
from hcgl_torch.testing import CounterEnv, RecordingAgent

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parent.parent
LOW, HIGH = -0.5, 2.0
SMALL = {"policy_kwargs": {"net_arch": [16, 16]}}


def make_agent(case: str, runs: int = 1, **kw):  # noqa: ANN201
    """Small, fast versions of every adapter (CounterEnv: reward = the action); ``kw``
    overrides the defaults."""
    cont = {"action_low": LOW, "action_high": HIGH}
    algo = case.split("-")[1].upper()
    if case.startswith("sb3"):
        base = {
            "SAC": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, **cont},
            "TD3": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, "policy_delay": 1, **cont},
            "DQN": {
                "n_actions": 3,
                "learning_starts": 20,
                "batch_size": 16,
                "gradient_steps": 1,
                "target_update_interval": 20,
                "exploration_fraction": 0.5,
                "total_timesteps": 300,
            },
            "PPO": {"batch_size": 16, "n_epochs": 2, **cont},
        }[algo]
        return SB3Agent(algo, runs=runs, **{**base, **copy.deepcopy(SMALL), **kw})
    base = {
        "SAC": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, **cont},
        "DQN": {
            "n_actions": 3,
            "learning_starts": 20,
            "batch_size": 16,
            "gradient_steps": 1,
            "eps_steps": 200,
        },
        "PPO": {"batch_size": 16, "n_epochs": 2, **cont},
    }[algo]
    return TorchRLAgent(algo, runs=runs, **{**base, "hidden": (16, 16), **kw})


CASES = ["sb3-sac", "sb3-td3", "sb3-dqn", "sb3-ppo", "torchrl-sac", "torchrl-dqn", "torchrl-ppo"]


def flat_graph(agent, runs: int, envs: int, horizon: int = 10):  # noqa: ANN001, ANN201
    env = CounterEnv((runs, envs), horizon=horizon)
    fit = 20 if agent.algo == "PPO" else 4
    block = LearningBlock(
        "deep", agent, ["observation"], "action", "reward", horizon=horizon, steps_per_fit=fit
    )
    return env, ControlGraph([block], env=env)


def run_params(agent, r: int) -> torch.Tensor:  # noqa: ANN001
    return torch.cat([p.detach().reshape(-1).clone() for p in agent._run_parameters(r)])


def one_transition(obs, action, reward, next_obs, absorbing, duration, last=False) -> TensorDict:  # noqa: ANN001
    """A hand transition for one run and one element (batch [1, 1])."""
    t = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt).reshape(1, 1, -1)  # noqa: E731
    return TensorDict(
        observation=t(obs),
        action=t(action),
        reward=torch.tensor([[float(reward)]]),
        next_observation=t(next_obs),
        absorbing=torch.tensor([[bool(absorbing)]]),
        last=torch.tensor([[bool(last)]]),
        duration=torch.tensor([[int(duration)]]),
        batch_size=(1, 1),
    )


def constant_net(params, value: float) -> None:  # noqa: ANN001
    """Zero every weight/bias of an MLP's parameters and set the output bias to ``value``
    (the net then outputs ``value`` everywhere: ReLU(0) = 0 in the hidden layers)."""
    with torch.no_grad():
        for p in params:
            p.zero_()
        params[-1].fill_(value)


def constant_td_params(td, value: float) -> None:  # noqa: ANN001
    """As :func:`constant_net` for TorchRL's functional (TensorDictParams) parameters."""
    keys = list(td.keys(True, True))
    with torch.no_grad():
        for k in keys:
            td.get(k).zero_()
        out_bias = max((k for k in keys if k[-1] == "bias"), key=lambda k: int(k[-2]))
        td.get(out_bias).fill_(value)


# ---------------------------------------------------------------------------- helpers


def test_action_bounds_and_scaling():
    low, high = action_bounds(-2.0, [1.0, 3.0])
    assert low.tolist() == [-2.0, -2.0] and high.tolist() == [1.0, 3.0]
    a = torch.tensor([[-2.0, 3.0], [1.0, 0.5]])
    lo, hi = torch.as_tensor(low), torch.as_tensor(high)
    assert torch.allclose(unscale_action(scale_action(a, lo, hi), lo, hi), a)
    assert torch.allclose(scale_action(torch.tensor([-2.0, 3.0]), lo, hi), torch.tensor([-1.0, 1.0]))
    with pytest.raises(ValueError):
        action_bounds(1.0, 0.0)
    with pytest.raises(ValueError):
        action_bounds(-math.inf, 1.0)


def test_constructor_errors():
    with pytest.raises(ValueError, match="algo"):
        SB3Agent("A2C")
    with pytest.raises(ValueError, match="n_actions"):
        SB3Agent("DQN")
    with pytest.raises(ValueError, match="continuous"):
        SB3Agent("SAC", n_actions=3)
    with pytest.raises(ValueError, match="algo"):
        TorchRLAgent("TD3")
    with pytest.raises(ValueError, match="n_actions"):
        TorchRLAgent("DQN")


def test_torchrl_module_does_not_shadow_torchrl():
    import torchrl

    import hcgl_torch.agents.torchrl_agents as mod

    assert Path(torchrl.__file__).parent.name == "torchrl" and "hcgl_torch" not in torchrl.__file__
    assert mod.TorchRLAgent is TorchRLAgent


def test_global_streams_are_per_run_and_leave_globals_alone():
    s = GlobalStreams([5, 6])
    before = (torch.get_rng_state().clone(), np.random.get_state()[1].copy())
    with s.use(0):
        a0 = torch.rand(3)
        n0 = np.random.rand(2)
    with s.use(1):
        a1 = torch.rand(3)
    assert torch.equal(torch.get_rng_state(), before[0]) and np.array_equal(
        np.random.get_state()[1], before[1]
    )
    s2 = GlobalStreams([5, 6])
    with s2.use(0):  # run 0 alone draws the same numbers
        assert torch.equal(torch.rand(3), a0) and np.allclose(np.random.rand(2), n0)
    assert not torch.equal(a0, a1)
    state = copy.deepcopy(s.state_dict())
    with s.use(0):
        nxt = torch.rand(3)
    s.load_state_dict(state)
    with s.use(0):
        assert torch.equal(torch.rand(3), nxt)


# ---------------------------------------------------------------------------- acting & training


@pytest.mark.parametrize("case", CASES)
def test_acts_with_shapes_and_trains(case):
    runs, envs = 2, 2
    agent = make_agent(case, runs)
    env, graph = flat_graph(agent, runs, envs)
    runner = Runner(env, graph, seed=0)
    runner.evaluate(1)  # binds the block (builds the models) without storing or fitting
    assert agent.built and len(agent.models) == runs
    obs = torch.arange(runs * envs, dtype=torch.float32).reshape(runs, envs, 1)
    a = agent.act(obs)
    assert a.shape == (runs, envs, agent.action_dim) and a.dtype == torch.float32
    a_masked = agent.act(obs, torch.tensor([[True, False], [False, False]]))
    assert a_masked.shape == (runs, envs, agent.action_dim) and torch.all(a_masked[1] == 0)
    before = [run_params(agent, r) for r in range(runs)]
    fits: list[dict] = []
    fit = agent.fit
    agent.fit = lambda m: fits.append(fit(m)) or fits[-1]
    actions: list[torch.Tensor] = []
    global_state = torch.get_rng_state().clone()
    runner.learn(15, callback=lambda td: actions.append(td["action"].clone()))
    assert torch.equal(torch.get_rng_state(), global_state)  # the adapters leave the global generator alone
    assert fits
    for r in range(runs):
        assert not torch.equal(before[r], run_params(agent, r)), f"run {r} did not train"
        losses = [
            v[r].item() for d in fits for k, v in d.items() if "loss" in k and not math.isnan(v[r].item())
        ]
        assert losses and all(math.isfinite(x) for x in losses)
    acts = torch.stack(actions)
    if agent.discrete:
        assert set(acts.unique().tolist()) <= {0.0, 1.0, 2.0}
    else:
        assert acts.min() >= LOW - 1e-5 and acts.max() <= HIGH + 1e-5
    agent.deterministic = True
    d1, d2 = agent.act(obs), agent.act(obs)
    assert torch.equal(d1, d2)
    assert torch.all(agent.parameter_norm() > 0)


def test_sb3_schedules_and_counters_follow_the_graph():
    agent = make_agent("sb3-dqn", runs=1)
    env, graph = flat_graph(agent, 1, 2)
    Runner(env, graph).learn(10)
    model = agent.models[0]
    assert model.num_timesteps == 10 * 10  # one per stored transition
    assert model._current_progress_remaining == pytest.approx(1 - 100 / 300)
    assert model.exploration_rate == pytest.approx(model.exploration_schedule(1 - 100 / 300))
    assert model.exploration_rate < model.exploration_initial_eps
    assert model._n_updates > 0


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


@pytest.mark.parametrize("algo", ["SAC", "DQN"])
@pytest.mark.parametrize("absorbing", [False, True])
def test_torchrl_td_target_uses_steps_to_next_obs(algo, absorbing):
    gamma, k, c, reward = 0.9, 3, 2.0, 1.5
    kw = {"n_actions": 2} if algo == "DQN" else {"action_low": -1.0, "action_high": 1.0}
    agent = TorchRLAgent(algo, gamma=gamma, learning_starts=0, batch_size=4, hidden=(8, 8), **kw)
    _setup(agent)
    m = agent.models[0]
    if algo == "SAC":
        constant_td_params(m.loss.qvalue_network_params, 0.0)
        constant_td_params(m.loss.target_qvalue_network_params, c)
        with torch.no_grad():
            m.loss.log_alpha.fill_(-30.0)
    else:
        constant_td_params(m.loss.value_network_params, 0.0)
        constant_td_params(m.loss.target_value_network_params, c)
    agent.store(
        one_transition([0.1, 0.2], [1.0] if algo == "DQN" else [0.5], reward, [0.3, 0.4], absorbing, k),
        torch.ones(1, 1, dtype=torch.bool),
    )
    batch = m.buffer.sample()
    assert torch.all(batch["steps_to_next_obs"] == k)
    m.loss(batch)  # the online Q is 0, so the td error is the target (SAC: |.|, DQN: squared)
    target = batch["td_error"].reshape(-1)
    target = target.sqrt() if algo == "DQN" else target
    expected = reward + (0.0 if absorbing else gamma**k * c)
    assert torch.allclose(target, torch.full((4,), expected), atol=1e-5)


def _two_cycles(agent) -> None:  # noqa: ANN001
    """E = 2: cycle 1 both elements store (e0: r=1, k=2; e1: r=3, k=1, absorbing), cycle 2
    only e0 (r=2, k=3)."""
    obs = torch.zeros(1, 2, 1)
    both, first = torch.ones(1, 2, dtype=torch.bool), torch.tensor([[True, False]])
    agent.start_episode(obs, both)
    agent.act(obs, both)
    t1 = TensorDict(
        observation=obs,
        action=torch.zeros(1, 2, 1),
        reward=torch.tensor([[1.0, 3.0]]),
        next_observation=obs,
        absorbing=torch.tensor([[False, True]]),
        last=torch.tensor([[False, True]]),
        duration=torch.tensor([[2, 1]]),
        batch_size=(1, 2),
    )
    agent.store(t1, both)
    agent.act(obs, first)
    t2 = TensorDict(
        observation=obs,
        action=torch.zeros(1, 2, 1),
        reward=torch.tensor([[2.0, 0.0]]),
        next_observation=obs,
        absorbing=torch.zeros(1, 2, dtype=torch.bool),
        last=torch.zeros(1, 2, dtype=torch.bool),
        duration=torch.tensor([[3, 1]]),
        batch_size=(1, 2),
    )
    agent.store(t2, first)


def _hand_gae(gamma: float, lam: float, c: float) -> list[float]:
    a1 = 2 + gamma**3 * c - c  # e0, second transition: end of batch, bootstraps
    a0 = (1 + gamma**2 * c - c) + gamma**2 * lam * a1
    return [a0, a1, 3 - c]  # e1: absorbing


def test_torchrl_ppo_gae_uses_steps_to_next_obs():
    gamma, lam, c = 0.9, 0.8, 2.0
    agent = TorchRLAgent("PPO", gamma=gamma, gae_lambda=lam, hidden=(8, 8), action_low=-1.0, action_high=1.0)
    _setup(agent, obs_dim=1, envs=2)
    constant_td_params(agent.models[0].loss.critic_network_params, c)
    _two_cycles(agent)
    rollouts = agent._rollouts[0]
    seq, valid = element_sequences([td for td, _ in rollouts], [mk for _, mk in rollouts], 2)
    assert valid.tolist() == [[True, True], [True, False]]
    assert seq["steps_to_next_obs"][valid].reshape(-1).tolist() == [2, 3, 1]
    out = agent.advantages(0, seq)
    assert torch.allclose(
        out["advantage"][valid].reshape(-1), torch.tensor(_hand_gae(gamma, lam, c)), atol=1e-5
    )
    assert torch.isfinite(seq["action_log_prob"][valid]).all()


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
    model = agent.models[0]
    if case == "sb3-sac":
        n = model.replay_buffer.pos
        assert np.allclose(
            model.replay_buffer.discounts[:n, 0], gamma ** np.array(durations, dtype=np.float64)
        )
    elif case == "torchrl-sac":
        stored = model.buffer[: len(model.buffer)]["steps_to_next_obs"].reshape(-1).tolist()
        assert stored == durations
    else:
        assert (
            agent.fit is not None
            and (agent.models[0]._n_updates if case == "sb3-ppo" else agent.n_updates[0]) > 0
        )


# ---------------------------------------------------------------------------- state


@pytest.mark.parametrize(
    "case", ["sb3-sac", "sb3-dqn", "sb3-ppo", "torchrl-sac", "torchrl-dqn", "torchrl-ppo"]
)
def test_state_dict_round_trip_resumes_exactly(case):
    agent = make_agent(case, runs=2, save_replay_buffer=True)
    env, graph = flat_graph(agent, 2, 2)
    runner = Runner(env, graph, seed=3)
    runner.learn(4)
    saved = copy.deepcopy(graph.state_dict())
    assert any(k.endswith("agent._extra_state") for k in saved)
    j1 = runner.learn(4).J
    p1 = [run_params(agent, r) for r in range(2)]
    graph.load_state_dict(copy.deepcopy(saved))
    assert not torch.equal(run_params(agent, 0), p1[0])  # back to the saved parameters
    j2 = runner.learn(4).J
    assert torch.equal(j1, j2)
    for r in range(2):
        assert torch.equal(p1[r], run_params(agent, r))


@pytest.mark.parametrize("case", ["sb3-sac", "sb3-td3", "torchrl-sac", "torchrl-ppo"])
def test_state_dict_loads_into_a_fresh_graph(case):
    agent = make_agent(case, runs=2)
    env, graph = flat_graph(agent, 2, 2)
    Runner(env, graph, seed=1).learn(5)
    saved = graph.state_dict()
    fresh = make_agent(case, runs=2)
    env2, graph2 = flat_graph(fresh, 2, 2)
    graph2.load_state_dict(saved)  # not set up yet: applied when the block binds
    Runner(env2, graph2, seed=1).evaluate(1)
    obs = torch.linspace(0, 5, 4).reshape(2, 2, 1)
    agent.deterministic = fresh.deterministic = True
    assert torch.equal(agent.act(obs), fresh.act(obs))
    for r in range(2):
        assert torch.equal(run_params(agent, r), run_params(fresh, r))
    opt_a = (
        agent.models[0].actor.optimizer
        if case.startswith("sb3")
        else next(iter(agent.models[0].optimizers.values()))
    )
    opt_b = (
        fresh.models[0].actor.optimizer
        if case.startswith("sb3")
        else next(iter(fresh.models[0].optimizers.values()))
    )
    sa, sb = opt_a.state_dict()["state"], opt_b.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)


@pytest.mark.parametrize("case", ["sb3-sac", "torchrl-sac"])
def test_batched_runs_equal_separate_runs(case):
    def returns(runs: int, seed: int) -> torch.Tensor:
        agent = make_agent(case, runs)
        env, graph = flat_graph(agent, runs, 2)
        return Runner(env, graph, seed=seed).learn(6).J

    batched = returns(2, 0)
    assert torch.equal(batched[1:], returns(1, 1))
    assert torch.equal(batched, returns(2, 0))  # same seed => same numbers


def test_sb3_tensorboard_tags_under_the_block_name(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    agent = make_agent("sb3-sac", tensorboard_log=tmp_path, name="deep", log_interval=20)
    env, graph = flat_graph(agent, 1, 1)
    Runner(env, graph).learn(6)
    agent.close()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "deep/train/critic_loss" in tags and "deep/train/actor_loss" in tags
    assert all(t.startswith("deep/") for t in tags)


# ---------------------------------------------------------------------------- Pendulum (slow)


def _pendulum():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("pendulum_recipe", ROOT / "recipes" / "pendulum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sb3-sac", "torchrl-sac"])
def test_pendulum_learns(kind):
    random.seed(0)
    result = _pendulum().run(kind, steps=20_000, seed=0, eval_episodes=10, verbose=False)
    assert result["eval_return"] > -400, result
