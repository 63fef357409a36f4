"""The run-stacked TorchRL agents (SAC, TD3, DQN): R runs batched equal R one-run agents with
the same seeds (actions, losses, parameters; runs that act, store and fit on different cycles
and take different numbers of gradient steps), each learns a small toy, and a checkpoint
(``weights_only=True``) loaded into a fresh graph resumes exactly. The pieces: per-run Adam,
replay, noise-driven TanhNormal."""

from __future__ import annotations

import io
import math

import pytest
import torch
from tensordict import TensorDict

from hcgl_torch import ControlGraph, LearningBlock, Runner
from hcgl_torch.agents.torchrl_agents import PerRunTorchRLAgent, TorchRLAgent
from hcgl_torch.agents.torchrl_batched import BatchedTorchRLAgent
from hcgl_torch.agents.torchrl_batched_nets import NoiseTanhNormal
from hcgl_torch.agents.torchrl_replay import RunReplay
from hcgl_torch.agents.torchrl_run_optim import RunAdam
from hcgl_torch.rng import RunRNG, seeds_for_runs
from tests.deep_toys import HIGH, LOW, TRACK_TARGETS, TrackEnv, run_params

ALGOS = ["SAC", "TD3", "DQN", "PPO"]


def _agent(algo: str, runs: int, **kw) -> TorchRLAgent:
    """``algo``: an algorithm, or ``"PPO-discrete"`` (PPO with a categorical policy)."""
    base = {"learning_starts": 4, "batch_size": 8, "hidden": (16, 16), "buffer_size": 40, "lr": 1e-3}
    if algo == "DQN":
        base |= {"n_actions": 3, "eps_steps": 40}
    elif algo == "PPO-discrete":
        algo, base = "PPO", {**base, "n_actions": 3}
    else:
        base |= {"action_low": LOW, "action_high": HIGH}
    return TorchRLAgent(algo, runs=runs, **{**base, **kw})


def test_torchrl_agent_builds_the_batched_agent():
    for algo in [*ALGOS, "PPO-discrete"]:
        assert isinstance(_agent(algo, 2), BatchedTorchRLAgent)
    # TanhNormal's entropy bonus is a Monte-Carlo estimate from the global generator: per run
    ppo = TorchRLAgent("PPO", runs=2, action_low=LOW, action_high=HIGH, entropy_coeff=0.01)
    assert isinstance(ppo, PerRunTorchRLAgent) and isinstance(ppo, TorchRLAgent)
    assert isinstance(TorchRLAgent("PPO", n_actions=3, entropy_coeff=0.01), BatchedTorchRLAgent)
    with pytest.raises(ValueError, match="algo must be one of"):
        TorchRLAgent("A2C")


# ---------------------------------------------------------------------------- batched == alone


