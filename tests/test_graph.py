"""Exact semantics of the control graph on tiny hand-checkable graphs (CounterEnv)."""

from __future__ import annotations

import pytest
import torch

from hcgl_torch import (
    ControlGraph,
    FunctionBlock,
    LearningBlock,
    RewardAccumulator,
    Runner,
    SampleHold,
)
from hcgl_torch.testing import CounterEnv, RecordingAgent


def two_level(env, low_horizon=3, runs=1, low_fit=2, high_fit=1, acc_gamma=1.0, mode="episode"):
    """High sets a setpoint when the low level's sub-episode ended; the low level's action
    (= number of its sub-episodes started) is the env reward, so rewards tell options apart."""
    lo = RecordingAgent(runs=runs, scale=0.0)
    hi = RecordingAgent(runs=runs, scale=1.0)
    graph = ControlGraph([
        RewardAccumulator("acc", in_key="reward", reset_keys=[("low", "alarm")], gamma=acc_gamma, mode=mode),
        LearningBlock("high", hi, in_keys=["observation"], out_key="setpoint", reward_key="acc",
                      alarm_keys=[("low", "alarm")], horizon=100, episodes_per_fit=high_fit),
        LearningBlock("low", lo, in_keys=["setpoint"], out_key="action", reward_key="reward",
                      horizon=low_horizon, episodes_per_fit=low_fit),
    ], env=env)
    return graph, hi, lo


def td_cycle(env, graph, td):
    """One control cycle through the tensordict API: env step, then a graph pass."""
    nxt = env.step(td).get("next")
    nxt.set("hcgl", td.get("hcgl"))
    done = nxt["done"].reshape(nxt.batch_size)
    return graph.step(nxt, first=torch.zeros_like(done), last=done, live=torch.ones_like(done))


def stored(agent, key):
    return [tr[key][m].tolist() for tr, m in agent.stores if m.any()]


def test_topological_order_follows_data_and_reward_edges():
    env = CounterEnv((1, 1))
    graph, _, _ = two_level(env)
    assert [b.name for b in graph.blocks] == ["acc", "high", "low"]


def test_two_level_timeline_option_lasts_low_horizon_plus_one():
    env = CounterEnv((1, 1), horizon=10)
    graph, hi, lo = two_level(env, low_horizon=3)
    log = []
    Runner(env, graph).learn(1, callback=lambda td: log.append(
        (td["observation"].item(), td["action"].item(), td["low", "alarm"].item(), td["setpoint"].item())))
    # cycles 1..10: low actions = index of its sub-episode; alarm at 3 and 7; the high level
    # re-decides on the cycle after each alarm: setpoint = t + 1 (its one start) at t=4, 8
    assert [a for _, a, _, _ in log] == [1, 1, 1, 2, 2, 2, 2, 3, 3, 3]
    assert [al for _, _, al, _ in log] == [False, False, True, False, False, False, True, False, False, False]
    assert [s for _, _, _, s in log] == [1, 1, 1, 5, 5, 5, 5, 9, 9, 9]
    # high transitions: one per option, reward = accumulated env reward over the option
    assert stored(hi, "observation") == [[[0.0]], [[4.0]], [[8.0]]]
    assert stored(hi, "reward") == [[4.0], [8.0], [6.0]]   # options of 4, 4 and 2 steps
    assert stored(hi, "last") == [[False], [False], [True]]
    assert stored(hi, "duration") == [[4], [4], [2]]   # env steps each option's action was held
    # low: 3 transitions per full option (horizon 3), the env end cuts the third at 2
    assert sum(int(m.sum()) for _, m in lo.stores) == 8
    assert stored(lo, "last") == [[False], [False], [True], [False], [False], [True], [False], [True]]
    assert len(lo.fits) == 1  # 2 sub-episodes per fit, 3 ended, then the call ends


