"""REINFORCE and eNAC: the update against hand-computed values and numpy (lstsq, pinv) on
scripted batches, segments with E > 1 elements, batched runs == separate runs, dtypes,
learning on a toy task and a real graph on the Runner in every compile mode."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import ShipSteering
from hcgl_torch import ControlGraph, GraphError, LearningBlock, Runner
from hcgl_torch.agents import (
    ENAC,
    REINFORCE,
    AdaptiveStep,
    DiagonalGaussianPolicy,
    Features,
    Identity,
    LearningRate,
    PolynomialBasis,
)
from hcgl_torch.engine.agents import StateAgentAdapter, masked_agent
from hcgl_torch.rng import RunRNG, seeds_for_runs
from tests.agent_toys import F64, PointMass, drive, script, transition

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

import ship_steering_small as small  # noqa: E402

AGENTS = {"reinforce": REINFORCE, "enac": ENAC}


def toy_agent(name: str, R: int) -> REINFORCE | ENAC:
    """The agent on the point mass (as GPOMDP's toy agent): a ~ N(w s, std^2), d = 2."""
    return AGENTS[name](DiagonalGaussianPolicy(Identity(1), std_init=0.5), AdaptiveStep(2e-3), runs=R, gamma=0.99)


def reference(segments: list[tuple[np.ndarray, float]], name: str) -> np.ndarray:
    """The update direction of a batch of segments (S_i, J_i), by the definitions."""
    S = np.stack([s for s, _ in segments])
    J = np.array([j for _, j in segments])
    if name == "reinforce":
        with np.errstate(divide="ignore", invalid="ignore"):
            b = (S**2 * J[:, None]).sum(0) / (S**2).sum(0)
        b[~np.isfinite(b)] = 0.0
        return (S * (J[:, None] - b)).mean(0)
    psi = np.concatenate([S, np.ones((len(J), 1))], 1)
    return (np.linalg.pinv(psi) @ J)[: S.shape[1]]  # MushroomRL: np.linalg.pinv(PSI).dot(R)


# ---------------------------------------------------------------------------- closed form
# a ~ N(w s, std^2) at w = 0, std = 1: grad log pi = [a s, a^2 - 1]; gamma = 0.5
#   episode 1: (s=1, a=2, r=1)                 S1 = [2, 3],  J1 = 1
#   episode 2: (s=1, a=1, r=2), (s=2, a=1, r=4) S2 = [3, 0],  J2 = 2 + 0.5 * 4 = 4
#   episode 3: (s=1, a=0, r=-3)                S3 = [0, -1], J3 = -3
HAND = [[(1.0, 2.0, 1.0)], [(1.0, 1.0, 2.0), (2.0, 1.0, 4.0)], [(1.0, 0.0, -3.0)]]
# REINFORCE: b = [(4 + 36) / 13, (9 - 3) / 10] = [40/13, 0.6];
#   grad = [2 (1 - 40/13) + 3 (4 - 40/13), 3 (1 - 0.6) + (-1)(-3 - 0.6)] / 3 = [-6/13, 1.6]
# eNAC: [S, 1] w' = J is square: 3 w0 + v = 4, -w1 + v = -3, 2 w0 + 3 w1 + v = 1
#   -> w = [2.4, -0.2], v = -3.2
EXPECTED = {"reinforce": [-6 / 13, 1.6], "enac": [2.4, -0.2]}


def play_episodes(agent: REINFORCE | ENAC, episodes: list[list[tuple[float, float, float]]]) -> None:
    """Store scripted one-element episodes of ``(s, a, r)`` steps (run 0 of the agent)."""
    one = torch.ones(1, 1, dtype=torch.bool)
    f = lambda x: torch.tensor([[[x]]], dtype=F64)  # noqa: E731
    for steps in episodes:
        agent.start_episode(f(steps[0][0]), one)
        for k, (s, a, r) in enumerate(steps):
            last = torch.tensor([[k == len(steps) - 1]])
            agent.store(transition(f(s), f(a), f(r), f(s), last, last), one)


@pytest.mark.parametrize("name", list(AGENTS))
def test_update_matches_hand_computed_values(name: str) -> None:
    policy = DiagonalGaussianPolicy(Identity(1), std_init=1.0)
    agent = AGENTS[name](policy, LearningRate(1.0), gamma=0.5, dtype=F64)
    agent.setup(1, 1, 1, RunRNG(seeds_for_runs(0, 1)))
    play_episodes(agent, HAND)
    np.testing.assert_allclose(agent.state["_buf_score"][0, :3].numpy(), [[2, 3], [3, 0], [0, -1]])
    np.testing.assert_allclose(agent.state["_buf_j"][0, :3].numpy(), [1, 4, -3])
    info = agent.fit(torch.tensor([True]))
    np.testing.assert_allclose(policy.get_flat()[0].numpy(), [0.0, 1.0] + np.array(EXPECTED[name]), rtol=1e-12)
    assert info["episodes"].tolist() == [3.0] and info["J_mean"].tolist() == [2 / 3]
    np.testing.assert_allclose(info["grad_norm"].numpy(), [np.linalg.norm(EXPECTED[name])])


@pytest.mark.parametrize("episodes", [5, 2], ids=["overdetermined", "underdetermined"])
def test_enac_is_the_least_squares_solution(episodes: int) -> None:
    """More segments than d + 1: numpy's lstsq; fewer (a singular Fisher matrix): the minimum
    norm solution, numpy's pinv; collinear scores too."""
    g = np.random.default_rng(3)
    S, J = g.normal(size=(episodes, 2)), g.normal(size=episodes)
    agent = ENAC(DiagonalGaussianPolicy(Identity(1)), LearningRate(1.0), dtype=F64)
    w = agent.estimate(torch.from_numpy(S)[None], torch.from_numpy(J)[None])[0].numpy()
    psi = np.concatenate([S, np.ones((episodes, 1))], 1)
    np.testing.assert_allclose(w, np.linalg.lstsq(psi, J, rcond=None)[0][:2], rtol=1e-10)
    np.testing.assert_allclose(w, reference(list(zip(S, J)), "enac"), rtol=1e-10)
    S[:, 1] = 2 * S[:, 0]  # collinear scores: the minimum-norm solution, finite
    w = agent.estimate(torch.from_numpy(S)[None], torch.from_numpy(J)[None])[0].numpy()
    np.testing.assert_allclose(w, reference(list(zip(S, J)), "enac"), rtol=1e-8, atol=1e-12)


def test_a_float_step_is_adaptive_and_masked_runs_hold() -> None:
    agent = REINFORCE(DiagonalGaussianPolicy(Identity(1), std_init=1.0), 0.01, runs=2, gamma=0.5, dtype=F64)
    agent.setup(1, 1, 1, RunRNG(seeds_for_runs(0, 2)))
    for run in (0, 1):
        one = torch.tensor([[run == 0], [run == 1]])
        for steps in HAND:
            for k, (s, a, r) in enumerate(steps):
                last = torch.full((2, 1), k == len(steps) - 1)
                x = torch.full((2, 1, 1), s, dtype=F64)
                agent.store(transition(x, torch.full_like(x, a), torch.full_like(x, r), x, last, last), one)
    before = agent.policy.get_flat()
    info = agent.fit(torch.tensor([True, False]))
    delta = agent.policy.get_flat() - before
    np.testing.assert_allclose(delta[0].numpy(), 0.1 * np.array(EXPECTED["reinforce"]) / np.linalg.norm(
        EXPECTED["reinforce"]), rtol=1e-12)  # step norm sqrt(0.01)
    assert torch.equal(delta[1], torch.zeros(2, dtype=F64)) and torch.isnan(info["grad_norm"][1])
    assert info["episodes"].tolist() == [3.0, 0.0] and agent.state["_count"].tolist() == [0, 3]
    agent.clear(torch.tensor([False, True]))
    assert agent.state["_count"].tolist() == [0, 0]


# ---------------------------------------------------------------------------- segments, E > 1
def run_script(name: str, R: int, E: int, fit_partial: bool, seed: int, fits: dict[int, list[bool]],
               runs: slice | None = None) -> tuple[list[np.ndarray], REINFORCE | ENAC]:
    """Scripted transitions with random masks; per fit the parameter change of every run,
    checked against :func:`reference` on the segments tracked here. ``runs``: play only
    these runs of the script (a separate agent of fewer runs)."""
    runs = runs or slice(0, R)
    n = len(range(R)[runs])
    policy = DiagonalGaussianPolicy(Features(PolynomialBasis(), Identity(2)), std_init=0.8)
    agent = AGENTS[name](policy, LearningRate(1.0), runs=n, gamma=0.9, fit_partial=fit_partial, dtype=F64)
    agent.setup(2, 1, E, RunRNG(seeds_for_runs(0, n)))
    policy.set_flat(torch.tensor([[0.3, -0.5, 0.2, 0.8], [-0.1, 0.4, 0.7, 1.1], [0.2, 0.1, -0.3, 0.9]],
                                 dtype=F64)[runs])
    current = [[[np.zeros(4), 0.0, 1.0, 0] for _ in range(E)] for _ in range(n)]  # S, J, disc, steps
    batch: list[list] = [[] for _ in range(n)]
    deltas = []

    def close(r: int, e: int) -> None:
        s, j, _, t = current[r][e]
        if t:
            batch[r].append((s, j))
        current[r][e] = [np.zeros(4), 0.0, 1.0, 0]

    def fit(run_mask: list[bool]) -> None:
        before = policy.get_flat()
        for r in range(n):
            if run_mask[r] and fit_partial:
                for e in range(E):
                    close(r, e)
        agent.fit(torch.tensor(run_mask))
        delta = (policy.get_flat() - before).numpy()
        for r in range(n):
            if run_mask[r] and batch[r]:
                np.testing.assert_allclose(delta[r], reference(batch[r], name), rtol=1e-9, atol=1e-12)
            else:
                assert not delta[r].any()
            if run_mask[r]:
                batch[r] = []
        deltas.append(delta)

    for k, step in enumerate(script(R, E, 40, seed)):
        step = {key: v[runs] for key, v in step.items()}
        g = policy.grad_log_prob(step["obs"], step["action"]).numpy()
        td = transition(step["obs"], step["action"], step["reward"], step["obs"], step["last"], step["last"])
        agent.store(td, step["mask"])
        for r, e in step["mask"].nonzero().tolist():
            el = current[r][e]
            el[0], el[1] = el[0] + g[r, e], el[1] + el[2] * step["reward"][r, e].item()
            el[2], el[3] = el[2] * 0.9, el[3] + 1
            if step["last"][r, e]:
                close(r, e)
        if k in fits:
            fit(fits[k][runs])
        agent.start_episode(step["obs"], step["last"])
    fit([True] * n)
    return deltas, agent


FITS = {13: [True, False, True], 27: [False, True, True]}  # runs fit with segments in flight


@pytest.mark.parametrize("fit_partial", [False, True], ids=["uncut", "cut"])
@pytest.mark.parametrize("name", list(AGENTS))
def test_segments_with_elements_match_the_definition(name: str, fit_partial: bool) -> None:
    deltas, agent = run_script(name, 3, 2, fit_partial, seed=4, fits=FITS)
    assert all(np.abs(d).sum() > 0 for d in deltas)


@pytest.mark.parametrize("name", list(AGENTS))
def test_scripted_runs_batched_equal_separate(name: str) -> None:
    """Runs with different segment counts per batch (eNAC solves them in groups): each run's
    updates are bit for bit those of a one-run agent fed its slice of the script."""
    batched, _ = run_script(name, 3, 3, False, seed=8, fits=FITS)
    for r in range(3):
        single, _ = run_script(name, 3, 3, False, seed=8, fits=FITS, runs=slice(r, r + 1))
        for b, s in zip(batched, single):
            assert np.array_equal(b[r], s[0])


@pytest.mark.parametrize("name", list(AGENTS))
def test_batched_runs_equal_separate_runs(name: str) -> None:
    seed, R, episodes = 11, 3, 15
    batched = toy_agent(name, R)
    ret_b = drive(batched, PointMass(R, 2, seed), episodes, 5, seed)
    for r in range(R):
        single = toy_agent(name, 1)
        ret_s = drive(single, PointMass(1, 2, seed + r), episodes, 5, seed + r)
        assert torch.equal(ret_s[0], ret_b[r])
        assert torch.equal(single.policy.get_flat()[0], batched.policy.get_flat()[r])
    assert not torch.equal(ret_b[0], ret_b[1])  # the runs really differ


@pytest.mark.parametrize("name", list(AGENTS))
def test_estimates_match_the_analytic_lqr_gradient(name: str) -> None:
    """1-D LQR s' = s + a, r = -(s^2 + a^2), a ~ N(w s, sigma^2), s0 = 1, T = 4 steps. REINFORCE
    estimates grad J; eNAC the natural gradient F^-1 grad J, with the trajectory Fisher matrix
    F = diag(sum_t E[s_t^2] / sigma^2, 2 T / sigma^2) (the noise eps_t = (a_t - w s_t) / sigma
    is independent of s_t and of the past, so the cross terms vanish)."""
    w0, sigma0, gamma, T, R, E = -0.3, 0.5, 0.9, 4, 8, 4000
    params = torch.tensor([w0, sigma0], dtype=F64, requires_grad=True)
    m, J, fisher_w = torch.tensor(1.0, dtype=F64), torch.tensor(0.0, dtype=F64), 0.0
    for t in range(T):
        w, sg = params
        J = J - gamma**t * ((1 + w**2) * m + sg**2)
        fisher_w += float(m.detach()) / sigma0**2
        m = (1 + w) ** 2 * m + sg**2
    (true,) = torch.autograd.grad(J, params)
    if name == "enac":
        true = true / torch.tensor([fisher_w, 2 * T / sigma0**2], dtype=F64)
    policy = DiagonalGaussianPolicy(Identity(1), std_init=sigma0, weights_init=[[w0]])
    agent = AGENTS[name](policy, 1.0, runs=R, gamma=gamma, dtype=F64)
    agent.setup(1, 1, E, RunRNG(seeds_for_runs(0, R)))
    s = torch.ones(R, E, 1, dtype=F64)
    on = torch.ones(R, E, dtype=torch.bool)
    agent.start_episode(s, on)
    for t in range(T):
        a = agent.act(s, on)
        r = -(s[..., 0] ** 2 + a[..., 0] ** 2)
        last = torch.full((R, E), t == T - 1)
        agent.store(transition(s, a, r, s + a, torch.zeros_like(last), last), on)
        s = s + a
    est = agent.gradient()  # [R, 2]: one independent estimate per run
    mean, se = est.mean(0), est.std(0) / R**0.5
    assert torch.all((mean - true).abs() < 4 * se + 0.02 * true.abs()), (mean, se, true)
    assert torch.allclose(mean, true, rtol=0.1), (mean, true)


# ---------------------------------------------------------------------------- learning
@pytest.mark.parametrize("name", list(AGENTS))
def test_improves_on_toy_task(name: str) -> None:
    R, episodes = 4, 100
    returns = drive(toy_agent(name, R), PointMass(R, 2, 3), episodes, 10, 3)
    first, last = returns[:, :10].mean(1), returns[:, -20:].mean(1)  # per run; first: before any fit
    assert first.mean() < -8 and torch.all(last > first + 4), (first, last)  # w = 0 gives about -10


# ---------------------------------------------------------------------------- a real graph
def flat_ship(name: str, R: int, E: int, dtype: torch.dtype, agent_dtype: torch.dtype | None = None):  # noqa: ANN201
    """Flat ship small (200 tiles) with the agent, episodes cut at 60 steps, fit every 2."""
    env = ShipSteering(small=True, batch_size=[R, E], dtype=dtype)
    env.horizon, env._horizon_t = 60, torch.tensor(60)
    agent = AGENTS[name](DiagonalGaussianPolicy(small.ship_tiles(), std_init=0.1, action_dim=1),
                         AdaptiveStep(1e-3), runs=R, gamma=0.99, dtype=agent_dtype)
    block = LearningBlock(name, agent, in_keys=["observation"], out_key="action", reward_key="reward",
                          horizon=env.horizon, episodes_per_fit=2)
    return env, ControlGraph([block], env=env), agent


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(AGENTS))
def test_runs_on_the_runner_in_the_envs_dtype(name: str, dtype: torch.dtype) -> None:
    env, graph, agent = flat_ship(name, 2, 2, dtype)
    assert agent.dtype == dtype and agent.policy.weights.dtype == dtype and agent.policy.std.dtype == dtype
    before = agent.policy.get_flat()
    assert bool((before[:, -1] == (0.1 if dtype == torch.float64 else float(torch.tensor(0.1)))).all())
    stats = Runner(env, graph, seed=0).learn(4)
    assert graph.block(name).n_fits.tolist() == [2, 2] and torch.isfinite(stats.J).all()
    after = agent.policy.get_flat()
    assert after.dtype == dtype and not torch.equal(after[0], before[0]) and not torch.equal(after[0], after[1])


