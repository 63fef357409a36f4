"""Every paper graph runs in its environment's dtype, float32 or float64, on the Runner and on
the masked engine (eagerly: the compiled cycle traces the same code); mixed dtypes are
refused when the graph is built, naming the block."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

from envs import SegwayLinearMotion, ShipSteering
from hcgl_torch import ControlGraph, LearningBlock
from hcgl_torch.agents import GPOMDP, PGPE, AdaptiveStep, DiagonalGaussianPolicy, GaussianDiagonalDistribution
from hcgl_torch.agents.policies import DeterministicPolicy
from hcgl_torch.blocks import GraphError
from hcgl_torch.runner import Runner

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

import segway  # noqa: E402
import ship_steering_big as big  # noqa: E402
import ship_steering_small as small  # noqa: E402

R, E = 2, 2
HORIZON = 80  # env steps per episode: a tiny budget


def short(env):  # noqa: ANN001, ANN201
    """The env with a horizon of :data:`HORIZON` (built before the graph, which reads it)."""
    env.horizon = HORIZON
    env._horizon_t = torch.tensor(HORIZON)
    return env


def _small(setting: str, dtype: torch.dtype) -> tuple:
    env = short(ShipSteering(small=True, batch_size=[R, E], dtype=dtype))
    args = small.make_parser().parse_args(["--setting", setting])
    build = small.hierarchical_graph if setting == "H_GPOMDP_PGPE" else small.flat_graph
    return env, build(env, R, args)


def _big(setting: str, dtype: torch.dtype) -> tuple:
    env = short(ShipSteering(small=False, batch_size=[R, E], dtype=dtype))
    args = big.make_parser().parse_args(["--setting", setting])
    build = big.hierarchical_graph if setting == "H_GPOMDP_PGPE" else big.ghavamzadeh_graph
    return env, build(env, R, args)


def _segway(setting: str, dtype: torch.dtype) -> tuple:
    env = short(SegwayLinearMotion(batch_size=[R, E], dtype=dtype))
    build = segway.hierarchical_graph if setting.startswith("H_") else segway.flat_graph
    return env, build(env, R, setting)


# (maker, setting, runs on the masked engine): every graph of the paper
GRAPHS = {
    "small_H": (_small, "H_GPOMDP_PGPE", True), "small_GPOMDP": (_small, "GPOMDP", True),
    "small_PGPE": (_small, "PGPE", True), "small_REPS": (_small, "REPS", True), "small_RWR": (_small, "RWR", True),
    "big_H": (_big, "H_GPOMDP_PGPE", True), "big_ghavamzadeh": (_big, "ghavamzadeh", True),
    "segway_H_RWR_RWR": (_segway, "H_RWR_RWR", True), "segway_H_REPS_RWR": (_segway, "H_REPS_RWR", True),
    "segway_REPS": (_segway, "REPS", True), "segway_RWR": (_segway, "RWR", True),
}


def floats(obj, seen: set | None = None, depth: int = 0) -> list[Tensor]:
    """The floating tensors an object holds: its parameters, buffers and tensor attributes,
    and those of the containers and helper objects among its attributes (two levels)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 3:
        return []
    seen.add(id(obj))
    if isinstance(obj, Tensor):
        return [obj] if obj.is_floating_point() else []
    if isinstance(obj, dict):
        return [t for v in obj.values() for t in floats(v, seen, depth + 1)]
    if isinstance(obj, (list, tuple)):
        return [t for v in obj for t in floats(v, seen, depth + 1)]
    out = []
    if isinstance(obj, nn.Module):
        out += [t for t in [*obj.parameters(), *obj.buffers()] if t.is_floating_point()]
    if hasattr(obj, "__dict__") and type(obj).__module__.startswith("hcgl_torch"):
        out += [t for v in vars(obj).values() for t in floats(v, seen, depth + 1)]
    return out


def dtypes_in(runner: Runner, states: list) -> set[torch.dtype]:
    """The float dtypes of every agent's tensors and of the graph / engine states seen."""
    agents = [b.agent for b in runner.graph.learning_blocks]
    return {t.dtype for t in floats(agents) + floats(states)}


