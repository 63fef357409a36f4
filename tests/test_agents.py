"""Algorithms: updates vs brute force, batched runs == separate runs, learning on a toy task."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import scipy.optimize
import torch
from tensordict import TensorDict

from hcgl_torch.agents import (
    GPOMDP,
    PGPE,
    REPS,
    RWR,
    AdaptiveStep,
    DeterministicPolicy,
    DiagonalGaussianPolicy,
    Features,
    GaussianDiagonalDistribution,
    Identity,
    LearningRate,
    PolynomialBasis,
    QLambda,
)
from hcgl_torch.agents.base import Agent
from hcgl_torch.rng import RunRNG, seeds_for_runs

torch.set_num_threads(1)
F64 = torch.float64


def _transition(obs, action, reward, next_obs, absorbing, last) -> TensorDict:  # noqa: ANN001
    r, e = obs.shape[:2]
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            "reward": reward,
            "next_observation": next_obs,
            "absorbing": absorbing,
            "last": last,
        },
        batch_size=[r, e],
    )


# ---------------------------------------------------------------------------- toy tasks
class PointMass:
    """Batched 1-D point mass: ``s' = s + clip(a)``, ``r = -(s'^2 + 0.1 a^2)``; leaving
    ``|s| <= 3`` is absorbing with reward -10. Start uniform in [0.5, 1.5]; horizon 10."""

    obs_dim, action_dim = 1, 1

    def __init__(self, runs: int, envs: int, seed: int, horizon: int = 10) -> None:
        self.rng = RunRNG(seeds_for_runs(seed, runs), salt=777)
        self.runs, self.envs, self.horizon = runs, envs, horizon
        self.s = torch.zeros(runs, envs, dtype=F64)
        self.t = torch.zeros(runs, envs, dtype=torch.int64)

    def reset(self, mask: torch.Tensor) -> torch.Tensor:
        u = self.rng.uniform((self.runs, self.envs), RunRNG.active_from(mask, self.runs), dtype=F64)
        self.s = torch.where(mask, 0.5 + u, self.s)
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        return self.obs()

    def obs(self) -> torch.Tensor:
        return self.s.float().unsqueeze(-1)

    def step(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        a = action[..., 0].to(F64).clamp(-2.0, 2.0)
        s = self.s + a
        absorbing = s.abs() > 3.0
        r = torch.where(absorbing, torch.full_like(s, -10.0), -(s**2) - 0.1 * a**2)
        self.s, self.t = s, self.t + 1
        return self.obs(), r.float(), absorbing, absorbing | (self.t >= self.horizon)


class Chain:
    """Batched chain of ``n`` states: action 1 moves right, 0 left; reward -1 per step;
    reaching the last state is absorbing. Start in state 0; horizon 40."""

    obs_dim, action_dim = 1, 1

    def __init__(self, runs: int, envs: int, seed: int, n: int = 8, horizon: int = 40) -> None:
        self.runs, self.envs, self.n, self.horizon = runs, envs, n, horizon
        self.s = torch.zeros(runs, envs, dtype=torch.int64)
        self.t = torch.zeros(runs, envs, dtype=torch.int64)

    def reset(self, mask: torch.Tensor) -> torch.Tensor:
        self.s = torch.where(mask, torch.zeros_like(self.s), self.s)
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        return self.obs()

    def obs(self) -> torch.Tensor:
        return self.s.float().unsqueeze(-1)

    def step(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        move = torch.where(action[..., 0].round().long() == 1, 1, -1)
        self.s = (self.s + move).clamp(0, self.n - 1)
        self.t = self.t + 1
        absorbing = self.s == self.n - 1
        r = -torch.ones(self.runs, self.envs)
        return self.obs(), r, absorbing, absorbing | (self.t >= self.horizon)


def drive(
    agent: Agent, env: PointMass | Chain, episodes: int, per_fit: int | None, seed: int, envs: int = 2
) -> torch.Tensor:
    """Learning-block-like loop: each run collects ``episodes`` finished episodes (counted over
    its elements) and fits every ``per_fit`` of them (``None``: every step). Returns the
    undiscounted return of each finished episode ``[R, episodes]`` in finishing order."""
    R = agent.runs
    agent.setup(env.obs_dim, env.action_dim, envs, RunRNG(seeds_for_runs(seed, R), salt=1))
    obs = env.reset(torch.ones(R, envs, dtype=torch.bool))
    agent.start_episode(obs, torch.ones(R, envs, dtype=torch.bool))
    done = torch.zeros(R, dtype=torch.int64)
    since_fit = torch.zeros(R, dtype=torch.int64)
    ret = torch.zeros(R, envs)
    returns = torch.zeros(R, episodes)
    while bool((done < episodes).any()):
        active = (done < episodes).unsqueeze(1).expand(R, envs)
        action = agent.act(obs)
        next_obs, r, absorbing, last = env.step(action)
        agent.store(_transition(obs, action, r, next_obs, absorbing, last), active)
        ret = ret + r
        ended = last & active
        for run, e in ended.nonzero().tolist():  # bookkeeping of the test driver only
            if done[run] < episodes:
                returns[run, done[run]] = ret[run, e]
                done[run] += 1
        since_fit = since_fit + (ended.sum(1) if per_fit is not None else active[:, 0].long())
        fire = since_fit >= (per_fit or 1)
        if bool(fire.any()):
            agent.fit(fire & active[:, 0])
            since_fit = torch.where(fire, torch.zeros_like(since_fit), since_fit)
        ret = torch.where(ended, torch.zeros_like(ret), ret)
        obs = torch.where(ended.unsqueeze(-1), env.reset(ended), next_obs)
        agent.start_episode(obs, ended)
    return returns


def _linear_policy() -> DeterministicPolicy:
    return DeterministicPolicy(Features(PolynomialBasis(), Identity(1)))


def _dist(sigma: float = 0.5) -> GaussianDiagonalDistribution:
    return GaussianDiagonalDistribution(torch.zeros(2), torch.full((2,), sigma))


AGENTS: dict[str, Callable[[int], Agent]] = {
    "pgpe": lambda R: PGPE(_linear_policy(), _dist(), AdaptiveStep(0.05), runs=R, gamma=0.99),
    "reps": lambda R: REPS(_linear_policy(), _dist(), eps=0.5, runs=R, gamma=0.99),
    "rwr": lambda R: RWR(_linear_policy(), _dist(), beta=0.5, runs=R, gamma=0.99),
    "gpomdp": lambda R: GPOMDP(
        DiagonalGaussianPolicy(Identity(1), std_init=0.5), AdaptiveStep(2e-3), runs=R, gamma=0.99
    ),
    "gpomdp2018": lambda R: GPOMDP(
        DiagonalGaussianPolicy(Identity(1), std_init=0.5),
        AdaptiveStep(2e-3),
        runs=R,
        gamma=0.99,
        estimator="2018",
    ),
    "qlambda": lambda R: QLambda(8, 2, alpha=0.3, lambda_=0.9, runs=R, gamma=1.0, epsilon=0.1),
    "watkins": lambda R: QLambda(
        8, 2, alpha=0.3, lambda_=0.9, runs=R, gamma=1.0, epsilon=0.1, trace_rule="watkins"
    ),
}
PER_FIT = {
    "pgpe": 10,
    "reps": 10,
    "rwr": 10,
    "gpomdp": 10,
    "gpomdp2018": 10,
    "qlambda": None,
    "watkins": None,
}


def _env(name: str, runs: int, seed: int) -> PointMass | Chain:
    return Chain(runs, 2, seed) if name in ("qlambda", "watkins") else PointMass(runs, 2, seed)


# ---------------------------------------------------------------------------- batched == separate
@pytest.mark.parametrize("name", list(AGENTS))
def test_batched_runs_equal_separate_runs(name: str) -> None:
    seed, R, episodes = 11, 3, 15
    batched = AGENTS[name](R)
    ret_b = drive(batched, _env(name, R, seed), episodes, PER_FIT[name], seed)
    for r in range(R):
        single = AGENTS[name](1)
        ret_s = drive(single, _env(name, 1, seed + r), episodes, PER_FIT[name], seed + r)
        assert torch.equal(ret_s[0], ret_b[r])
        for (key, pb), (_, ps) in zip(batched.state_dict().items(), single.state_dict().items()):
            assert torch.equal(pb[r : r + 1], ps), key
    assert not torch.equal(ret_b[0], ret_b[1])  # the runs really differ


# ---------------------------------------------------------------------------- learning
@pytest.mark.parametrize("name", list(AGENTS))
def test_improves_on_toy_task(name: str) -> None:
    R, episodes = 4, 60 if name in ("qlambda", "watkins") else 100
    agent = AGENTS[name](R)
    returns = drive(agent, _env(name, R, 3), episodes, PER_FIT[name], 3)
    first, last = returns[:, :10].mean(1), returns[:, -20:].mean(1)  # per run; first: before any fit
    if name in ("qlambda", "watkins"):
        assert torch.all(returns[:, :5].mean(1) < -12) and torch.all(last > -8), (first, last)  # optimum: -7
    else:
        assert first.mean() < -8 and torch.all(last > first + 4), (first, last)  # w = 0 gives about -10


# ---------------------------------------------------------------------------- scripted data
def _script(R: int, E: int, cycles: int, seed: int) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    steps = []
    for _ in range(cycles):
        mask = torch.rand(R, E, generator=g) < 0.8
        steps.append(
            {
                "obs": torch.randn(R, E, 2, generator=g, dtype=F64),
                "action": torch.randn(R, E, 1, generator=g, dtype=F64),
                "reward": torch.randn(R, E, generator=g, dtype=F64),
                "last": mask & (torch.rand(R, E, generator=g) < 0.25),
                "mask": mask,
            }
        )
    return steps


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

    for k, step in enumerate(_script(R, E, 40, seed=4)):
        g = policy.grad_log_prob(step["obs"], step["action"])
        td = _transition(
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
        agent.store(_transition(s, a, r, s + a, torch.zeros_like(last), last), on)
        s = s + a
    est = agent.gradient().to(F64)  # [R, 2]: one independent estimate per run
    mean, se = est.mean(0), est.std(0) / math.sqrt(R)
    assert torch.all((mean - true_grad).abs() < 4 * se + 0.02 * true_grad.abs()), (mean, se, true_grad)
    assert torch.allclose(mean, true_grad, rtol=0.1)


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

    for k, step in enumerate(_script(R, E, 60, seed)):
        obs = step["obs"][..., :1].float()
        action = agent.act(obs)
        td = _transition(obs, action, step["reward"].float(), obs, step["last"], step["last"])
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
        agent = PGPE(_linear_policy(), dist, AdaptiveStep(0.1), runs=R, gamma=0.9, fit_partial=fit_partial)
    elif name == "reps":
        agent = REPS(_linear_policy(), dist, eps=0.3, runs=R, gamma=0.9, fit_partial=fit_partial)
    else:
        agent = RWR(_linear_policy(), dist, beta=0.8, runs=R, gamma=0.9, fit_partial=fit_partial)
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
        _linear_policy(), GaussianDiagonalDistribution(torch.tensor([1.0, -2.0]), torch.ones(2)), beta=1.0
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
        td = _transition(f(s), f(a), f(r), f(s_next), torch.tensor([[absorbing]]), torch.tensor([[last]]))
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
        agent.store(_transition(s, a, r, s_next, absorbing, last), mask)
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
    td = _transition(obs, action, torch.ones(2, 1), obs + 1, torch.zeros(2, 1, dtype=torch.bool), both)
    agent.store(td, both)
    agent.fit(torch.tensor([False, True]))
    assert agent.q.data[0].abs().sum() == 0 and agent.q.data[1, 0, 1] == 0.5


# ---------------------------------------------------------------------------- memory, clear
def test_gpomdp_memory_is_per_step_not_per_episode() -> None:
    agent = GPOMDP(DiagonalGaussianPolicy(Identity(1), std_init=0.5), 1e-3, runs=2, gamma=0.99)
    drive(agent, PointMass(2, 3, 0, horizon=20), 60, per_fit=1000, seed=0, envs=3)  # never fits
    assert agent._segments.tolist() >= [60, 60]
    assert agent._a.shape == (2, 32, 2) and agent._seg_g.shape[1] == 0  # T_max capacity only
    agent.clear()
    before = agent.policy.get_flat()
    agent.fit(torch.ones(2, dtype=torch.bool))
    assert torch.equal(agent.policy.get_flat(), before)


@pytest.mark.parametrize("name", ["pgpe", "rwr", "qlambda"])
def test_clear_drops_partial_data(name: str) -> None:
    agent = AGENTS[name](2)
    drive(agent, _env(name, 2, 0), 5, per_fit=1000, seed=0)  # never fits
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.clear()
    agent.fit(torch.ones(2, dtype=torch.bool))
    for k, v in agent.state_dict().items():
        assert torch.equal(v, before[k]), k
