"""Every malformed graph or bad value raises a GraphError naming the block and key."""

from __future__ import annotations

import pytest
import torch

from hcgl_torch import ControlGraph, FunctionBlock, GraphError, LearningBlock, Runner, Selector
from hcgl_torch.testing import CounterEnv, RecordingAgent


def ident(name, src, dst, **kw):
    return FunctionBlock(lambda x: x, [src], [dst], name=name, **kw)


def test_cycle_is_rejected_with_blocks_and_keys():
    with pytest.raises(GraphError, match=r"algebraic loop.*'a' reads \['y'\] from 'b'.*'b' reads \['x'\] from 'a'"):
        ControlGraph([ident("a", "y", "x"), ident("b", "x", "y"), ident("act", "x", "action")])


def test_loop_through_last_action_is_allowed():
    env = CounterEnv((1,))
    g = ControlGraph([FunctionBlock(lambda a: a + 1, ["last_action"], ["action"], name="inc")], env=env)
    out = env.rollout(3, policy=g)
    assert out["action"][0, :, 0].tolist() == [1, 2, 3]


def test_loop_through_alarm_edge_is_allowed():
    lo = RecordingAgent()
    ControlGraph([
        LearningBlock("high", RecordingAgent(), ["observation"], "sp", "reward", alarm_keys=[("low", "alarm")],
                      episodes_per_fit=1),
        LearningBlock("low", lo, ["sp"], "action", "reward", episodes_per_fit=1),
    ])


def test_missing_key_names_block_and_key():
    with pytest.raises(GraphError, match=r"block 'b' reads key 'nothing'"):
        ControlGraph([ident("b", "nothing", "action")])


def test_two_writers_of_one_key():
    with pytest.raises(GraphError, match=r"blocks 'a' and 'b' both write key 'action'"):
        ControlGraph([ident("a", "observation", "action"), ident("b", "observation", "action")])


def test_nested_overlap_counts_as_same_key():
    with pytest.raises(GraphError, match=r"both write key 'err.heading'"):
        ControlGraph([ident("a", "observation", "err"), ident("b", "observation", ("err", "heading")),
                      ident("c", "observation", "action")])


def test_no_action_writer():
    with pytest.raises(GraphError, match=r"no block writes the action key 'action'"):
        ControlGraph([ident("a", "observation", "x")])


def test_duplicate_block_name():
    with pytest.raises(GraphError, match=r"two blocks are named 'a'"):
        ControlGraph([ident("a", "observation", "x"), ident("a", "x", "action")])


def test_unknown_alarm_key():
    with pytest.raises(GraphError, match=r"block 'a' has alarm key 'ghost.alarm'"):
        ControlGraph([ident("a", "observation", "action", alarm_keys=[("ghost", "alarm")])])


def test_writing_an_env_key_is_rejected():
    with pytest.raises(GraphError, match=r"block 'a' writes 'reward', an environment key"):
        ControlGraph([ident("a", "observation", "reward"), ident("b", "observation", "action")])


def test_action_shape_mismatch_from_env_spec():
    env = CounterEnv((2,), action_dim=1)
    g = ControlGraph([FunctionBlock(lambda o: torch.cat([o, o], -1), ["observation"], ["action"], name="two")],
                     env=env)
    with pytest.raises(GraphError, match=r"block 'two' writes 'action' with per-element shape \(2,\).*\(1,\)"):
        env.rollout(2, policy=g)


def test_action_dtype_mismatch_from_env_spec():
    env = CounterEnv((2,))
    g = ControlGraph([FunctionBlock(lambda o: o.double(), ["observation"], ["action"], name="dbl")], env=env)
    with pytest.raises(GraphError, match=r"block 'dbl' writes 'action' as torch.float64"):
        env.rollout(2, policy=g)


def test_nan_action_is_caught():
    env = CounterEnv((2,))
    g = ControlGraph([FunctionBlock(lambda o: o / 0 * 0, ["observation"], ["action"], name="nan")], env=env)
    with pytest.raises(GraphError, match=r"block 'nan' wrote a non-finite"):
        env.rollout(2, policy=g)


def test_selector_index_out_of_range():
    env = CounterEnv((1, 2), horizon=5)
    g = ControlGraph([
        FunctionBlock(lambda o: (o[..., 0] * 0 + 2).long(), ["observation"], ["idx"], name="index"),
        Selector("mux", "idx", [[ident("c0", "observation", "y0")], [ident("c1", "observation", "y1")]],
                 out_key="action"),
    ], env=env)
    with pytest.raises(GraphError, match=r"selector 'mux': index key 'idx' has value\(s\) \[2\] outside \[0, 2\)"):
        Runner(env, g).evaluate(1)


def test_block_returning_wrong_batch_shape():
    env = CounterEnv((1, 2))
    g = ControlGraph([FunctionBlock(lambda o: o[0], ["observation"], ["action"], name="bad")], env=env)
    with pytest.raises(GraphError, match=r"block 'bad' wrote 'action' with shape"):
        Runner(env, g).evaluate(1)


def test_learning_block_needs_one_fit_trigger():
    with pytest.raises(GraphError, match=r"block 'l': give exactly one of"):
        LearningBlock("l", RecordingAgent(), ["observation"], "action", "reward")


def test_agent_runs_must_match_the_batch_run_dim():
    env = CounterEnv((4, 1))
    g = ControlGraph([LearningBlock("l", RecordingAgent(runs=2), ["observation"], "action", "reward",
                                    episodes_per_fit=1)], env=env)
    with pytest.raises(GraphError, match=r"block 'l': its agent holds R=2 runs, but the batch \(4, 1\) has 4"):
        Runner(env, g).evaluate(1)


def test_function_of_the_wrong_arity_names_its_block():
    with pytest.raises(GraphError, match=r"block 'f2' passes its 2 in_keys \['a', 'b'\] to <lambda>\(x\)"):
        FunctionBlock(lambda x: x, ["a", "b"], ["c"], name="f2")
    with pytest.raises(GraphError, match=r"block 'lin' passes its 2 in_keys"):  # a module: its forward's arity
        FunctionBlock(torch.nn.Linear(2, 2), ["a", "b"], ["c"], name="lin")
    FunctionBlock(lambda *xs: xs[0], ["a", "b", "c"], ["d"], name="any")  # these take them
    FunctionBlock(lambda a, b, scale=1.0: a * scale, ["a", "b"], ["d"], name="default")
