"""Hand-checked semantics of the selector, dynamical blocks and TensorBoard logging."""

from __future__ import annotations

import pytest
import torch

from hcgl_torch import PID, ControlGraph, FunctionBlock, Integrator, LearningBlock, Runner, Selector
from hcgl_torch.testing import CounterEnv, RecordingAgent


def zero_action():
    return FunctionBlock(lambda o: o * 0, ["observation"], ["action"], name="zero")


def test_selector_runs_only_the_selected_chain():
    env = CounterEnv((1, 1), horizon=8)
    s_agent, d_agent = RecordingAgent(scale=0.0), RecordingAgent(scale=1.0)
    s = LearningBlock("s", s_agent, ["observation"], "a0", "reward", episodes_per_fit=100)
    d = LearningBlock("d", d_agent, ["observation"], "a1", "reward", episodes_per_fit=100)
    graph = ControlGraph([
        FunctionBlock(lambda o: torch.div(o[..., 0], 3, rounding_mode="floor").long() % 2, ["observation"], ["idx"],
                      name="index"),
        Selector("mux", "idx", [[s], [d]], out_key="action"),
    ], env=env)
    log = []
    Runner(env, graph).learn(1, callback=lambda td: log.append(
        (td["action"].item(), td["s", "alarm"].item(), td["d", "alarm"].item())))
    # idx: t=0..2 -> 0, 3..5 -> 1, 6..8 -> 0. d's first activation (t=3) is a reset: it starts a
    # sub-episode and acts (t + 1); s holds meanwhile and steps again at t=6 (no reset).
    assert [a for a, _, _ in log] == [1, 1, 4, 5, 6, 1, 1, 1]
    assert not any(al for _, al, _ in log) and not any(al for _, _, al in log)
    s_cycles = [i for i, (_, m) in enumerate(s_agent.stores) if m.any()]
    d_cycles = [i for i, (_, m) in enumerate(d_agent.stores) if m.any()]
    # store is called on every pass (index = t; index 0 is the reset pass), masked where selected
    assert s_cycles == [1, 2, 6, 7, 8]
    assert d_cycles == [4, 5]
    # d started exactly one sub-episode (at t=3, where its first action 3 + 1 = 4 appears)
    assert sum(int(m.sum()) for m in d_agent.starts) == 1


def test_integrator_hand_values():
    env = CounterEnv((1, 1), horizon=3)
    graph = ControlGraph([Integrator("int", "observation", "x", dt=0.5), zero_action()], env=env)
    seen = []
    Runner(env, graph).evaluate(1, callback=lambda td: seen.append(td["x"].item()))
    assert seen == [0.5, 1.5, 3.0]  # x_k = x_{k-1} + 0.5 t_k, x at reset = 0.5 * 0


def test_pid_hand_values():
    env = CounterEnv((1, 1), horizon=2)
    graph = ControlGraph([PID("pid", "observation", "u", kp=1.0, ki=0.5, kd=2.0, dt=1.0), zero_action()], env=env)
    seen = []
    Runner(env, graph).evaluate(1, callback=lambda td: seen.append(td["u"].item()))
    assert seen == pytest.approx([1 + 0.5 * 1 + 2 * 1, 2 + 0.5 * 3 + 2 * 1])


def test_dynamical_state_resets_per_element():
    env = CounterEnv((1, 2), horizon=4, terminate_at=torch.tensor([[2, 0]]))
    graph = ControlGraph([Integrator("int", "observation", "x"), zero_action()], env=env)
    seen = []
    Runner(env, graph).evaluate(4, callback=lambda td: seen.append(td["x"][0, :, 0].tolist()))  # 2 per element
    # element 0 restarts at t=2 (x = 0 at its reset), element 1 runs 1, 3, 6, 10
    assert [row[0] for row in seen[:4]] == [1, 3, 1, 3]
    assert [row[1] for row in seen[:4]] == [1, 3, 6, 10]


