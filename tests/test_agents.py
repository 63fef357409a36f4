"""Algorithms: batched runs == separate runs, learning on a toy task, GPOMDP against brute
force and a closed-form LQR gradient. Black-box and Q(lambda) updates: test_agents_updates.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hcgl_torch.agents import GPOMDP, DiagonalGaussianPolicy, Features, Identity, LearningRate, PolynomialBasis
from hcgl_torch.rng import RunRNG, seeds_for_runs
from tests.agent_toys import AGENTS, F64, PER_FIT, drive, script, toy_env, transition


# ---------------------------------------------------------------------------- batched == separate
@pytest.mark.parametrize("name", list(AGENTS))
def test_batched_runs_equal_separate_runs(name: str) -> None:
    seed, R, episodes = 11, 3, 15
    batched = AGENTS[name](R)
    ret_b = drive(batched, toy_env(name, R, seed), episodes, PER_FIT[name], seed)
    for r in range(R):
        single = AGENTS[name](1)
        ret_s = drive(single, toy_env(name, 1, seed + r), episodes, PER_FIT[name], seed + r)
        assert torch.equal(ret_s[0], ret_b[r])
        for (key, pb), (_, ps) in zip(batched.state_dict().items(), single.state_dict().items()):
            assert torch.equal(pb[r : r + 1], ps), key
    assert not torch.equal(ret_b[0], ret_b[1])  # the runs really differ


# ---------------------------------------------------------------------------- learning
@pytest.mark.parametrize("name", list(AGENTS))
def test_improves_on_toy_task(name: str) -> None:
    R, episodes = 4, 60 if name in ("qlambda", "watkins") else 100
    agent = AGENTS[name](R)
    returns = drive(agent, toy_env(name, R, 3), episodes, PER_FIT[name], 3)
    first, last = returns[:, :10].mean(1), returns[:, -20:].mean(1)  # per run; first: before any fit
    if name in ("qlambda", "watkins"):
        assert torch.all(returns[:, :5].mean(1) < -12) and torch.all(last > -8), (first, last)  # optimum: -7
    else:
        assert first.mean() < -8 and torch.all(last > first + 4), (first, last)  # w = 0 gives about -10


def _brute_gpomdp(segments: list[tuple[np.ndarray, np.ndarray]], estimator: str) -> np.ndarray:
    """segments: (grad log pi per step [T, d], rho per step [T]) -> the batch gradient."""
    scores = [np.cumsum(g, 0) for g, _ in segments]
    t_max = max(len(r) for _, r in segments)
    d = segments[0][0].shape[1]
    num, den = np.zeros((t_max, d)), np.zeros((t_max, d))
    for gs, (_, rho) in zip(scores, segments):
        for t in range(len(rho)):
            num[t] += rho[t] * gs[t] ** 2
            den[t] += gs[t] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        b = num / den
    b[~np.isfinite(b)] = 0.0
    grad = np.zeros(d)
    for gs, (_, rho) in zip(scores, segments):
        for t in range(len(rho)):
            grad += (gs[t] if estimator == "correct" else gs[-1]) * (rho[t] - b[t])
    return grad / len(segments)


def _brute_gpomdp_uncut(window: list[tuple], ended: list[tuple], estimator: str) -> np.ndarray:
    """In-flight segments not cut at fits. window: (t, G_t, rho_t) of every step stored since the
    last fit; ended: (G per step [T, d], rho per step [T]) of the segments that ended since."""
    d = window[0][1].shape[0]
    t_max = max(max(t for t, _, _ in window) + 1, max(len(r) for _, r in ended))
    num, den = np.zeros((t_max, d)), np.zeros((t_max, d))
    for t, gs, rho in window:
        num[t] += rho * gs**2
        den[t] += gs**2
    with np.errstate(divide="ignore", invalid="ignore"):
        b = num / den
    b[~np.isfinite(b)] = 0.0
    grad = np.zeros(d)
    if estimator == "correct":
        for t, gs, rho in window:
            grad += gs * (rho - b[t])
    else:
        for gs, rho in ended:
            grad += gs[-1] * (rho[:, None] - b[: len(rho)]).sum(0)
    return grad / len(ended)


@pytest.mark.parametrize("fit_partial", [False, True], ids=["uncut", "cut"])
@pytest.mark.parametrize("estimator", ["correct", "2018"])
def test_gpomdp_matches_brute_force(estimator: str, fit_partial: bool) -> None:
    R, E, gamma = 2, 2, 0.9
    policy = DiagonalGaussianPolicy(Features(PolynomialBasis(), Identity(2)), std_init=0.8)
    agent = GPOMDP(policy, LearningRate(1.0), runs=R, gamma=gamma, estimator=estimator, fit_partial=fit_partial,
                   dtype=F64)
    agent.setup(2, 1, E, RunRNG(seeds_for_runs(0, R)))
    policy.set_flat(torch.tensor([[0.3, -0.5, 0.2, 0.8], [-0.1, 0.4, 0.7, 1.1]], dtype=F64))
    agent.start_episode(torch.zeros(R, E, 2, dtype=F64), torch.ones(R, E, dtype=torch.bool))
    current = [[([], []) for _ in range(E)] for _ in range(R)]  # per element: (g list, r list)
    batch: list[list] = [[] for _ in range(R)]
    window: list[list] = [[] for _ in range(R)]  # (t, G_t, rho_t) stored since the run's last fit

    def close(r: int, e: int) -> None:
        gs, rs = current[r][e]
        if rs:
            batch[r].append((np.stack(gs), np.array(rs) * gamma ** np.arange(len(rs))))
        current[r][e] = ([], [])

    def fit(run_mask: list[bool]) -> None:
        before = policy.get_flat()
        for r in range(R):
            if run_mask[r] and fit_partial:
                for e in range(E):
                    close(r, e)
        agent.fit(torch.tensor(run_mask))
        delta = policy.get_flat() - before
        for r in range(R):
            if run_mask[r]:
                if fit_partial:
                    expected = _brute_gpomdp(batch[r], estimator)
                else:
                    ended = [(np.cumsum(g, 0), rho) for g, rho in batch[r]]
                    expected = _brute_gpomdp_uncut(window[r], ended, estimator)
                np.testing.assert_allclose(delta[r].numpy(), expected, rtol=1e-9)
                batch[r], window[r] = [], []
            else:
                assert torch.equal(delta[r], torch.zeros_like(delta[r]))

    for k, step in enumerate(script(R, E, 40, seed=4)):
        g = policy.grad_log_prob(step["obs"], step["action"])
        td = transition(
            step["obs"], step["action"], step["reward"].unsqueeze(-1), step["obs"], step["last"], step["last"]
        )
        agent.store(td, step["mask"])
        for r, e in step["mask"].nonzero().tolist():
            current[r][e][0].append(g[r, e].numpy())
            current[r][e][1].append(step["reward"][r, e].item())
            t = len(current[r][e][1]) - 1
            window[r].append((t, np.sum(current[r][e][0], 0), gamma**t * current[r][e][1][-1]))
            if step["last"][r, e]:
                close(r, e)
        if k in (13, 27):
            fit([True, False] if k == 13 else [False, True])  # in-flight segments of one run
        agent.start_episode(step["obs"], step["last"])
    fit([True, True])


def test_gpomdp_gradient_matches_analytic_lqr() -> None:
    """1-D LQR s' = s + a, r = -(s^2 + a^2), a ~ N(w s, sigma^2), s0 = 1, T = 4 steps."""
    w0, sigma0, gamma, T, R, E = -0.3, 0.5, 0.9, 4, 8, 4000
    params = torch.tensor([w0, sigma0], dtype=F64, requires_grad=True)
    m, J = torch.tensor(1.0, dtype=F64), torch.tensor(0.0, dtype=F64)
    for t in range(T):
        w, sg = params
        J = J - gamma**t * ((1 + w**2) * m + sg**2)
        m = (1 + w) ** 2 * m + sg**2
    (true_grad,) = torch.autograd.grad(J, params)

    agent = GPOMDP(
        DiagonalGaussianPolicy(Identity(1), std_init=sigma0, weights_init=[[w0]]), 1.0, runs=R, gamma=gamma
    )
    agent.setup(1, 1, E, RunRNG(seeds_for_runs(0, R)))
    s = torch.ones(R, E, 1)
    on = torch.ones(R, E, dtype=torch.bool)
    agent.start_episode(s, on)
    for t in range(T):
        a = agent.act(s)
        r = -(s[..., 0] ** 2 + a[..., 0] ** 2)
        last = torch.full((R, E), t == T - 1)
        agent.store(transition(s, a, r, s + a, torch.zeros_like(last), last), on)
        s = s + a
    est = agent.gradient().to(F64)  # [R, 2]: one independent estimate per run
    mean, se = est.mean(0), est.std(0) / math.sqrt(R)
    assert torch.all((mean - true_grad).abs() < 4 * se + 0.02 * true_grad.abs()), (mean, se, true_grad)
    assert torch.allclose(mean, true_grad, rtol=0.1)
