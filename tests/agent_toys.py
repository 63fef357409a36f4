"""Toy tasks and drivers shared by the agent tests: batched point mass and chain envs, a
learning-block-like loop, the agents under test and scripted transition data."""

from __future__ import annotations

from collections.abc import Callable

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
    PolynomialBasis,
    QLambda,
)
from hcgl_torch.agents.base import Agent
from hcgl_torch.rng import RunRNG, seeds_for_runs

F64 = torch.float64


def transition(obs, action, reward, next_obs, absorbing, last) -> TensorDict:  # noqa: ANN001
    """The transition an agent's ``store`` takes, batch ``[R, E]`` from ``obs``."""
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
        agent.store(transition(obs, action, r, next_obs, absorbing, last), active)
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


def linear_policy() -> DeterministicPolicy:
    """The black-box agents' policy: linear in ``[1, s]`` (two parameters)."""
    return DeterministicPolicy(Features(PolynomialBasis(), Identity(1)))


def gaussian(sigma: float = 0.5) -> GaussianDiagonalDistribution:
    """The black-box agents' search distribution over the two policy parameters."""
    return GaussianDiagonalDistribution(torch.zeros(2), torch.full((2,), sigma))


AGENTS: dict[str, Callable[[int], Agent]] = {
    "pgpe": lambda R: PGPE(linear_policy(), gaussian(), AdaptiveStep(0.05), runs=R, gamma=0.99),
    "reps": lambda R: REPS(linear_policy(), gaussian(), eps=0.5, runs=R, gamma=0.99),
    "rwr": lambda R: RWR(linear_policy(), gaussian(), beta=0.5, runs=R, gamma=0.99),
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


def toy_env(name: str, runs: int, seed: int) -> PointMass | Chain:
    """The toy task of agent ``name`` (Q(lambda) on the chain, the rest on the point mass), E = 2."""
    return Chain(runs, 2, seed) if name in ("qlambda", "watkins") else PointMass(runs, 2, seed)


# ---------------------------------------------------------------------------- scripted data
def script(R: int, E: int, cycles: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """Random per-cycle data (obs, action, reward, last, store mask) for ``cycles`` cycles."""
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
