"""Smoke tests of every recipe setting on a tiny budget, and checkpoint/resume."""

from __future__ import annotations

import csv
import importlib
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from hcgl_torch.experiment import read_metrics

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

TINY = ["--runs", "2", "--envs", "2", "--epochs", "1", "--episodes", "2", "--eval-episodes", "1", "--no-progress",
        "--threads", "1", "--no-compile"]
CASES = [("ship_steering_small", s) for s in ["H_GPOMDP_PGPE", "GPOMDP", "PGPE", "REPS", "RWR"]] + \
        [("ship_steering_big", s) for s in ["H_GPOMDP_PGPE", "ghavamzadeh"]] + \
        [("segway", s) for s in ["H_RWR_RWR", "H_REPS_RWR", "REPS", "RWR"]]


def run_recipe(module: str, args: list[str]) -> None:
    importlib.import_module(module).main(args)


def only_run_dir(out: Path) -> Path:
    dirs = [d for d in out.iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.mark.parametrize("module,setting", CASES)
def test_recipe_writes_all_outputs(tmp_path, module, setting):
    run_recipe(module, ["--setting", setting, "--out", str(tmp_path), *TINY])
    folder = only_run_dir(tmp_path)
    for name in ["config.json", "metrics.csv", "summary.json", "J.png", "L.png", "graph.dot", "checkpoint.pt",
                 "trajectories.png", "DONE"]:
        assert (folder / name).exists(), name
    assert list(folder.glob("events.out.tfevents.*"))
    config = json.loads((folder / "config.json").read_text())
    assert config["setting"] == setting and config["runs"] == 2 and "torch" in config["versions"]
    rows = list(csv.DictReader(open(folder / "metrics.csv")))
    assert [(r["epoch"], r["run"]) for r in rows] == [("0", "0"), ("0", "1"), ("1", "0"), ("1", "1")]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["epochs"] == [0, 1] and summary["runs"] == 2
    assert all(j <= 0 for j in summary["J_mean"])  # every reward of these tasks is <= 0
    assert 0 < summary["slowest_run_cycles"] <= summary["cycles"]


def test_ship_small_default_envs_depend_on_the_setting():
    parser = importlib.import_module("ship_steering_small").make_parser()
    assert parser.parse_args([]).envs == 10  # H_GPOMDP_PGPE
    assert parser.parse_args(["--setting", "REPS"]).envs == 1  # the flat settings: sequential
    assert parser.parse_args(["--setting", "REPS", "--envs", "3"]).envs == 3


def test_new_folder_per_run(tmp_path):
    for _ in range(2):
        run_recipe("segway", ["--setting", "REPS", "--out", str(tmp_path), *TINY])
    assert len([d for d in tmp_path.iterdir() if d.is_dir()]) == 2


def test_resume_gives_identical_results(tmp_path, capsys):
    base = ["--setting", "H_GPOMDP_PGPE", "--runs", "2", "--envs", "3", "--episodes", "3", "--eval-episodes", "2",
            "--no-progress", "--threads", "1", "--no-compile"]
    full, part = tmp_path / "full", tmp_path / "part"
    run_recipe("ship_steering_small", [*base, "--epochs", "2", "--out", str(full)])
    run_recipe("ship_steering_small", [*base, "--epochs", "1", "--out", str(part)])  # "interrupted" after 1
    folder = only_run_dir(part)
    run_recipe("ship_steering_small", [*base, "--epochs", "2", "--out", str(part), "--resume", str(folder)])
    a = (only_run_dir(full) / "metrics.csv").read_text()
    b = (folder / "metrics.csv").read_text()
    assert a == b
    assert len(a.strip().splitlines()) == 1 + 3 * 2
    files = sorted(folder.iterdir())
    with pytest.raises(SystemExit) as exc:  # a resume must continue the same run
        run_recipe("ship_steering_small", [*base, "--envs", "2", "--epochs", "3", "--out", str(part),
                                           "--resume", str(folder)])
    assert exc.value.code == 2 and "--envs (saved 3, given 2)" in capsys.readouterr().err
    assert sorted(folder.iterdir()) == files  # and a refused one writes nothing (no new TensorBoard file)


def test_compare_overlays_runs(tmp_path, capsys):
    for setting in ["REPS", "RWR"]:
        run_recipe("segway", ["--setting", setting, "--out", str(tmp_path / "runs"), *TINY])
    folders = [str(d) for d in (tmp_path / "runs").iterdir()]
    run_recipe("compare", [*folders, "-o", str(tmp_path / "fig.png"), "--markdown"])
    assert (tmp_path / "fig_J.png").exists() and (tmp_path / "fig_L.png").exists()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| segway")]
    assert len(rows) == 2 and all("| 2 x 2 | yes | 1 |" in row for row in rows), rows


def test_compare_labels_name_the_changed_reference_quirks(tmp_path, capsys):
    for quirk in [[], ["--accumulator-mode", "option", "--evaluation", "deterministic"]]:
        run_recipe("ship_steering_small", ["--setting", "H_GPOMDP_PGPE", "--out", str(tmp_path / "runs"), *TINY,
                                           *quirk])
    folders = sorted(str(d) for d in (tmp_path / "runs").iterdir())
    run_recipe("compare", [*folders, "-o", str(tmp_path / "fig.png")])
    labels = sorted(line.split(" final J")[0].strip() for line in capsys.readouterr().out.splitlines()
                    if line.startswith("ship_small"))
    assert labels == ["ship_small H_GPOMDP_PGPE",
                      "ship_small H_GPOMDP_PGPE accumulator_mode=option evaluation=deterministic"], labels


def test_merged_seed_shards_equal_one_batched_process(tmp_path, capsys):
    base = ["--setting", "H_GPOMDP_PGPE", "--envs", "2", "--epochs", "1", "--episodes", "3", "--eval-episodes", "2",
            "--no-progress", "--threads", "1", "--no-compile"]
    for name, seed, runs in [("one", 4, 3), ("a", 4, 2), ("b", 6, 1)]:
        run_recipe("ship_steering_small", [*base, "--runs", str(runs), "--seed", str(seed), "--out",
                                           str(tmp_path / name)])
    one, a, b = (str(only_run_dir(tmp_path / k)) for k in ("one", "a", "b"))
    run_recipe("merge_runs", [b, a, "--out", str(tmp_path / "merged")])  # any order
    merged = only_run_dir(tmp_path / "merged")
    got, want = read_metrics(merged), read_metrics(one)
    assert [r[:2] for r in got] == [r[:2] for r in want] == [(e, r) for e in (0, 1) for r in range(3)]
    torch.testing.assert_close(torch.tensor([r[2:] for r in got]), torch.tensor([r[2:] for r in want]),
                               rtol=1e-9, atol=1e-9)
    config = json.loads((merged / "config.json").read_text())
    assert (config["runs"], config["seed"], len(config["shards"])) == (3, 4, 2)
    assert json.loads((merged / "summary.json").read_text())["runs"] == 3
    with pytest.raises(SystemExit) as exc:  # seeds 4, 5 twice
        run_recipe("merge_runs", [a, one, "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2 and "expected seed 6, found 4" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    # --workers 2 runs those two shards as processes and merges them itself
    run_recipe("ship_steering_small", [*base, "--runs", "3", "--seed", "4", "--workers", "2", "--out",
                                       str(tmp_path / "workers")])
    shards, merged_w = sorted((d for d in (tmp_path / "workers").iterdir()), key=lambda d: d.name.startswith("ship"))
    assert shards.name.startswith("shards_") and "_merged_" in merged_w.name
    assert sorted(d.name for d in shards.iterdir()) == ["seed4", "seed6"]
    assert read_metrics(merged_w) == got
    assert [s["runs"] for s in json.loads((merged_w / "config.json").read_text())["shards"]] == [2, 1]
    # a shard from before --async-epochs existed (or with another K) still merges; a shard
    # with another option that changes numbers does not
    config_b = Path(b) / "config.json"
    cfg = json.loads(config_b.read_text())
    del cfg["options"]["async_epochs"]
    config_b.write_text(json.dumps(cfg))
    run_recipe("merge_runs", [a, b, "--out", str(tmp_path / "merged_old")])
    assert read_metrics(only_run_dir(tmp_path / "merged_old")) == got
    cfg["options"]["accumulator_mode"] = "option"
    config_b.write_text(json.dumps(cfg))
    with pytest.raises(SystemExit):
        run_recipe("merge_runs", [a, b, "--out", str(tmp_path / "bad_option")])
    assert "in ['options.accumulator_mode']" in capsys.readouterr().err


def test_ghavamzadeh_epsilon_schedule_counts_only_live_episode_ends():
    from tensordict import TensorDict

    from hcgl_torch.agents import QLambda

    big = importlib.import_module("ship_steering_big")
    q = QLambda(4, 2, alpha=0.1, lambda_=0.9, runs=2, gamma=1.0, epsilon=0.1)
    graph = SimpleNamespace(block=lambda name: SimpleNamespace(agent=q))
    schedule = big.EpsilonSchedule(runs=2, episodes_per_epoch=100, hold_epochs=5)
    schedule.before_epoch(5, graph)  # still held at 0.1
    assert torch.allclose(q.epsilon, torch.full((2,), 0.1, dtype=torch.float64))
    schedule.before_epoch(7, graph)  # one learning epoch of decay done: 100 episodes = 2 steps of /1.01
    assert torch.allclose(q.epsilon, torch.full((2,), 0.1 / 1.01**2, dtype=torch.float64))
    done = torch.ones(2, 3, 1, dtype=torch.bool)
    live = torch.tensor([[True, True, False], [False, False, False]])  # idle elements' done is stale
    learning = torch.ones(2, 3, dtype=torch.bool)
    for _ in range(25):  # run 0: 2 live ends per cycle -> 50 more episodes; run 1: none
        schedule.on_cycle(TensorDict({"done": done, ("hcgl", "live"): live, ("hcgl", "learning"): learning},
                                     batch_size=[2, 3]))
    assert torch.allclose(q.epsilon, torch.tensor([0.1 / 1.01**3, 0.1 / 1.01**2], dtype=torch.float64))
    # async epochs: run 0 starts epoch 8 (200 episodes before it) while run 1 stays in epoch 7
    schedule.before_epoch(8, graph, torch.tensor([True, False]))
    assert torch.allclose(q.epsilon, torch.tensor([0.1 / 1.01**4, 0.1 / 1.01**2], dtype=torch.float64))
    learning = torch.tensor([[False] * 3, [True] * 3])  # run 0 evaluates: its ends do not count
    for _ in range(25):  # run 1: 3 ends per cycle -> 100 + 75 episodes
        schedule.on_cycle(TensorDict({"done": done, ("hcgl", "live"): torch.ones(2, 3, dtype=torch.bool),
                                      ("hcgl", "learning"): learning}, batch_size=[2, 3]))
    assert torch.allclose(q.epsilon, torch.tensor([0.1 / 1.01**4, 0.1 / 1.01**3], dtype=torch.float64))


@pytest.mark.parametrize("module,argv", [
    ("ship_steering_big", ["--setting", "H_GPOMDP_PGPE", "--heading", "fixed"]),
    ("ship_steering_small", ["--setting", "REPS", "--gpomdp-estimator", "correct"]),
    ("ship_steering_small", ["--setting", "GPOMDP", "--accumulator-mode", "option"]),
    ("ship_steering_small", ["--setting", "PGPE", "--low-agent", "sb3-sac"]),
    ("ship_steering_small", ["--high-agent", "sb3-td3", "--gpomdp-estimator", "correct"]),
    ("segway", ["--setting", "RWR", "--high-frozen-epochs", "0"]),
])
def test_a_switch_that_does_not_apply_to_the_setting_is_refused(module, argv, capsys):
    with pytest.raises(SystemExit) as exc:
        run_recipe(module, argv + ["--out", "/nonexistent"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "applies only to" in err and argv[-2] in err and "no effect" in err


def test_switches_that_apply_are_accepted():
    small = importlib.import_module("ship_steering_small").make_parser()
    args = small.parse_args(["--setting", "GPOMDP", "--gpomdp-estimator", "correct"])
    assert args.gpomdp_estimator == "correct"
    args = small.parse_args(["--accumulator-mode", "option", "--high-agent", "sb3-td3"])
    assert (args.accumulator_mode, args.high_agent) == ("option", "sb3-td3")
    big = importlib.import_module("ship_steering_big").make_parser()
    args = big.parse_args(["--setting", "ghavamzadeh", "--heading", "fixed", "--accumulator-mode", "option"])
    assert (args.heading, args.accumulator_mode) == ("fixed", "option")


def test_ghavamzadeh_accumulator_modes_give_identical_results():
    """Its accumulator has gamma 1, so df stays 1 and the option mode's reset of df changes
    nothing: the switch reaches the block, and every cycle's option reward and the learned
    Q-table are the same (one learning episode per element, R = 2, E = 2)."""
    from hcgl_torch import Runner

    big = importlib.import_module("ship_steering_big")
    seen, q = {}, {}
    for mode in ("episode", "option"):
        args = big.make_parser().parse_args(["--setting", "ghavamzadeh", "--runs", "2", "--accumulator-mode", mode])
        env = big.ShipSteering(small=False, batch_size=[2, 2], seed=0, compile_step=False)
        graph = big.ghavamzadeh_graph(env, 2, args)
        assert graph.block("option_reward").mode == mode
        rewards: list[torch.Tensor] = []
        Runner(env, graph, seed=0).learn(2, callback=lambda td, out=rewards: out.append(td["option_reward"].clone()))
        seen[mode], q[mode] = torch.stack(rewards), graph.block("high").agent.q.detach().clone()
    assert seen["episode"].shape[0] > 10 and seen["episode"].abs().sum() > 0
    assert torch.equal(seen["episode"], seen["option"]) and torch.equal(q["episode"], q["option"])


def test_several_settings_run_as_one_pool_of_shards(tmp_path, capsys):
    """``--setting GPOMDP,RWR --workers 2``: four shard processes, each setting merged into
    the run folder one process gives; a switch reaches only the settings it applies to."""
    base = ["--envs", "2", "--epochs", "1", "--episodes", "2", "--eval-episodes", "1", "--no-progress",
            "--threads", "2", "--no-compile", "--runs", "3", "--seed", "4"]
    run_recipe("ship_steering_small", [*base, "--setting", "RWR", "--threads", "1", "--out", str(tmp_path / "one")])
    capsys.readouterr()
    run_recipe("ship_steering_small", [*base, "--setting", "GPOMDP,RWR", "--gpomdp-estimator", "correct",
                                       "--workers", "2", "--out", str(tmp_path / "pool")])
    printed = capsys.readouterr().out
    assert "2 setting(s) x 2 shard(s)" in printed and "GPOMDP" in printed and "final J" in printed
    pool = tmp_path / "pool"
    shards = only_run_dir_named(pool, "shards_")
    assert sorted(p.relative_to(shards).as_posix() for p in shards.glob("*/seed*")) == [
        "GPOMDP/seed4", "GPOMDP/seed6", "RWR/seed4", "RWR/seed6"]
    rwr, gpomdp = (only_run_dir_named(pool, f"ship_small_{s}_merged") for s in ("RWR", "GPOMDP"))
    assert read_metrics(rwr) == read_metrics(only_run_dir(tmp_path / "one"))
    options = {name: json.loads((folder / "config.json").read_text())["options"]["gpomdp_estimator"]
               for name, folder in [("GPOMDP", gpomdp), ("RWR", rwr)]}
    assert options == {"GPOMDP": "correct", "RWR": "2018"}  # RWR's parser would have refused it


def exit_zero_if_preloaded() -> None:
    """A pool process's target: exit 0 where the fork server had imported the recipe, from
    this checkout, and what a recipe run imports only later (this module and ``common`` do
    not import them)."""
    later = {"ship_steering_small", "scipy.stats", "torch._inductor.compile_fx", "envs.render"}
    here = Path(sys.modules["hcgl_torch"].__file__).is_relative_to(RECIPES.parent)
    raise SystemExit(0 if later <= set(sys.modules) and here else 1)


def test_pool_processes_find_the_recipe_imported():
    """The fork server takes none of its parent's ``sys.path`` (Python 3.11) and skips a name it
    cannot import; a fork that had to import the recipe itself would cost ~4 s more."""
    proc = importlib.import_module("common").pool_context("ship_steering_small").Process(target=exit_zero_if_preloaded)
    proc.start()
    proc.join(120)
    assert proc.exitcode == 0


def only_run_dir_named(out: Path, prefix: str) -> Path:
    dirs = [d for d in out.iterdir() if d.is_dir() and d.name.startswith(prefix)]
    assert len(dirs) == 1, dirs
    return dirs[0]


def test_setting_lists_and_all():
    small = importlib.import_module("ship_steering_small").make_parser()
    assert small.parse_args(["--setting", "all"]).settings == ["H_GPOMDP_PGPE", "GPOMDP", "PGPE", "REPS", "RWR"]
    args = small.parse_args(["--setting", "PGPE,H_GPOMDP_PGPE"])
    assert args.settings == ["PGPE", "H_GPOMDP_PGPE"] and args.envs is None  # each setting's own default
    assert small.parse_args(["--setting", "REPS"]).setting == "REPS"
    assert small.parse_args(["--setting", "REPS,"]).envs == 1
    # a switch that applies to one of them is kept for that one and dropped for the others
    args = small.parse_args(["--setting", "all", "--accumulator-mode", "option"])
    argv = ["--accumulator-mode", "option", "--runs", "3"]
    assert small.without_options_not_for(argv, args, "H_GPOMDP_PGPE") == argv
    assert small.without_options_not_for(argv, args, "RWR") == ["--runs", "3"]


@pytest.mark.parametrize("argv,message", [
    (["--setting", "PGPE,FOO"], "expected one of H_GPOMDP_PGPE"),
    (["--setting", "PGPE,PGPE"], "each once"),
    (["--setting", "PGPE,RWR", "--gpomdp-estimator", "correct"], "applies only to"),
    (["--set", "PGPE"], "unrecognized arguments"),  # no abbreviations: the workers rewrite full names
])
def test_bad_setting_lists_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        importlib.import_module("ship_steering_small").make_parser().parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
