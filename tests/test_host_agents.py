"""Agents that run on the host (not in the one agent form) on the Runner's compiled path:
called between the compiled parts of the cycle with the Runner's masks and random streams,
so the numbers are those of ``compile=None``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from envs import ShipSteering
from hcgl_torch.agents import REINFORCE
from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.policies import DiagonalGaussianPolicy
from hcgl_torch.blocks import LearningBlock
from hcgl_torch.graph import ControlGraph
from hcgl_torch.runner import Runner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import ship_steering_small as small  # noqa: E402


class HostREINFORCE(Agent):
    """A user's agent that is not in the one agent form (here REINFORCE behind plain
    delegation): the compiled path calls it on the host."""

    def __init__(self, runs: int) -> None:
        super().__init__(runs)
        self.inner = REINFORCE(DiagonalGaussianPolicy(small.ship_tiles(), std_init=0.5), 1e-2, runs=runs)
        self.transition_keys = self.inner.transition_keys

    def adopt_dtype(self, dtype: torch.dtype) -> None:
        self.inner.adopt_dtype(dtype)
        self.dtype = dtype

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng) -> None:  # noqa: ANN001
        super().setup(obs_dim, action_dim, envs, rng)
        self.inner.setup(obs_dim, action_dim, envs, rng)

    def start_episode(self, obs, mask) -> None:  # noqa: ANN001
        self.inner.start_episode(obs, mask)

    def act(self, obs, mask=None):  # noqa: ANN001, ANN201
        return self.inner.act(obs, mask)

    def store(self, transition, mask) -> None:  # noqa: ANN001
        self.inner.store(transition, mask)

    def fit(self, run_mask):  # noqa: ANN001, ANN201
        return self.inner.fit(run_mask)

    def clear(self, runs=None) -> None:  # noqa: ANN001
        self.inner.clear(runs)


def flat_reinforce(compile: str | None, R: int = 2, E: int = 3) -> Runner:
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    agent = HostREINFORCE(R)
    graph = ControlGraph([LearningBlock("flat", agent, ["observation"], "action", "reward", episodes_per_fit=4)],
                         env=env)
    return Runner(env, graph, seed=4, compile=compile)


def test_a_host_agent_on_the_masked_cycle_gives_the_event_driven_numbers():
    """A host-side agent on compile="eager": the same episodes, cycles, fits, random
    counters and learned weights as compile=None."""
    ref, host = flat_reinforce(None), flat_reinforce("eager")
    a = [ref.learn(12), ref.evaluate(3, log=False)]
    b = [host.learn(12), host.evaluate(3, log=False)]
    for sa, sb in zip(a, b):
        assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
        torch.testing.assert_close(sa.J, sb.J, rtol=1e-6, atol=1e-6)
    assert ref.total_cycles == host.total_cycles
    x, y = ref.graph.block("flat"), host.graph.block("flat")
    assert torch.equal(x.n_fits, y.n_fits) and x.n_fits.min() >= 2
    assert torch.equal(x._rng.counter, y._rng.counter)
    wx, wy = x.agent.inner.policy.weights, y.agent.inner.policy.weights
    torch.testing.assert_close(wx, wy, rtol=1e-5, atol=1e-7)
    assert not torch.equal(wx, torch.zeros_like(wx))  # it learned


def test_a_deep_low_level_under_a_compiled_high_level_runs_the_same():
    """Ship small with GPOMDP high and the batched TorchRL SAC low (a host agent): the masked
    cycle with SAC called on the host gives compile=None's returns, cycles and SAC losses."""
    def build(compile: str | None) -> Runner:
        env = ShipSteering(small=True, batch_size=[2, 2], seed=0)
        args = small.make_parser().parse_args(["--low-agent", "torchrl-sac"])
        graph = small.hierarchical_graph(env, 2, args, high_episodes_per_fit=4)
        return Runner(env, graph, seed=5, compile=compile)

    ref, host = build(None), build("eager")
    for runner in (ref, host):
        runner.graph.block("low").agent.learning_starts = 8  # some gradient steps in a short test
    a, b = ref.learn(4), host.learn(4)
    assert torch.equal(a.episodes, b.episodes) and ref.total_cycles == host.total_cycles
    torch.testing.assert_close(a.J, b.J, rtol=1e-5, atol=1e-5)
    la, lb = ref.graph.block("low").pop_fit_log(), host.graph.block("low").pop_fit_log()
    assert la and la.keys() == lb.keys()
    for k in la:
        assert la[k] == pytest.approx(lb[k], rel=1e-4, abs=1e-6), k


def test_aot_refuses_a_host_agent_naming_the_block():
    with pytest.raises(NotImplementedError, match="block\\(s\\) 'flat' run their agent on the host"):
        flat_reinforce("aot")