@pytest.mark.parametrize("name", list(AGENTS))
def test_refused_where_they_cannot_run(name: str) -> None:
    with pytest.raises(GraphError, match=rf"block '{name}': {AGENTS[name].__name__} was built with "
                                         r"dtype=torch.float32, the environment runs in torch.float64"):
        flat_ship(name, 2, 1, torch.float64, agent_dtype=torch.float32)
    env, graph, agent = flat_ship(name, 2, 1, torch.float32)
    agent.fit_partial = True  # cutting in-flight segments at a fit: the Runner's event-driven path only
    with pytest.raises(NotImplementedError, match=rf"block '{name}': the masked engine does not support "
                                                  rf"{AGENTS[name].__name__}\(fit_partial=True\)"):
        Runner(env, graph, compile="eager")
    with pytest.raises(ValueError, match="action_dim 2 != policy's 1"):
        AGENTS[name](DiagonalGaussianPolicy(Identity(1)), 0.1).setup(1, 2, 1, RunRNG(seeds_for_runs(0, 1)))


# ---------------------------------------------------------------------------- every compile mode
def play_modes(name: str, compile: str | None, R: int = 3, E: int = 2) -> tuple[list, Runner, REINFORCE | ENAC]:
    """Flat ship small: learn (runs at their own pace, segments in flight at fits with E = 2),
    evaluate, learn again."""
    env, graph, agent = flat_ship(name, R, E, torch.float32)
    runner = Runner(env, graph, seed=2, compile=compile)
    stats = [runner.learn(10), runner.evaluate(2, log=False), runner.learn(5)]
    return stats, runner, agent


