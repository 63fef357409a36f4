"""Algorithms: black-box (PGPE, REPS, RWR) and Q(lambda) updates against numpy/scipy and
brute force; GPOMDP memory; clear() drops partial data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from hcgl_torch.agents import (
    GPOMDP,
    PGPE,
    REPS,
    RWR,
    AdaptiveStep,
    DiagonalGaussianPolicy,
    GaussianDiagonalDistribution,
    Identity,
    QLambda,
)
from hcgl_torch.rng import RunRNG, seeds_for_runs
from tests.agent_toys import AGENTS, F64, PointMass, drive, linear_policy, script, toy_env, transition


# ---------------------------------------------------------------------------- black-box updates
def _run_black_box_script(agent, R: int, E: int, seed: int):  # noqa: ANN001, ANN202
    """Drive ``agent`` with scripted rewards; returns per fit: (run_mask, batches, before, after)."""
    agent.setup(1, 1, E, RunRNG(seeds_for_runs(seed, R)))
    agent.start_episode(torch.zeros(R, E, 1), torch.ones(R, E, dtype=torch.bool))
    # the distribution each element's theta was drawn from
    origin = agent.distribution.get_flat().double().numpy()[:, None].repeat(E, 1)
    ret = np.zeros((R, E))
    disc = np.ones((R, E))
    steps = np.zeros((R, E), dtype=int)
    batch: list[list] = [[] for _ in range(R)]
    fits = []

    def fit(run_mask: list[bool]) -> None:
        for r in range(R):
            if run_mask[r]:
                for e in range(E):
                    if agent.fit_partial and steps[r, e] > 0:  # partial segment, restarted
                        batch[r].append((agent.theta[r, e].double().numpy(), ret[r, e], origin[r, e].copy()))
                        ret[r, e], disc[r, e], steps[r, e] = 0.0, 1.0, 0
        before = agent.distribution.get_flat().double()
        agent.fit(torch.tensor(run_mask))
        fits.append((run_mask, [list(b) for b in batch], before, agent.distribution.get_flat().double()))
        for r in range(R):
            if run_mask[r]:
                batch[r] = []

    for k, step in enumerate(script(R, E, 60, seed)):
        obs = step["obs"][..., :1].float()
        action = agent.act(obs)
        td = transition(obs, action, step["reward"].float(), obs, step["last"], step["last"])
        agent.store(td, step["mask"])
        rew = step["reward"].float().double().numpy()
        for r, e in step["mask"].nonzero().tolist():
            ret[r, e] += disc[r, e] * rew[r, e]
            disc[r, e] *= agent.gamma
            steps[r, e] += 1
            if step["last"][r, e]:
                batch[r].append((agent.theta[r, e].double().numpy(), ret[r, e], origin[r, e].copy()))
                ret[r, e], disc[r, e], steps[r, e] = 0.0, 1.0, 0
        if k in (20, 41):
            fit([True, False, True] if k == 20 else [False, True, False])
        agent.start_episode(obs, step["last"])
        flat = agent.distribution.get_flat().double().numpy()
        for r, e in step["last"].nonzero().tolist():
            origin[r, e] = flat[r]
    fit([True, True, True])
    return fits


def _numpy_mle(theta: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sum_d = d.sum()
    z = sum_d - (d**2).sum() / sum_d
    mu = d.dot(theta) / sum_d
    return mu, np.sqrt(d.dot((theta - mu) ** 2) / z)


@pytest.mark.parametrize("fit_partial", [False, True], ids=["whole-episodes", "cut-partials"])
@pytest.mark.parametrize("name", ["pgpe", "reps", "rwr"])
def test_black_box_updates_match_numpy(name: str, fit_partial: bool) -> None:
    R, E, dim = 3, 2, 2
    dist = GaussianDiagonalDistribution(torch.tensor([0.2, -0.1]), torch.tensor([0.5, 1.5]))
    if name == "pgpe":
        agent = PGPE(linear_policy(), dist, AdaptiveStep(0.1), runs=R, gamma=0.9, fit_partial=fit_partial)
    elif name == "reps":
        agent = REPS(linear_policy(), dist, eps=0.3, runs=R, gamma=0.9, fit_partial=fit_partial)
    else:
        agent = RWR(linear_policy(), dist, beta=0.8, runs=R, gamma=0.9, fit_partial=fit_partial)
    for run_mask, batches, before, after in _run_black_box_script(agent, R, E, seed=6):
        for r in range(R):
            if not run_mask[r] or not batches[r]:
                assert torch.equal(before[r], after[r])
                continue
            theta = np.stack([t for t, _, _ in batches[r]])
            j = np.array([v for _, v, _ in batches[r]])
            # PGPE scores each sample under the distribution it was drawn from
            drawn_from = np.stack([o for _, _, o in batches[r]])
            mu, sigma = drawn_from[:, :dim], drawn_from[:, dim:]
            if name == "pgpe":
                g = np.concatenate([(theta - mu) / sigma**2, (theta - mu) ** 2 / sigma**3 - 1 / sigma], 1)
                b = np.mean(j[:, None] * g**2, 0) / np.mean(g**2, 0)
                b[~np.isfinite(b)] = 0
                grad = np.mean(g * (j[:, None] - b), 0)
                expected = before[r].numpy() + math.sqrt(0.1) * grad / np.linalg.norm(grad)
            else:
                if name == "reps":
                    eta = _scipy_eta(j, 0.3)
                    d = np.exp((j - j.max()) / eta)
                else:
                    d = np.exp(0.8 * (j - j.max()))
                expected = np.concatenate(_numpy_mle(theta, d))
            np.testing.assert_allclose(after[r].numpy(), expected, rtol=1e-3 if name == "reps" else 1e-5)


def _scipy_eta(j: np.ndarray, eps: float) -> float:
    def dual(e: np.ndarray) -> float:
        r = j - j.max()
        return e.item() * eps + e.item() * np.log(np.mean(np.exp(r / e.item()))) + j.max()

    bounds = ((np.finfo(np.float32).eps, np.inf),)
    return scipy.optimize.minimize(dual, np.ones(1), bounds=bounds).x.item()


def test_black_box_deterministic_uses_mean() -> None:
    agent = RWR(
        linear_policy(), GaussianDiagonalDistribution(torch.tensor([1.0, -2.0]), torch.ones(2)), beta=1.0
    )
    agent.setup(1, 1, 3, RunRNG(seeds_for_runs(0, 1)))
    agent.deterministic = True
    obs = torch.full((1, 3, 1), 2.0)
    agent.start_episode(obs, torch.ones(1, 3, dtype=torch.bool))
    assert torch.equal(agent.act(obs), torch.full((1, 3, 1), -3.0))
    agent.deterministic = False
    agent.start_episode(obs, torch.tensor([[True, False, True]]))
    theta = agent.theta
    assert torch.equal(theta[0, 1], torch.tensor([1.0, -2.0])) and not torch.equal(theta[0, 0], theta[0, 2])


# ---------------------------------------------------------------------------- Q(lambda)
@pytest.mark.parametrize("rule", ["reference", "watkins"])
def test_q_lambda_matches_brute_force(rule: str) -> None:
    S, A, alpha, lam, gamma = 5, 3, 0.4, 0.8, 0.95
    agent = QLambda(S, A, alpha, lam, gamma=gamma, epsilon=0.5, trace_rule=rule, dtype=F64)
    agent.setup(1, 1, 1, RunRNG(seeds_for_runs(0, 1)))
    g = torch.Generator().manual_seed(9)
    q, e = np.zeros((S, A)), np.zeros((S, A))
    s = 0
    one = torch.ones(1, 1, dtype=torch.bool)
    agent.start_episode(torch.tensor([[[0.0]]]), one)
    a = int(agent.act(torch.tensor([[[0.0]]])).item())
    pending = False
    for _ in range(300):
        s_next = int(torch.randint(S, (1,), generator=g))
        r = float(torch.randn(1, generator=g, dtype=F64))
        absorbing = bool(torch.rand(1, generator=g) < 0.1)
        last = absorbing or bool(torch.rand(1, generator=g) < 0.1)
        f = lambda x: torch.tensor([[[float(x)]]], dtype=F64)  # noqa: E731
        td = transition(f(s), f(a), f(r), f(s_next), torch.tensor([[absorbing]]), torch.tensor([[last]]))
        agent.store(td, one)
        agent.fit(torch.tensor([True]))
        a_star = int(np.argmax(q[s_next]))
        delta = r + gamma * (0.0 if absorbing else q[s_next, a_star]) - q[s, a]
        e[s, a] = 1.0
        q += alpha * delta * e
        if not absorbing:
            if rule == "reference":
                e = e * gamma * lam if a == a_star else np.zeros_like(e)
            else:
                pending = True
        if last:
            agent.start_episode(f(0), one)
            e[:] = 0.0
            pending = False
            s_next = 0
        a_next = int(agent.act(f(s_next)).item())
        if pending:
            e = e * gamma * lam if q[s_next, a_next] == q[s_next].max() else np.zeros_like(e)
            pending = False
        s, a = s_next, a_next
        np.testing.assert_allclose(agent.q.data[0].numpy(), q, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(agent.traces[0, 0].numpy(), e, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rule", ["reference", "watkins"])
def test_q_lambda_batched_elements_match_dense_rule(rule: str) -> None:
    """R = 2 runs of E = 3 elements, random masks: every element of a masked run holding a
    transition adds ``alpha delta e`` (all deltas from the Q before the fit); others hold."""
    R, E, S, A, alpha, lam, gamma = 2, 3, 4, 3, 0.3, 0.7, 0.9
    agent = QLambda(S, A, alpha, lam, runs=R, gamma=gamma, epsilon=0.4, trace_rule=rule, dtype=F64)
    agent.setup(1, 1, E, RunRNG(seeds_for_runs(3, R)))
    g = torch.Generator().manual_seed(5)
    q, e = np.zeros((R, S, A)), np.zeros((R, E, S, A))
    pending = np.zeros((R, E), dtype=bool)
    held = np.full((R, E), None, dtype=object)
    s = torch.zeros(R, E, 1, dtype=F64)
    agent.start_episode(s, torch.ones(R, E, dtype=torch.bool))
    a = agent.act(s)
    for k in range(120):
        mask = torch.rand(R, E, generator=g) < 0.6
        s_next = torch.randint(S, (R, E, 1), generator=g).to(F64)
        r = torch.randn(R, E, 1, generator=g, dtype=F64)
        absorbing = torch.rand(R, E, generator=g) < 0.15
        last = absorbing | (torch.rand(R, E, generator=g) < 0.1)
        run_mask = torch.rand(R, generator=g) < 0.8
        agent.store(transition(s, a, r, s_next, absorbing, last), mask)
        agent.fit(run_mask)
        for i, j in zip(*np.nonzero(mask.numpy())):  # the latest transition of each element
            held[i, j] = (int(s[i, j, 0]), int(a[i, j, 0]), r[i, j, 0].item(), int(s_next[i, j, 0]),
                          bool(absorbing[i, j]))
        fitted = np.array([[held[i, j] is not None and bool(run_mask[i]) for j in range(E)] for i in range(R)])
        q_old = q.copy()
        for i, j in zip(*np.nonzero(fitted)):
            si, ai, ri, sn, ab = held[i, j]
            held[i, j] = None
            a_star = int(np.argmax(q_old[i, sn]))
            delta = ri + gamma * (0.0 if ab else q_old[i, sn, a_star]) - q_old[i, si, ai]
            e[i, j, si, ai] = 1.0
            q[i] += alpha * delta * e[i, j]
            if not ab:
                if rule == "reference":
                    e[i, j] = e[i, j] * gamma * lam if ai == a_star else 0.0
                else:
                    pending[i, j] = True
        # elements whose episode ended restart from state 0 with cleared traces
        ended = (mask & last).numpy()
        s_new = torch.where(torch.from_numpy(ended).unsqueeze(-1), 0.0, torch.where(mask.unsqueeze(-1), s_next, s))
        agent.start_episode(s_new, torch.from_numpy(ended))
        e[ended] = 0.0
        pending[ended] = False
        a_new = agent.act(s_new)
        for i, j in zip(*np.nonzero(pending)):
            sn, an = int(s_new[i, j, 0]), int(a_new[i, j, 0])
            e[i, j] = e[i, j] * gamma * lam if q[i, sn, an] == q[i, sn].max() else 0.0
        pending[:] = False
        a = torch.where(mask.unsqueeze(-1), a_new, a)
        s = s_new
        np.testing.assert_allclose(agent.q.data.numpy(), q, rtol=1e-12, atol=1e-12, err_msg=f"cycle {k}")
        np.testing.assert_allclose(agent.traces.numpy(), e, rtol=1e-12, atol=1e-12, err_msg=f"cycle {k}")
    assert np.abs(q).sum() > 0 and fitted.any()


def test_q_lambda_epsilon_settable_and_frozen_runs() -> None:
    agent = QLambda(4, 2, 0.5, 0.9, runs=2, epsilon=0.3)
    agent.setup(1, 1, 1, RunRNG(seeds_for_runs(0, 2)))
    agent.epsilon = 0.05
    assert agent.policy.epsilon == 0.05
    obs = torch.zeros(2, 1, 1)
    action = torch.ones(2, 1, 1)
    both = torch.ones(2, 1, dtype=torch.bool)
    td = transition(obs, action, torch.ones(2, 1), obs + 1, torch.zeros(2, 1, dtype=torch.bool), both)
    agent.store(td, both)
    agent.fit(torch.tensor([False, True]))
    assert agent.q.data[0].abs().sum() == 0 and agent.q.data[1, 0, 1] == 0.5


# ---------------------------------------------------------------------------- memory, clear
def test_gpomdp_memory_is_per_step_not_per_episode() -> None:
    agent = GPOMDP(DiagonalGaussianPolicy(Identity(1), std_init=0.5), 1e-3, runs=2, gamma=0.99)
    drive(agent, PointMass(2, 3, 0, horizon=20), 60, per_fit=1000, seed=0, envs=3)  # never fits
    st = agent.state
    assert st["segments"].tolist() >= [60, 60]
    # per-step rows for the step indices reached (horizon 20), never per episode
    assert "seg_g" not in st and int(st["used"].max()) <= 20
    assert st["sums"].rows_in_use == int(st["used"].sum()) and st["sums"].capacity <= 64
    agent.clear()
    before = agent.policy.get_flat()
    agent.fit(torch.ones(2, dtype=torch.bool))
    assert torch.equal(agent.policy.get_flat(), before)


@pytest.mark.parametrize("name", ["pgpe", "rwr", "qlambda"])
def test_clear_drops_partial_data(name: str) -> None:
    agent = AGENTS[name](2)
    drive(agent, toy_env(name, 2, 0), 5, per_fit=1000, seed=0)  # never fits
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.clear()
    agent.fit(torch.ones(2, dtype=torch.bool))
    for k, v in agent.state_dict().items():
        assert torch.equal(v, before[k]), k
