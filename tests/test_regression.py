"""Regression: every paper setting, at a budget with a few fits per agent, gives the recorded
``metrics.csv`` (``tests/regression/``), bitwise on the event-driven Runner (eager), and to
float rounding on the masked engine (eager), which computes the same cycle in another way.

A change that moves these numbers on purpose records them again, and says why in its commit:

    HCGL_RECORD_REGRESSION=1 .venv/bin/python -m pytest tests/test_regression.py -p no:randomly
"""

from __future__ import annotations

import csv
import importlib
import os
import shutil
import sys
from pathlib import Path

import pytest

from hcgl_torch.experiment import load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
RECORDED = ROOT / "tests" / "regression"
if str(ROOT / "recipes") not in sys.path:
    sys.path.insert(0, str(ROOT / "recipes"))

COMMON = ["--runs", "2", "--epochs", "2", "--eval-episodes", "2", "--threads", "1", "--workers", "1",
          "--no-compile", "--no-progress", "--async-epochs", "0"]
# per setting: enough learning episodes for a fit or more of every learning block (ship small
# H: high every 20 episodes, low every 10 sub-episodes; flat GPOMDP every 40, PGPE/REPS/RWR
# every 20; Ghavamzadeh: Q(lambda) every step; Segway: flat every 25, H high every 50 once
# unfrozen, low every 25), but ship big H's high level (every 80 episodes of up to 5,000 steps:
# a minute) and Ghavamzadeh's chains (every 50 of their sub-episodes) only collect
CASES = {
    ("ship_steering_small", "H_GPOMDP_PGPE"): ["--envs", "2", "--episodes", "20"],
    ("ship_steering_small", "GPOMDP"): ["--episodes", "40"],
    ("ship_steering_small", "PGPE"): ["--episodes", "20"],
    ("ship_steering_small", "REPS"): ["--episodes", "20"],
    ("ship_steering_small", "RWR"): ["--episodes", "20"],
    ("ship_steering_big", "H_GPOMDP_PGPE"): ["--envs", "2", "--episodes", "10", "--epochs", "1"],
    ("ship_steering_big", "ghavamzadeh"): ["--envs", "2", "--episodes", "4", "--epochs", "1"],
    ("segway", "H_RWR_RWR"): ["--envs", "25", "--episodes", "50", "--high-frozen-epochs", "0", "--epochs", "1"],
    ("segway", "H_REPS_RWR"): ["--envs", "25", "--episodes", "50", "--high-frozen-epochs", "0", "--epochs", "1"],
    ("segway", "REPS"): ["--envs", "25", "--episodes", "25"],
    ("segway", "RWR"): ["--envs", "25", "--episodes", "25"],
}
# how many learning blocks only collect at these budgets (the others fit in every run)
NO_FIT = {("ship_steering_big", "H_GPOMDP_PGPE"): 1, ("ship_steering_big", "ghavamzadeh"): 2}
# the long eager masked runs are slow tests
SLOW_MASKED = {("ship_steering_big", "H_GPOMDP_PGPE"), ("ship_steering_big", "ghavamzadeh"), ("segway", "H_RWR_RWR"),
               ("segway", "H_REPS_RWR")}
MASKED = [pytest.param(case, marks=[pytest.mark.slow] if case in SLOW_MASKED else []) for case in CASES]
RECORD = os.environ.get("HCGL_RECORD_REGRESSION") == "1"


def run(case: tuple[str, str], out: Path, engine: str) -> tuple[list[dict[str, str]], dict[str, list[int]]]:
    """The run folder's metrics rows, and each learning block's fits per run."""
    recipe, setting = case
    argv = ["--setting", setting, *COMMON, *CASES[case], "--engine", engine, "--out", str(out)]
    importlib.import_module(recipe).main(argv)
    (folder,) = [d for d in out.iterdir() if d.is_dir()]
    rows = list(csv.DictReader(open(folder / "metrics.csv")))
    if RECORD and engine == "runner":
        shutil.copy(folder / "metrics.csv", recorded_path(case))
    graph = load_checkpoint(folder / "checkpoint.pt")["graph"]
    fits = {k: v.tolist() for k, v in graph.items() if k.endswith("n_fits")}
    return rows, fits


def recorded_path(case: tuple[str, str]) -> Path:
    return RECORDED / f"{case[0]}_{case[1]}.csv"


def recorded(case: tuple[str, str]) -> list[dict[str, str]]:
    return list(csv.DictReader(open(recorded_path(case))))


@pytest.mark.parametrize("case", list(CASES), ids=lambda c: f"{c[0]}-{c[1]}")
def test_runner_gives_the_recorded_metrics_bitwise(case, tmp_path):  # noqa: ANN001
    rows, fits = run(case, tmp_path, "runner")
    assert rows == recorded(case)
    fitted = sum(min(per_run) > 0 for per_run in fits.values())
    assert fits and fitted == len(fits) - NO_FIT.get(case, 0), fits


@pytest.mark.parametrize("case", MASKED, ids=lambda c: f"{c[0]}-{c[1]}")
def test_masked_engine_gives_the_recorded_metrics(case, tmp_path):  # noqa: ANN001
    if RECORD:
        pytest.skip("recording the Runner's numbers")
    (rows, _), want = run(case, tmp_path, "masked"), recorded(case)
    assert [(r["epoch"], r["run"]) for r in rows] == [(r["epoch"], r["run"]) for r in want]
    for got, exp in zip(rows, want):
        assert float(got["J"]) == pytest.approx(float(exp["J"]), rel=1e-5, abs=1e-4), (got, exp)
        assert float(got["L"]) == pytest.approx(float(exp["L"]), rel=1e-5), (got, exp)