def assert_same_play(a: tuple, b: tuple, name: str, tol: float) -> None:
    (sa, ra, xa), (sb, rb, xb) = a, b
    for x, y in zip(sa, sb):
        assert torch.equal(x.episodes, y.episodes) and torch.equal(x.steps, y.steps)
        torch.testing.assert_close(x.J, y.J, rtol=tol, atol=tol)
    assert ra.total_cycles == rb.total_cycles
    ba, bb = ra.graph.block(name), rb.graph.block(name)
    assert torch.equal(ba.n_fits, bb.n_fits) and ba.n_fits.min() >= 5
    assert torch.equal(ba._rng.counter, bb._rng.counter)
    for p, q in ((xa.policy.weights, xb.policy.weights), (xa.policy.std, xb.policy.std)):
        torch.testing.assert_close(p, q, rtol=tol, atol=tol)
    assert torch.equal(xa.state["_count"], xb.state["_count"]) and torch.equal(xa.state["_steps"], xb.state["_steps"])
    assert not torch.equal(xb.policy.std, torch.full_like(xb.policy.std, float(torch.tensor(0.1))))  # it learned


@pytest.mark.parametrize("name", list(AGENTS))
def test_the_masked_cycle_equals_the_runner(name: str) -> None:
    """compile="eager": the agent's own methods in the fixed layout (N + 1 slots, no host
    sync) give compile=None's episodes, fits, random counters and parameters."""
    ref, masked = play_modes(name, None), play_modes(name, "eager")
    assert type(masked_agent(masked[2], 2, 60, 4)) is StateAgentAdapter  # not called on the host
    assert masked[2].state["_buf_j"].shape[1] < ref[2].state["_buf_j"].shape[1]  # it ran in the fixed layout
    assert_same_play(ref, masked, name, 1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(AGENTS))
def test_the_aot_cycle_equals_eager(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """compile="aot" (an AOTInductor package, eNAC's pinv inside it) plays as compile="eager"."""
    monkeypatch.setenv("HCGL_AOT_CACHE", str(tmp_path))
    eager = play_modes(name, "eager")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an eager fallback would make this test vacuous
        aot = play_modes(name, "aot")
    assert aot[1]._aot.compiled >= 1 and os.listdir(tmp_path)
    assert_same_play(eager, aot, name, 1e-4)
