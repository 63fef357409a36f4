"""Smoke tests of every recipe setting on a tiny budget, and checkpoint/resume."""

from __future__ import annotations

import csv
import importlib
import json
import sys
from pathlib import Path

import pytest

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


def test_new_folder_per_run(tmp_path):
    for _ in range(2):
        run_recipe("segway", ["--setting", "REPS", "--out", str(tmp_path), *TINY])
    assert len([d for d in tmp_path.iterdir() if d.is_dir()]) == 2


def test_resume_gives_identical_results(tmp_path):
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
    with pytest.raises(ValueError, match="envs: saved 3, now 2"):  # a resume must continue the same run
        run_recipe("ship_steering_small", [*base, "--envs", "2", "--epochs", "3", "--out", str(part),
                                           "--resume", str(folder)])


def test_compare_overlays_runs(tmp_path, capsys):
    for setting in ["REPS", "RWR"]:
        run_recipe("segway", ["--setting", setting, "--out", str(tmp_path / "runs"), *TINY])
    folders = [str(d) for d in (tmp_path / "runs").iterdir()]
    run_recipe("compare", [*folders, "-o", str(tmp_path / "fig.png"), "--markdown"])
    assert (tmp_path / "fig_J.png").exists() and (tmp_path / "fig_L.png").exists()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| segway")]
    assert len(rows) == 2 and all("| 2 x 2 | yes | 1 |" in row for row in rows), rows