def _drive(agent: TorchRLAgent, runs: list[int], cycles: int = 36) -> tuple[list, list]:
    """Protocol calls for the global runs ``runs`` (E = 2, obs_dim 2): acting, storing and
    fitting masks differ by run, cycle and element; durations 1-3; absorbing and sub-episode
    ends. Returns the actions (zero where not used) and the fit diagnostics."""
    r = torch.tensor(runs, dtype=torch.float32).reshape(-1, 1, 1)
    e = torch.arange(2, dtype=torch.float32).reshape(1, -1, 1)
    ri, ei = r[..., 0].long(), e[..., 0].long()
    agent.setup(2, agent.action_dim, 2, RunRNG(torch.tensor(runs), salt=11))

    def obs(t: int) -> torch.Tensor:
        return torch.cat([torch.sin(r + 0.3 * t + e), torch.cos(0.5 * t - r + 0 * e)], -1)

    actions, fits = [], []
    for t in range(cycles):
        use = (t + ei) % (ri + 2) != 0  # run r stores (r + 1) / (r + 2) of its elements
        a = agent.act(obs(t), use)
        actions.append(a)
        transition = TensorDict(
            observation=obs(t), action=a, reward=-(a[..., 0] - obs(t)[..., 0]) ** 2, next_observation=obs(t + 1),
            absorbing=(ri + ei + t) % 7 == 6, last=((ri + ei + t) % 7 == 6) | (t % 5 == 4),
            duration=1 + (ri + ei + t) % 3, batch_size=use.shape,
        )
        agent.store(transition, use)
        if t % 3 == 2:
            fits.append(agent.fit((ri[:, 0] + t // 3) % 3 != 1))
    return actions, fits


@pytest.mark.parametrize("algo", [*ALGOS, "PPO-discrete"])
def test_batched_runs_equal_one_run_agents(algo):
    ppo = {"n_epochs": 2, "batch_size": 5}
    kw = {"PPO": ppo, "PPO-discrete": ppo, "TD3": {"policy_delay": 2}}.get(algo, {})
    batched = _agent(algo, 3, **kw)
    acts, fits = _drive(batched, [0, 1, 2])
    assert len(set(batched.n_updates.tolist())) >= 2  # the runs took different numbers of steps
    if not algo.startswith("PPO"):
        assert batched.replay.size.tolist() == [36, 40, 40]  # two wrapped their ring
    for r in range(3):
        alone = _agent(algo, 1, **kw)
        acts_r, fits_r = _drive(alone, [r])
        for a, b in zip(acts, acts_r):
            assert torch.allclose(a[r : r + 1], b, atol=1e-5)
        for d, d_r in zip(fits, fits_r):
            assert d_r.keys() <= d.keys()  # a key nobody reported is missing; NaN where one run did not
            for k in d:
                v_r = d_r.get(k, torch.tensor([math.nan]))
                assert torch.allclose(d[k][r : r + 1], v_r, rtol=1e-4, atol=1e-5, equal_nan=True), (k, r)
        assert torch.allclose(run_params(batched, r), run_params(alone, 0), atol=1e-5)
        assert torch.equal(batched.n_updates[r : r + 1], alone.n_updates)
    trained = [k for d in fits for k, v in d.items() if "loss" in k and not torch.isnan(v).all()]
    assert trained


# ---------------------------------------------------------------------------- learning


def _track(agent: TorchRLAgent, runs: int, envs: int = 4, steps_per_fit: int | None = None):  # noqa: ANN202
    # DQN's action is the index 0..2: its targets are indices (the same pattern)
    targets = (0.0, 2.0, 1.0) if agent.discrete else TRACK_TARGETS
    env = TrackEnv((runs, envs), horizon=3, targets=targets)
    block = LearningBlock("deep", agent, ["observation"], "action", "reward", horizon=3,
                          steps_per_fit=steps_per_fit or envs)
    return Runner(env, ControlGraph([block], env=env), seed=0)


def _greedy_J(agent: TorchRLAgent, runner: Runner) -> torch.Tensor:
    agent.deterministic = True
    j = runner.evaluate(1, log=False).J
    agent.deterministic = False
    return j


@pytest.mark.parametrize("algo", ALGOS)
def test_learns_the_track_toy(algo):
    """The best action depends on the state (TrackEnv, horizon 3); J = 0 is optimal. Before
    learning the greedy policies lose 2-5 per episode; after 150 episodes (450 transitions, one
    gradient step per transition; PPO: 10 epochs per 48 transitions) every run gained > 1 and
    they lose < 0.5 on average."""
    kw = {"gamma": 0.5, "learning_starts": 32, "batch_size": 32, "hidden": (32, 32), "lr": 3e-3,
          "buffer_size": 2000, "gradient_steps": -1}
    if algo == "DQN":
        agent = TorchRLAgent(algo, runs=2, n_actions=3, eps_steps=600, **kw)
    else:
        kw |= {"SAC": {"alpha_init": 0.1}, "PPO": {"n_epochs": 10}}.get(algo, {})
        agent = TorchRLAgent(algo, runs=2, action_low=LOW, action_high=HIGH, **kw)
    runner = _track(agent, 2, steps_per_fit=48 if algo == "PPO" else None)
    before = _greedy_J(agent, runner)
    runner.learn(150)
    after = _greedy_J(agent, runner)
    assert after.mean() > -0.5 and torch.all(after > before + 1.0), (before, after)


# ---------------------------------------------------------------------------- save / resume


@pytest.mark.parametrize("algo", ALGOS)
def test_checkpoint_resumes_exactly_in_a_fresh_graph(algo):
    def build():  # noqa: ANN202
        agent = _agent(algo, 2, buffer_size=1_000_000)
        return agent, _track(agent, 2)

    agent, runner = build()
    runner.learn(5)
    saved = io.BytesIO()
    torch.save({"graph": runner.graph.state_dict()}, saved)
    j_straight = runner.learn(5).J
    params = [run_params(agent, r) for r in range(2)]
    saved.seek(0)
    ckpt = torch.load(saved, weights_only=True)  # what --resume loads: tensors and containers only
    (state,) = [v for k, v in ckpt["graph"].items() if k.endswith("agent._extra_state")]
    if algo == "PPO":  # its rollouts end with every learn call
        assert "replay" not in state
    else:  # 5 episodes of 3 steps: the used slots, not 10^6
        assert state["replay"]["data"]["reward"].shape == (2, 5 * 3)
    fresh, runner2 = build()
    runner2.graph.load_state_dict(ckpt["graph"])  # applied when the block binds
    assert torch.equal(runner2.learn(5).J, j_straight)
    for r in range(2):
        assert torch.equal(run_params(fresh, r), params[r])
    assert torch.equal(fresh.n_updates, agent.n_updates)
    assert algo == "PPO" or torch.equal(fresh.replay.size, agent.replay.size)
    group = {"DQN": "q", "PPO": "ppo"}.get(algo, "actor")
    assert any(bool(m.any()) for m, _ in agent.optim.moments[group])
    for (m, v), (m2, v2) in zip(agent.optim.moments[group], fresh.optim.moments[group]):
        assert torch.equal(m, m2) and torch.equal(v, v2)


# ---------------------------------------------------------------------------- pieces


def test_run_adam_is_torch_adam_per_run_and_masked_runs_keep_their_state():
    torch.manual_seed(0)
    w0 = torch.randn(2, 3, 4)
    grads = [torch.randn(2, 3, 4) for _ in range(3)]
    w = w0.clone().requires_grad_()
    opt = RunAdam({"g": [(w, 0)]}, runs=2, lr=0.1)
    ref = w0[0].clone().requires_grad_()
    ref_opt = torch.optim.Adam([ref], lr=0.1)
    for g in grads:
        w.grad, ref.grad = g.clone(), g[0].clone()
        opt.step({"g": torch.tensor([True, False])})
        ref_opt.step()
    assert torch.allclose(w[0], ref, atol=1e-6)
    assert torch.equal(w[1], w0[1]) and opt.steps["g"].tolist() == [3.0, 0.0]
    both = w0.clone().requires_grad_()  # every run steps: the foreach path
    opt = RunAdam({"g": [(both, 0)]}, runs=2, lr=0.1)
    refs = [w0[r].clone().requires_grad_() for r in range(2)]
    ref_opt = torch.optim.Adam(refs, lr=0.1)
    for g in grads:
        both.grad = g.clone()
        for r in range(2):
            refs[r].grad = g[r].clone()
        opt.step({"g": torch.tensor([True, True])})
        ref_opt.step()
    assert torch.allclose(both, torch.stack(refs), atol=1e-6)


def test_noise_tanh_normal_is_the_reparameterised_tanh_normal():
    loc, scale, noise = torch.tensor([[0.3, -2.0]]), torch.tensor([[0.5, 0.1]]), torch.tensor([[1.2, -0.4]])
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([2.0, 1.0])
    d = NoiseTanhNormal(loc, scale, noise, low=low, high=high)
    a, lp = d.rsample_and_log_prob()
    expected = low + (torch.tanh(loc + scale * noise) + 1) * (high - low) / 2
    assert torch.allclose(a, expected)
    assert torch.allclose(lp, d.log_prob(a), atol=1e-4)
    with pytest.raises(ValueError, match="sample_shape"):
        d.rsample((3,))


def test_run_replay_rings_per_run_and_saves_the_used_slots():
    buf = RunReplay(2, capacity=3, obs_dim=1, action_dim=1)

    def step(value: float, mask: list[list[bool]]) -> None:
        x = torch.full((2, 2, 1), value) + torch.tensor([0.0, 0.5]).reshape(1, 2, 1)
        buf.extend({"observation": x, "action": x, "next_observation": x, "reward": x[..., 0],
                    "absorbing": torch.zeros(2, 2, dtype=torch.bool), "last": torch.zeros(2, 2, dtype=torch.bool)},
                   torch.tensor(mask))

    step(1.0, [[True, True], [True, False]])
    step(2.0, [[True, True], [False, False]])
    assert buf.size.tolist() == [3, 1] and buf.cursor.tolist() == [1, 1]
    assert buf.data["reward"][0].tolist() == [2.5, 1.5, 2.0]  # run 0 wrapped: 1.0 was overwritten
    state = buf.state_dict()
    assert state["data"]["reward"].shape == (2, 3) and buf.data["duration"][1, 0] == 1
    again = RunReplay(2, capacity=3, obs_dim=1, action_dim=1)
    again.load_state_dict(state)
    step(3.0, [[False, False], [True, True]])
    again_step = {k: v.clone() for k, v in buf.data.items()}
    assert again.size.tolist() == [3, 1] and torch.equal(again.data["reward"][0], again_step["reward"][0])
    rows = buf.sample(64, RunRNG(seeds_for_runs(0, 2)))
    assert set(rows["reward"][1].tolist()) <= {1.0, 3.0, 3.5}


@pytest.mark.parametrize("discrete", [False, True])
def test_run_replay_extend_of_every_element_is_element_by_element(discrete):  # noqa: ANN001
    """An extend in which every element stores (its shortcut) writes what storing the
    elements one at a time does, wrapping the ring within one call included."""
    whole, one_by_one = (RunReplay(2, capacity=5, obs_dim=2, action_dim=1, discrete=discrete) for _ in range(2))
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        t = {"observation": torch.randn(2, 3, 2, generator=g), "next_observation": torch.randn(2, 3, 2, generator=g),
             "action": torch.randint(0, 3, (2, 3, 1), generator=g).float(), "reward": torch.randn(2, 3, generator=g),
             "absorbing": torch.rand(2, 3, generator=g) < 0.5, "last": torch.rand(2, 3, generator=g) < 0.5,
             "duration": torch.randint(1, 4, (2, 3), generator=g)}
        whole.extend(t, torch.ones(2, 3, dtype=torch.bool))
        for e in range(3):
            one_by_one.extend(t, torch.arange(3).expand(2, 3) == e)
    assert whole.size.tolist() == [5, 5] and whole.cursor.tolist() == one_by_one.cursor.tolist() == [4, 4]
    assert all(torch.equal(whole.data[k], one_by_one.data[k]) for k in whole.data)


def test_fit_diagnostics_reach_tensorboard_under_the_block_name(tmp_path):
    """fit() returns [R] tensors; the block logs their mean over runs and fits per epoch as
    ``<block>/fit/<name>``: losses, SAC's alpha and entropy, DQN's epsilon."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    expected = {"SAC": {"loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"},
                "TD3": {"loss_actor", "loss_qvalue"}, "DQN": {"loss", "epsilon"},
                "PPO": {"loss_objective", "loss_critic"}}
    for algo, keys in expected.items():
        agent = _agent(algo, 2)
        env = TrackEnv((2, 2), horizon=3)
        block = LearningBlock("deep", agent, ["observation"], "action", "reward", horizon=3,
                              steps_per_fit=12 if algo == "PPO" else 2)
        runner = Runner(env, ControlGraph([block], env=env), seed=0, log_dir=tmp_path / algo)
        runner.evaluate(1, log=False)  # binds the block; stores nothing
        d = agent.fit(torch.ones(2, dtype=torch.bool))  # nothing stored: no update, no numbers
        assert all(bool(torch.isnan(v).all()) for k, v in d.items() if k != "epsilon")
        runner.learn(12)
        runner.writer.flush()
        acc = EventAccumulator(str(tmp_path / algo))
        acc.Reload()
        tags = {t.split("/")[-1] for t in acc.Tags()["scalars"] if t.startswith("deep/fit/")}
        assert tags == keys, (algo, tags)
        alpha = [e.value for e in acc.Scalars("deep/fit/alpha")] if algo == "SAC" else [1.0]
        assert all(0 < a <= 1.0 for a in alpha) and all(math.isfinite(e.value) for e in acc.Scalars(
            f"deep/fit/{sorted(keys)[0]}"))


@pytest.mark.parametrize("algo", ["SAC", "PPO"])
def test_per_run_agent_still_trains(algo):
    """The per-run path: continuous PPO with an entropy bonus (what TorchRLAgent builds for it)
    and PerRunTorchRLAgent's SAC (kept for comparison)."""
    kw = {"entropy_coeff": 0.01, "batch_size": 8, "n_epochs": 2} if algo == "PPO" else {
        "learning_starts": 8, "batch_size": 8, "gradient_steps": 1}
    agent = (TorchRLAgent if algo == "PPO" else PerRunTorchRLAgent)(
        algo, runs=2, action_low=LOW, action_high=HIGH, hidden=(8, 8), **kw)
    assert isinstance(agent, PerRunTorchRLAgent)
    runner = _track(agent, 2, steps_per_fit=12)
    runner.evaluate(1, log=False)
    before = [run_params(agent, r) for r in range(2)]
    runner.learn(12)
    for r in range(2):
        assert not torch.equal(before[r], run_params(agent, r))