def test_hold_per_element_with_different_alarm_times():
    env = CounterEnv((1, 2), horizon=9)
    period = torch.tensor([[2.0], [3.0]])
    lo = RecordingAgent(scale=0.0)
    hi = RecordingAgent(scale=1.0)
    graph = ControlGraph([
        FunctionBlock(lambda o: o * 0 + period, ["observation"], ["period"], name="period"),
        LearningBlock("high", hi, ["observation"], "setpoint", "reward", alarm_keys=[("low", "alarm")],
                      episodes_per_fit=100),
        LearningBlock("low", lo, ["observation", "period", "setpoint"], "action", "reward",
                      termination=lambda o: torch.remainder(o[..., 0], o[..., 1]) == 0, episodes_per_fit=100),
    ], env=env)
    sp = []
    Runner(env, graph).learn(2, callback=lambda td: sp.append(td["setpoint"][0, :, 0].tolist()))  # one per element
    # setpoint = t + 1 at each high decision. Period 2: alarms at t=2,4,6,8 (a sub-episode
    # restarts the cycle after its alarm) -> decisions at t=3,5,7; period 3: alarms at
    # t=3,6 -> decisions at t=4,7. At t=9 the episode ends: no new action (hold).
    e0 = [s[0] for s in sp]
    e1 = [s[1] for s in sp]
    assert e0 == [1, 1, 4, 4, 6, 6, 8, 8, 8]
    assert e1 == [1, 1, 1, 5, 5, 5, 8, 8, 8]


OPTION = 1 + 0.5 + 0.25 + 0.125  # discounts of a 4-step option, gamma 0.5


@pytest.mark.parametrize("mode,expected", [("episode", [OPTION, 2 * 0.5**4 * OPTION]),
                                           ("option", [OPTION, 2 * OPTION])])
def test_accumulator_modes_against_hand_sums(mode, expected):
    env = CounterEnv((1, 1), horizon=8)
    graph, hi, _ = two_level(env, low_horizon=3, acc_gamma=0.5, mode=mode)
    Runner(env, graph).learn(1)
    rewards = [r[0] for r in stored(hi, "reward")]
    # option 1: r=1 at t=0..3 (df 1, .5, .25, .125); option 2: r=2 at t=4..7
    assert rewards == pytest.approx(expected)


def test_sample_hold_latches_on_alarm_and_at_reset():
    env = CounterEnv((1, 1), horizon=8)
    lo = RecordingAgent(scale=0.0)
    graph = ControlGraph([
        SampleHold("origin", ["observation"], ["origin"], alarm_keys=[("low", "alarm")]),
        LearningBlock("low", lo, ["observation"], "action", "reward", horizon=2, episodes_per_fit=10),
    ], env=env)
    seen = []
    Runner(env, graph).learn(1, callback=lambda td: seen.append(td["origin"].item()))
    # reset latches t=0; alarms at t=2, 5 -> latch t=3, 6; the episode end wakes it at t=8
    assert seen == [0, 0, 3, 3, 3, 6, 6, 8]


def test_per_run_fit_counters_r3():
    # runs end their episodes at different times -> fit at different cycles
    env = CounterEnv((3, 1), horizon=6, terminate_at=torch.tensor([[2], [3], [6]]))
    lo = RecordingAgent(runs=3, scale=0.0)
    graph = ControlGraph([LearningBlock("low", lo, ["observation"], "action", "reward", horizon=100,
                                        episodes_per_fit=2)], env=env)
    Runner(env, graph).learn(2)
    fits = torch.stack(lo.fits)
    assert fits.sum(0).tolist() == [1, 1, 1]
    # run 0 fits after 2 episodes of 2 steps (cycle 4), run 1 at cycle 6, run 2 at cycle 12
    assert [row.tolist() for row in fits] == [[True, False, False], [False, True, False], [False, False, True]]
    assert graph.block("low").n_fits.tolist() == [1, 1, 1]