def test_tensorboard_event_files(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = CounterEnv((2, 1), horizon=5)
    lo = RecordingAgent(runs=2)
    graph = ControlGraph([LearningBlock("low", lo, ["observation"], "action", "reward", horizon=2,
                                        episodes_per_fit=1)], env=env)
    runner = Runner(env, graph, log_dir=tmp_path, log_per_run=True)
    for _ in range(2):
        runner.learn(2)
        runner.evaluate(1)
    runner.close()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"J/mean", "L/mean", "J/run_001", "low/return", "low/param_norm", "learn/J"} <= tags
    assert [e.step for e in acc.Scalars("J/mean")] == [0, 1]
    assert acc.Scalars("L/mean")[0].value == 5.0


def test_block_alone_is_a_tensordict_module():
    from tensordict import TensorDict

    block = Integrator("int", "u", "x", dt=2.0)
    ones = torch.ones(3, dtype=torch.bool)
    td = TensorDict(u=torch.ones(3, 1), hcgl=TensorDict(first=ones, last=~ones, live=ones, batch_size=[3]),
                    batch_size=[3])
    block(td)
    assert td["x"][:, 0].tolist() == [2.0, 2.0, 2.0]
    td["hcgl", "first"] = ~ones
    block(td)  # the state travels in td["hcgl", "blocks", "int"]
    assert td["x"][:, 0].tolist() == [4.0, 4.0, 4.0]
    assert torch.equal(td["hcgl", "blocks", "int", "x"], td["x"])


def test_episodes_are_counted_in_start_order():
    # element 0's episodes last 1 step, the others 5: taking the first 3 finishers per run
    # would count element 0 three times (L = 1); counting the 3 started first counts one each
    env = CounterEnv((2, 3), horizon=5, terminate_at=torch.tensor([[1, 0, 0], [0, 0, 0]]))
    graph = ControlGraph([zero_action()], env=env)
    stats = Runner(env, graph).evaluate(3)
    assert stats.episodes.tolist() == [3, 3]
    assert stats.L.tolist() == pytest.approx([(1 + 5 + 5) / 3, 5.0])
    assert stats.steps.tolist() == [11, 15]
    # 4 episodes over 3 elements: the first to finish (element 0) takes the 4th
    stats = Runner(env, graph).evaluate(4)
    assert stats.episodes.tolist() == [4, 4]
    assert stats.L.tolist() == pytest.approx([(1 + 1 + 5 + 5) / 4, 5.0])
    # run 0 is done after 5 cycles; run 1's 4th episode starts when its first three end (t = 5)
    assert stats.busy_cycles.tolist() == [5, 10]


@pytest.mark.parametrize("rounds", [True, False])
def test_learning_in_synchronous_rounds(rounds):
    # element 0 terminates after 1 step, elements 1 and 2 are truncated after 3
    env = CounterEnv((1, 3), horizon=3, terminate_at=torch.tensor([[1, 0, 0]]))
    graph = ControlGraph([zero_action()], env=env)
    runner = Runner(env, graph, rounds=rounds)
    seen = []
    stats = runner.learn(6, callback=lambda td: seen.append(td["observation"][0, 0, 0].item()))
    # with rounds, element 0 waits for the others before its second episode (its env keeps
    # counting while it waits): two rounds of 3. Without, it takes the run's next episode at
    # once: episodes 4, 5 and (lowest index first when all three end at t = 3) 6
    assert seen == ([1, 2, 3, 1, 2, 3] if rounds else [1, 1, 1, 1])
    assert stats.episodes.tolist() == [6] and stats.steps.tolist() == ([14] if rounds else [10])
    assert stats.busy_cycles.tolist() == [len(seen)]
    seen.clear()
    runner.evaluate(6, callback=lambda td: seen.append(td["observation"][0, 0, 0].item()))
    assert seen == [1, 1, 1, 1]  # evaluation never waits


def test_progress_reports_ended_episodes_over_all_runs():
    env = CounterEnv((2, 3), horizon=5, terminate_at=torch.tensor([[1, 0, 0], [0, 0, 0]]))
    runner = Runner(env, ControlGraph([zero_action()], env=env))
    runner.progress_every = 1
    seen = []
    runner.progress = lambda ended, total: seen.append((ended, total))
    runner.evaluate(4)
    assert all(total == 8 for _, total in seen)
    ended = [e for e, _ in seen]
    assert ended == sorted(ended) and ended[-1] == 8
    assert ended[0] == 1  # run 0's element 0 ends after one cycle, nothing else has
