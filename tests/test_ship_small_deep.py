"""The ship-small deep mixes (``DEEP_SETTINGS`` of recipes/ship_steering_small.py): they build,
run and write a run folder on a tiny budget; their graph is the paper's with the documented
changes; the masked engine and the paper-graph switches are refused with a one-line error."""

from __future__ import annotations

import importlib
import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

small = importlib.import_module("ship_steering_small")
TINY = ["--runs", "2", "--envs", "2", "--epochs", "1", "--episodes", "2", "--eval-episodes", "1", "--no-progress",
        "--threads", "1", "--no-compile"]


@pytest.mark.parametrize("setting", sorted(small.DEEP_SETTINGS))
def test_deep_setting_runs_and_records_its_agents(tmp_path, setting):
    small.main(["--setting", setting, "--out", str(tmp_path), *TINY])
    (folder,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    for name in ["metrics.csv", "summary.json", "checkpoint.pt", "trajectories.png", "DONE"]:
        assert (folder / name).exists(), name
    config = json.loads((folder / "config.json").read_text())
    high, low = small.DEEP_SETTINGS[setting]
    options = config["options"]
    assert config["setting"] == setting and options["engine"] == "runner"
    assert (options["high_agent"], options["low_agent"]) == (high, low)
    assert options["accumulator_mode"] == ("episode" if high == "gpomdp" else "option")
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["epochs"] == [0, 1] and all(-100.0 <= j <= 0.0 for j in summary["J_mean"])


def _graph(setting: str):  # noqa: ANN202
    from envs import ShipSteering

    env = ShipSteering(small=True, batch_size=[2, 3], seed=0)
    args = SimpleNamespace(setting=setting, accumulator_mode="episode", gpomdp_estimator="2018", seed=0)
    return env, small.hierarchical_graph(env, 2, args)


def test_deep_high_level_reads_the_scaled_state_and_option_discounted_rewards():
    env, graph = _graph("H_SAC_PGPE")
    high = graph.block("high")
    assert type(high.agent).__name__ == "BatchedTorchRLAgent" and high.agent.algo == "SAC"
    assert [tuple(k) for k in high.inputs] == [("high_obs",)]
    assert graph.block("option_reward").mode == "option"  # its TD targets discount by gamma ** duration
    corners = torch.tensor([[0.0, 0.0, -math.pi, -env.omega_max], [150.0, 150.0, math.pi, env.omega_max],
                            [75.0, 37.5, math.pi / 2, 0.0]])
    scaled = graph.block("scale")._call(corners)
    expected = torch.tensor([[-1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, 1.0], [0.0, -0.5, 0.5, 0.0]])
    assert torch.allclose(scaled, expected)


def test_deep_low_level_reads_scaled_errors_and_acts_on_the_unit_interval():
    env, graph = _graph("H_GPOMDP_SAC")
    low = graph.block("low")
    assert type(low.agent).__name__ == "BatchedTorchRLAgent" and low.agent.algo == "SAC"
    assert [tuple(k) for k in low.inputs] == [("low_obs",)] and tuple(low.agent.high) == (1.0,)
    assert graph.block("option_reward").mode == "episode"  # the paper's GPOMDP high level (gamma 1)
    dtheta, distance = torch.tensor([[math.pi / 2], [-math.pi]]), torch.tensor([[75.0], [0.2]])
    scaled = graph.block("low_scale")._call(dtheta, distance)
    assert torch.allclose(scaled, torch.tensor([[0.5, 0.5], [-1.0, 0.2 / 150]]))
    assert torch.allclose(graph.block("low_unscale")._call(torch.tensor([[1.0], [-0.5]])),
                          torch.tensor([[env.omega_max], [-0.5 * env.omega_max]]))


def test_deep_high_and_low_levels_are_the_two_tuned_mixes_levels():
    from hcgl_torch import Runner

    env, graph = _graph("H_SAC_SAC")
    high, low = graph.block("high"), graph.block("low")
    assert (high.agent.algo, low.agent.algo) == ("SAC", "SAC")
    assert [tuple(k) for k in high.inputs] == [("high_obs",)] and [tuple(k) for k in low.inputs] == [("low_obs",)]
    assert (tuple(high.agent.low), tuple(high.agent.high)) == ((-1.0, -1.0), (1.0, 1.0))
    assert (tuple(low.agent.low), tuple(low.agent.high)) == ((-1.0,), (1.0,))
    assert graph.block("option_reward").mode == "option"
    assert (high.agent.hidden, low.agent.hidden) == ((64, 64), (64, 64))
    assert (high.agent.learning_starts, low.agent.learning_starts) == (100, 1000)
    Runner(env, graph, seed=0).learn(1)
    assert high.agent.stream.salt != low.agent.stream.salt  # the two levels draw from their own streams
    high_n, low_n = high.agent.num_timesteps, low.agent.num_timesteps
    # one high transition per option, one low transition per env step of it
    assert bool((high_n > 0).all() & (low_n >= high_n).all()) and int(low_n.sum()) > int(high_n.sum())


def test_paper_graph_is_unchanged_by_the_deep_settings():
    _, graph = _graph("H_GPOMDP_PGPE")
    assert [tuple(k) for k in graph.block("high").inputs] == [("observation",)]
    assert graph.block("option_reward").mode == "episode"
    assert "scale" not in [b.name for b in graph.blocks]


@pytest.mark.parametrize("argv,message", [
    (["--engine", "masked"], "Runner only"),
    (["--high-agent", "sb3-td3"], "applies only to --setting H_GPOMDP_PGPE"),
    (["--accumulator-mode", "option"], "applies only to --setting H_GPOMDP_PGPE"),
])
def test_deep_settings_refuse_what_does_not_apply(argv, message, capsys, tmp_path):
    for setting in small.DEEP_SETTINGS:
        with pytest.raises(SystemExit) as exc:
            small.main(["--setting", setting, *argv, "--out", str(tmp_path / "never")])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_setting_all_runs_the_papers_settings_and_a_list_may_name_a_deep_one():
    parser = small.make_parser()
    assert parser.parse_args(["--setting", "all"]).settings == ["H_GPOMDP_PGPE", "GPOMDP", "PGPE", "REPS", "RWR"]
    assert parser.parse_args(["--setting", "H_SAC_PGPE,PGPE"]).settings == ["H_SAC_PGPE", "PGPE"]
