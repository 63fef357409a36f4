"""The compiled graph pass (``ControlGraph(compile_pass=True)``) and the compile fallback."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch._dynamo.utils import counters

from hcgl_torch import (
    PID,
    ControlGraph,
    FunctionBlock,
    GraphError,
    LearningBlock,
    RewardAccumulator,
    Runner,
    SampleHold,
)
from hcgl_torch.agents import PGPE, DeterministicPolicy, GaussianDiagonalDistribution, PolynomialBasis
from hcgl_torch.compiling import maybe_compile
from hcgl_torch.testing import CounterEnv


def control_graph(env: CounterEnv, compile_pass: bool) -> ControlGraph:
    """Six sync-free blocks: an alarm every 3 steps latches an origin, a PID tracks it."""
    return ControlGraph([
        FunctionBlock(lambda o: torch.remainder(o[..., :1], 3) == 0, ["observation"], [("tick", "alarm")],
                      name="tick"),
        RewardAccumulator("acc", "reward", reset_keys=[("tick", "alarm")], gamma=0.9),
        SampleHold("hold", ["observation"], ["origin"], alarm_keys=[("tick", "alarm")]),
        FunctionBlock(lambda o, h: o - h + 0.5, ["observation", "origin"], ["err"], name="err"),
        PID("pid", "err", "u", kp=0.7, ki=0.2, kd=0.1),
        FunctionBlock(lambda u, a: (0.1 * u + 0.01 * a)[..., :1], ["u", "acc"], ["action"], name="out"),
    ], env=env, compile_pass=compile_pass)


def test_compiled_pass_equals_eager_through_partial_resets():
    """Episodes of 2-7 steps on [2, 3] elements, ending on different cycles (partial resets
    with reset passes, idle elements at the end): every block output of every cycle as in
    eager mode, and the same returns."""
    logs, returns = [], []
    graphs = counters["stats"]["unique_graphs"]
    for compile_pass in (False, True):
        env = CounterEnv((2, 3), horizon=7, terminate_at=torch.tensor([[2, 3, 0], [4, 0, 5]]))
        runner = Runner(env, control_graph(env, compile_pass), seed=3)
        seen: list[torch.Tensor] = []

        def record(td, seen=seen):  # noqa: ANN001, ANN202
            keys = ("acc", "origin", "err", "u", "action")
            seen.append(torch.cat([td[k].reshape(2, 3, -1).float() for k in keys], -1))

        with warnings.catch_warnings():
            # no fallback to eager: the pass compiled
            warnings.filterwarnings("error", message=".*running eagerly", category=RuntimeWarning)
            returns.append(runner.evaluate(8, callback=record).J)
        logs.append(torch.stack(seen))
    assert counters["stats"]["unique_graphs"] > graphs  # the compiled run traced its passes
    assert logs[0].shape[0] > 10
    torch.testing.assert_close(logs[1], logs[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(returns[1], returns[0], rtol=1e-6, atol=1e-6)


def test_compiled_graph_as_a_torchrl_policy():
    """``env.rollout(policy=graph)``: the state travels in the tensordict; same actions."""
    actions = []
    for compile_pass in (False, True):
        env = CounterEnv((2, 3), horizon=7)
        graph = control_graph(env, compile_pass)
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=".*running eagerly", category=RuntimeWarning)
            actions.append(env.rollout(12, policy=graph, break_when_any_done=False)["action"])
    assert actions[0].abs().sum() > 0
    torch.testing.assert_close(actions[1], actions[0], rtol=1e-6, atol=1e-6)


def test_compile_pass_refuses_blocks_that_sync():
    env = CounterEnv((1, 2), horizon=5)
    policy = DeterministicPolicy(PolynomialBasis())
    agent = PGPE(policy, GaussianDiagonalDistribution(mu=torch.zeros(policy.n_params), sigma=0.1), 0.1)
    low = LearningBlock("low", agent, in_keys=["observation"], out_key="action", reward_key="reward",
                        episodes_per_fit=2)
    with pytest.raises(GraphError, match=r"'low' \(LearningBlock\)"):
        ControlGraph([low], env=env, compile_pass=True)


def test_compile_falls_back_to_eager_with_a_warning(monkeypatch):
    def no_compiler(fn, **kwargs):  # what a machine without a C++ compiler does on the first call
        def fail(*args):
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")
        return fail

    monkeypatch.setattr(torch, "compile", no_compiler)
    f = maybe_compile(lambda x: x * 3, True)
    with pytest.warns(RuntimeWarning, match="running eagerly"):
        assert f(torch.ones(2)).tolist() == [3.0, 3.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # later calls stay eager, silently
        assert f(torch.full((2,), 2.0)).tolist() == [6.0, 6.0]


def test_compile_keeps_the_toolkits_own_errors(monkeypatch):
    def raises_graph_error(fn, **kwargs):
        def call(*args):
            raise GraphError("block 'x' could not read key(s) ['y']")
        return call

    monkeypatch.setattr(torch, "compile", raises_graph_error)
    f = maybe_compile(lambda x: x, True, reraise=(GraphError,))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning: the error is the block's, not the compiler's
        with pytest.raises(GraphError, match="could not read"):
            f(torch.ones(1))