def play(runner: Runner) -> list:
    """A few learning episodes with fits in between, then an evaluation; returns the states
    the masked engine's cycles saw (the Runner's graph state for the Runner)."""
    states = []
    if runner.compile is not None:
        cycle = runner._cycle_fn

        def spy(S: dict):  # noqa: ANN202
            if len(states) < 3:
                states.append({k: S[k] for k in ("graph", "env", "action")})
            return cycle(S)

        runner._cycle_fn = spy
    for b in runner.graph.learning_blocks:  # several fits within a short test
        if b.episodes_per_fit is not None:
            b.episodes_per_fit = min(b.episodes_per_fit, 2)
    runner.learn(4)
    ev = runner.evaluate(2, log=False)
    if not states:
        states.append(runner.state)
    assert torch.isfinite(ev.J).all() and (ev.episodes == 2).all()
    return states


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("name", list(GRAPHS))
def test_paper_graphs_run_in_the_env_dtype(name, dtype):
    make, setting, masked = GRAPHS[name]
    for compile in (None, "eager") if masked else (None,):
        torch.manual_seed(0)
        env, graph = make(setting, dtype)
        runner = Runner(env, graph, seed=3, compile=compile)
        states = play(runner)
        assert any(int(b.n_fits.sum()) > 0 for b in graph.learning_blocks)
        for b in graph.learning_blocks:
            assert b.agent.dtype == dtype
            assert all(p.dtype == dtype for p in b.agent.parameters()), (name, b.name)
        found = dtypes_in(runner, states)
        # float64 throughout; in float32 the float64 tensors are the returns and J sums
        assert found == {torch.float64} if dtype == torch.float64 else dtype in found, (name, compile, found)
        assert env.state.dtype == dtype


def test_float64_keeps_the_init_values_exactly():
    """Init values given as Python floats are not rounded through float32 on the way."""
    env, graph = _small("PGPE", torch.float64)
    dist = graph.block("pgpe").agent.distribution
    assert dist.sigma.dtype == torch.float64 and bool((dist.sigma == 0.4).all())
    env, graph = _small("H_GPOMDP_PGPE", torch.float32)
    low = graph.block("low").agent.distribution
    assert low.sigma.dtype == torch.float32 and float(low.sigma[0, 0]) == float(torch.tensor(1e-3))


def test_float64_start_is_in_the_originals_tile():
    """The small ship starts at theta = pi/2, on the boundary of heading tiles 5 and 6 of the
    5x5x8 tiling: in float64 (the original's dtype) the floor puts it in tile 6 (feature
    150); float32's start, pi/2 rounded down, is in tile 5 (feature 125)."""
    tiles = small.ship_tiles()
    for dtype, feature in ((torch.float64, 150), (torch.float32, 125)):
        env = ShipSteering(small=True, batch_size=[1], dtype=dtype)
        obs = env.reset()["observation"]
        assert float(obs[0, 2]) == (math.pi / 2 if dtype == torch.float64 else float(torch.tensor(math.pi / 2)
                                                                                         .nextafter(torch.tensor(0.0))))
        phi = tiles(obs)
        assert phi.dtype == dtype and int(phi.argmax()) == feature and float(phi.sum()) == 1.0


def test_mixed_dtypes_are_refused_when_the_graph_is_built():
    env = ShipSteering(small=True, batch_size=[R, E], dtype=torch.float64)
    agent = GPOMDP(DiagonalGaussianPolicy(small.ship_tiles(), std_init=0.1), AdaptiveStep(1e-5), runs=R,
                   gamma=0.99, dtype=torch.float32)
    block = LearningBlock("flat", agent, in_keys=["observation"], out_key="action", reward_key="reward",
                          episodes_per_fit=2)
    with pytest.raises(GraphError, match=r"block 'flat': GPOMDP was built with dtype=torch.float32, the "
                                         r"environment runs in torch.float64"):
        ControlGraph([block], env=env)
    # an agent given the env's dtype explicitly is fine; one already set up cannot change
    policy = DeterministicPolicy(small.ship_tiles())
    ok = PGPE(policy, GaussianDiagonalDistribution(torch.zeros(policy.n_params), 0.4), AdaptiveStep(1.5), runs=R,
              gamma=0.99, dtype=torch.float64)
    block = LearningBlock("flat", ok, in_keys=["observation"], out_key="action", reward_key="reward",
                          episodes_per_fit=2)
    graph = ControlGraph([block], env=env)
    Runner(env, graph).learn(1)
    with pytest.raises(GraphError, match="block 'flat': PGPE was built with dtype=torch.float64"):
        ControlGraph([block], env=ShipSteering(small=True, batch_size=[R, E]))


def test_a_graph_without_env_takes_the_dtype_of_the_first_observation():
    env = SegwayLinearMotion(batch_size=[R, E], dtype=torch.float64)
    agent = segway.RWR(segway.FunctionPolicy(segway.flat_policy, n_params=4),
                       GaussianDiagonalDistribution(mu=[0.0] * 4, sigma=2.0), beta=2e-3, runs=R, gamma=0.99)
    block = LearningBlock("rwr", agent, in_keys=["observation"], out_key="action", reward_key="reward",
                          horizon=env.horizon, episodes_per_fit=2)
    graph = ControlGraph([block])  # no env: the first pass decides
    assert agent.dtype == torch.float32
    assert Runner(env, graph).learn(2).J.shape == (R,)
    assert agent.dtype == torch.float64 and agent.distribution.mu.dtype == torch.float64
