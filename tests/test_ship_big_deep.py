"""Ship big's ``ghavamzadeh_dqn`` (recipes/ship_steering_big.py): a run-stacked TorchRL DQN
high level over §4.4's options. It builds, runs and writes a run folder on a tiny budget; its
option rewards are the option's return discounted from the option start (closed forms); it
follows Q(lambda)'s epsilon schedule; the masked engine and the accumulator switch are refused."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

big = importlib.import_module("ship_steering_big")
ARGS = SimpleNamespace(setting="ghavamzadeh_dqn", gpomdp_estimator="2018", heading="original", seed=0)


def _graph(runs: int = 2, envs: int = 3):  # noqa: ANN202
    env = big.ShipSteering(small=False, batch_size=[runs, envs], seed=0, compile_step=False, dtype=torch.float64)
    return env, big.ghavamzadeh_dqn_graph(env, runs, ARGS)


def test_ghavamzadeh_dqn_runs_and_records_its_setting(tmp_path):
    big.main(["--setting", "ghavamzadeh_dqn", "--out", str(tmp_path), "--runs", "2", "--envs", "1", "--epochs", "1",
              "--episodes", "1", "--eval-episodes", "1", "--no-progress", "--threads", "1", "--no-compile"])
    (folder,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    for name in ["metrics.csv", "summary.json", "checkpoint.pt", "DONE"]:
        assert (folder / name).exists(), name
    config = json.loads((folder / "config.json").read_text())
    assert config["setting"] == "ghavamzadeh_dqn" and config["options"]["engine"] == "runner"
    assert config["options"]["accumulator_mode"] == "option" and config["options"]["dtype"] == "float64"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["epochs"] == [0, 1] and all(-100.0 <= j <= 0.0 for j in summary["J_mean"])


def test_dqn_replaces_q_lambda_and_keeps_the_options():
    env, graph = _graph()
    high = graph.block("high")
    agent = high.agent
    from hcgl_torch.agents.torchrl_batched import BatchedTorchRLAgent

    assert isinstance(agent, BatchedTorchRLAgent) and agent.algo == "DQN"
    assert (agent.n_actions, agent.gamma, agent.hidden, agent.batch_size) == (8, 0.99, (64, 64), 128)
    assert [tuple(k) for k in high.inputs] == [("high_obs",)]
    accumulator = graph.block("option_reward")
    assert (accumulator.mode, accumulator.gamma) == ("option", 0.99)
    bonus = graph.block("bonus")._call(torch.tensor([[-1.0], [0.0], [-100.0]]))
    assert torch.allclose(bonus, torch.tensor([[-0.01], [1.0], [-1.0]]))
    corner = graph.block("scale")._call(torch.tensor([[1000.0, 0.0, 0.0, -env.omega_max]]))
    assert torch.allclose(corner, torch.tensor([[1.0, -1.0, 0.0, -1.0]]))
    q_env = big.ShipSteering(small=False, batch_size=[2, 3], seed=0, compile_step=False)
    classic = big.ghavamzadeh_graph(q_env, 2, SimpleNamespace(accumulator_mode="episode", **vars(ARGS)))
    tail = [b.name for b in classic.blocks][[b.name for b in classic.blocks].index("high"):]
    assert [b.name for b in graph.blocks][-len(tail):] == tail  # the same options after the high level


def test_stored_option_rewards_are_the_discounted_option_returns():
    """Every step costs -1 (x 0.01) and the option ends on the step that leaves the field (-100)
    or passes the gate (+100 bonus), so an option of d steps stores -(1 - 0.99^d), -1, or
    -(1 - 0.99^(d-1)) + 0.99^(d-1), with duration d."""
    from hcgl_torch import Runner

    env, graph = _graph()
    Runner(env, graph, seed=0).learn(3)
    replay = graph.block("high").agent.replay
    n = int(replay.size.min())
    assert n > 5
    d = replay.data["duration"][:, :n].double()
    reward = replay.data["reward"][:, :n].double()
    absorbing = replay.data["absorbing"][:, :n]
    assert bool((d > 1).any())
    running = -(1 - 0.99**d)
    gate = -(1 - 0.99 ** (d - 1)) + 0.99 ** (d - 1)
    closed = torch.where(absorbing, torch.where(torch.isclose(reward, gate, atol=1e-5), gate, -1.0), running)
    torch.testing.assert_close(reward, closed, atol=1e-5, rtol=0)


def test_epsilon_schedule_sets_the_dqn_epsilon():
    _, graph = _graph()
    agent = graph.block("high").agent
    assert torch.equal(agent.epsilon(), torch.full((2,), 0.1, dtype=torch.float64))
    schedule = big.EpsilonSchedule(runs=2, episodes_per_epoch=100, hold_epochs=5)
    schedule.before_epoch(7, graph)  # one learning epoch of decay done: 100 episodes = 2 steps of /1.01
    assert torch.allclose(agent.epsilon(), torch.full((2,), 0.1 / 1.01**2, dtype=torch.float64))
    assert callable(agent.epsilon)  # the schedule wrote scheduled_epsilon, not over the method


@pytest.mark.parametrize("argv,message", [
    (["--engine", "masked"], "Runner only"),
    (["--accumulator-mode", "option"], "applies only to"),
])
def test_ghavamzadeh_dqn_refuses_what_does_not_apply(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        big.main(["--setting", "ghavamzadeh_dqn", *argv, "--out", str(tmp_path / "never")])
    last = capsys.readouterr().err.strip().splitlines()[-1]  # argparse's usage, then the one-line error
    assert exc.value.code == 2 and last.startswith("ship_steering_big.py: error: " + argv[0]) and message in last
    assert not (tmp_path / "never").exists()


def test_setting_all_runs_the_papers_settings_and_a_list_may_name_the_dqn_one():
    parser = big.make_parser()
    assert parser.parse_args(["--setting", "all"]).settings == ["H_GPOMDP_PGPE", "ghavamzadeh"]
    assert parser.parse_args(["--setting", "ghavamzadeh_dqn", "--heading", "fixed"]).heading == "fixed"
    assert "ghavamzadeh_dqn" in parser.parse_args(["--setting", "ghavamzadeh,ghavamzadeh_dqn"]).settings