def test_reset_of_one_element_does_not_touch_others():
    env = CounterEnv((1, 2), horizon=10, terminate_at=torch.tensor([[2, 0]]))
    graph, _, _ = two_level(env, low_horizon=3)
    graph.set_learning(True)
    td = env.reset()
    ones = torch.ones(1, 2, dtype=torch.bool)
    graph.step(td, first=ones, last=~ones, live=ones)
    td = td_cycle(env, graph, td)
    td = td_cycle(env, graph, td)  # element 0 terminated at t=2
    done = td["done"].reshape(1, 2)
    assert done.tolist() == [[True, False]]
    before = graph.get_state(td)
    td.set("_reset", done.unsqueeze(-1))
    td = env.reset(td)
    graph.step(td, first=done, last=~done, live=done)
    after = graph.get_state(td)
    for key, value in before.items(True, True):
        assert torch.equal(value[0, 1], after[key][0, 1]), key
    # element 0 did restart: fresh sub-episodes in both levels
    assert after["blocks", "low", "steps"][0, 0] == 0 and before["blocks", "low", "steps"][0, 0] == 2
    assert td["observation"][0, :, 0].tolist() == [0.0, 2.0]


def test_state_save_restore_round_trip():
    env = CounterEnv((1, 2), horizon=50)
    graph, _, _ = two_level(env, low_horizon=3)
    td = env.reset()
    ones = torch.ones(1, 2, dtype=torch.bool)
    graph.step(td, first=ones, last=~ones, live=ones)
    for _ in range(5):
        td = td_cycle(env, graph, td)
    saved, saved_t = graph.snapshot(td), env.t.clone()
    actions = []
    for _ in range(4):
        td = td_cycle(env, graph, td)
        actions.append(td["action"].clone())
    graph.restore(td, saved)
    env.t = saved_t
    for a in actions:
        td = td_cycle(env, graph, td)
        assert torch.equal(td["action"], a)


def test_runner_fast_path_equals_tensordict_path():
    def actions_of(use_runner):
        env = CounterEnv((2, 3), horizon=7, terminate_at=torch.tensor([[3, 0, 5], [0, 2, 0]]))
        graph, _, _ = two_level(env, low_horizon=2, runs=2)
        out = []
        if use_runner:
            Runner(env, graph).learn(10, callback=lambda td: out.append(td["action"].clone()))
            return out[:6]
        graph.set_learning(True)
        td = env.reset()
        ones = torch.ones(2, 3, dtype=torch.bool)
        graph.step(td, first=ones, last=~ones, live=ones)
        for _ in range(6):
            td = td_cycle(env, graph, td)
            out.append(td["action"].clone())
            done = td["done"].reshape(2, 3)
            if done.any():
                td.set("_reset", done.unsqueeze(-1))
                td = env.reset(td)
                graph.step(td, first=done, last=~done, live=done)
        return out

    for a, b in zip(actions_of(True), actions_of(False)):
        assert torch.equal(a, b)


def test_graph_as_torchrl_policy_rollout():
    env = CounterEnv((2,), horizon=20)
    graph, _, _ = two_level(env, low_horizon=3)
    out = env.rollout(8, policy=graph)
    assert out.batch_size == torch.Size([2, 8])
    assert out["action"][0, :, 0].tolist() == [1, 1, 1, 1, 2, 2, 2, 2]
    assert ("hcgl", "blocks", "low", "steps") in out.keys(True, True)


def test_rewards_and_returns_reported_per_run():
    env = CounterEnv((2, 1), horizon=4, gamma=0.5)
    graph, _, _ = two_level(env, low_horizon=100, runs=2)
    stats = Runner(env, graph).evaluate(3)
    # episode k: action k every step (k-th start), J_k = k (1 + .5 + .25 + .125)
    assert stats.J.tolist() == pytest.approx([3.75, 3.75])
    assert stats.L.tolist() == [4, 4]
    assert stats.episodes.tolist() == [3, 3]
