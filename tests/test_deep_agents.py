"""Deep-RL adapters (SB3 and TorchRL) driven through real learning blocks.

Shapes and learning on the counter env, save/load through the graph's state_dict, per-run
reproducibility, TensorBoard tags, and (slow) Pendulum learning. The semi-Markov TD targets
and GAE: test_deep_semi_markov.py.
"""

from __future__ import annotations

import copy
import importlib.util
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from hcgl_torch import Runner
from hcgl_torch.agents.deep_common import action_bounds, scale_action, unscale_action
from hcgl_torch.agents.deep_seeding import GlobalStreams
from hcgl_torch.agents.sb3 import SB3Agent
from hcgl_torch.agents.torchrl_agents import TorchRLAgent
from hcgl_torch.agents.torchrl_batched import BATCHED
from hcgl_torch.rng import RunRNG, seeds_for_runs
from tests.deep_toys import (
    CASES,
    HIGH,
    LOW,
    flat_graph,
    make_agent,
    run_params,
)

ROOT = Path(__file__).resolve().parent.parent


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
        TorchRLAgent("A2C")
    with pytest.raises(ValueError, match="continuous"):
        TorchRLAgent("TD3", n_actions=3)
    with pytest.raises(ValueError, match="n_actions"):
        TorchRLAgent("DQN")
    with pytest.raises(TypeError, match="policy_delay"):  # a TD3 option on the per-run PPO
        TorchRLAgent("PPO", action_low=-1.0, action_high=1.0, entropy_coeff=0.01, policy_delay=2)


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
    assert agent.built and (agent.algo in BATCHED or len(agent.models) == runs)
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


# ---------------------------------------------------------------------------- state


@pytest.mark.parametrize(
    "case", ["sb3-sac", "sb3-dqn", "sb3-ppo", "torchrl-sac", "torchrl-td3", "torchrl-dqn", "torchrl-ppo"]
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


def _adam_first_moments(agent) -> list[torch.Tensor]:  # noqa: ANN001
    if agent.algo in BATCHED and isinstance(agent, TorchRLAgent):
        return [m for group in agent.optim.moments.values() for m, _ in group]
    model = agent.models[0]
    opt = model.actor.optimizer if isinstance(agent, SB3Agent) else next(iter(model.optimizers.values()))
    return [s["exp_avg"] for s in opt.state_dict()["state"].values()]


@pytest.mark.parametrize("case", ["sb3-sac", "sb3-td3", "torchrl-sac", "torchrl-td3", "torchrl-ppo"])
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
    ma, mb = _adam_first_moments(agent), _adam_first_moments(fresh)
    assert len(ma) == len(mb) > 0 and any(bool(m.any()) for m in ma)
    assert all(torch.equal(a, b) for a, b in zip(ma, mb))


@pytest.mark.parametrize("case", ["sb3-sac", "torchrl-sac", "torchrl-ppo"])
def test_batched_runs_equal_separate_runs(case):
    def returns(runs: int, seed: int) -> torch.Tensor:
        agent = make_agent(case, runs)
        env, graph = flat_graph(agent, runs, 2)
        return Runner(env, graph, seed=seed).learn(6).J

    batched, alone = returns(2, 0), returns(1, 1)
    if case.startswith("sb3"):  # one model per run: bitwise
        assert torch.equal(batched[1:], alone)
    else:  # run-stacked parameters: to float rounding (tests/test_torchrl_batched.py)
        assert torch.allclose(batched[1:], alone, rtol=1e-5, atol=1e-5)
    assert torch.equal(batched, returns(2, 0))  # same seed => same numbers


def _hand_transitions(runs: int, envs: int, step: int, discrete: bool) -> TensorDict:
    g = torch.Generator().manual_seed(step)
    obs = torch.rand(runs, envs, 1, generator=g)
    action = torch.randint(0, 3, (runs, envs, 1), generator=g).float() if discrete else (
        LOW + (HIGH - LOW) * torch.rand(runs, envs, 1, generator=g))
    return TensorDict(observation=obs, action=action, reward=torch.rand(runs, envs, generator=g),
                      next_observation=torch.rand(runs, envs, 1, generator=g),
                      absorbing=torch.rand(runs, envs, generator=g) < 0.1,
                      last=torch.rand(runs, envs, generator=g) < 0.2,
                      duration=torch.randint(1, 4, (runs, envs), generator=g), batch_size=(runs, envs))


@pytest.mark.parametrize(("case", "ladder"), [("torchrl-sac", 8), ("torchrl-td3", 8), ("torchrl-dqn", 8),
                                             ("torchrl-sac", 2), ("torchrl-td3", 2)])
def test_unaligned_fits_equal_separate_runs(case, ladder):
    """Runs that store different numbers of transitions and fit at different cycles: the
    rounds where only some runs take a gradient step are computed on a copy of just those
    runs (RunSubsets; with ladder 2 of 3 runs, one active run is copied with an inactive one,
    masked); each run still equals a one-run agent fed its own rows."""
    runs, envs, salt = 3, 2, 77
    kw = {"learning_starts": 3, "batch_size": 8, "hidden": (8, 8)}
    kw |= {"policy_delay": 2} if case.endswith("td3") else {}
    batched = make_agent(case, runs, **kw)
    batched.setup(1, 1, envs, RunRNG(seeds_for_runs(0, runs), salt=salt))
    batched.subsets.ladder = ladder
    alone = []
    for r in range(runs):
        agent = make_agent(case, 1, **kw)
        agent.setup(1, 1, envs, RunRNG(seeds_for_runs(r, 1), salt=salt))
        alone.append(agent)
    g = torch.Generator().manual_seed(5)
    diag = []
    for step in range(12):
        t = _hand_transitions(runs, envs, step, batched.discrete)
        mask = torch.rand(runs, envs, generator=g) < 0.7
        fit = torch.rand(runs, generator=g) < 0.6
        batched.store(t, mask)
        out = batched.fit(fit)
        for r, agent in enumerate(alone):
            agent.store(t[r:r + 1], mask[r:r + 1])
            one = agent.fit(fit[r:r + 1])
            for key, v in one.items():
                diag.append((out[key][r].item(), v[0].item()))
    assert set(batched.subsets.cache) == ({1, 2} if ladder == 8 else {2}), "no round had only some runs active"
    for r, agent in enumerate(alone):
        assert torch.allclose(run_params(batched, r), run_params(agent, 0), rtol=1e-4, atol=1e-5), f"run {r}"
        assert torch.equal(batched.n_updates[r:r + 1], agent.n_updates)
    got, want = torch.tensor(diag).T
    assert got.isnan().equal(want.isnan()) and torch.allclose(got.nan_to_num(), want.nan_to_num(), rtol=1e-4, atol=1e-5)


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
