"""The recipes' defaults are their fast configuration (``recipes/cli_defaults.py``): with no
engine, worker or thread option, the masked engine where the graph runs on it (with enough
runs to repay its compile), async epochs there, one worker process per core, and each
setting's shards told the engine of the whole experiment."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

import cli_defaults  # noqa: E402


def parse(recipe: str, argv: list[str], cores: int, monkeypatch):  # noqa: ANN001, ANN201
    monkeypatch.setattr(cli_defaults, "cores", lambda: cores)
    parser = importlib.import_module(recipe).make_parser()
    return parser, parser.parse_args(argv)


@pytest.mark.parametrize(("recipe", "argv", "engine", "async_epochs"), [
    ("ship_steering_small", [], "masked", 25),
    ("ship_steering_small", ["--setting", "GPOMDP"], "masked", 25),
    ("ship_steering_small", ["--runs", "9"], "runner", 0),  # too few runs to repay the compile
    ("ship_steering_small", ["--no-compile"], "runner", 0),
    ("ship_steering_small", ["--evaluation", "deterministic"], "masked", 0),  # needs every run in step
    ("ship_steering_small", ["--low-agent", "sb3-sac"], "runner", 0),  # deep agents: the Runner only
    ("ship_steering_small", ["--engine", "runner"], "runner", 0),
    ("ship_steering_small", ["--async-epochs", "5"], "masked", 5),
    ("ship_steering_big", [], "masked", 10),
    ("ship_steering_big", ["--setting", "ghavamzadeh"], "runner", 10),  # masked runs it, slower (all chains)
    ("ship_steering_big", ["--setting", "ghavamzadeh", "--evaluation", "deterministic"], "runner", 0),
    ("ship_steering_big", ["--setting", "ghavamzadeh_dqn"], "runner", 0),
    ("ship_steering_big", ["--setting", "ghavamzadeh", "--engine", "masked"], "masked", 0),  # in step: an epoch hook
    ("segway", [], "masked", 0),  # its epochs have a hook (the high level unfreezes): every run in step
    ("segway", ["--setting", "REPS", "--runs", "4"], "runner", 0),
    ("pendulum", [], "runner", 0),  # the recipe does not say which settings run masked
])
def test_auto_engine_and_async_epochs(recipe, argv, engine, async_epochs, monkeypatch):  # noqa: ANN001
    _, ns = parse(recipe, argv, 2, monkeypatch)
    assert (ns.engine, ns.async_epochs) == (engine, async_epochs)


@pytest.mark.parametrize(("runs", "cores", "workers"), [
    (100, 2, 2), (100, 4, 4), (100, 16, 10), (30, 4, 3), (25, 4, 1), (19, 2, 1), (20, 2, 2), (4, 2, 1), (100, 1, 1),
])
def test_auto_workers_divide_the_runs_with_ten_or_more_each(runs, cores, workers, monkeypatch):  # noqa: ANN001
    _, ns = parse("ship_steering_small", ["--runs", str(runs)], cores, monkeypatch)
    assert ns.workers == workers and ns.runs % ns.workers == 0
    assert ns.threads == cores


def test_given_workers_and_threads_are_kept(monkeypatch):  # noqa: ANN001
    _, ns = parse("ship_steering_small", ["--workers", "1", "--threads", "3"], 8, monkeypatch)
    assert (ns.workers, ns.threads) == (1, 3)


def test_shards_get_the_experiments_engine_and_one_worker_each(tmp_path, monkeypatch):  # noqa: ANN001
    """``--setting all --runs 20`` on 2 cores: two 10-run shards per setting. Each shard is
    told the engine auto chose for the 20-run experiment (a shard on its own could decide
    otherwise) and ``--workers 1`` (it must not split itself again); the deep-agent setting
    and the one not run masked get the Runner."""
    from common import shard_jobs

    parser, ns = parse("ship_steering_small", ["--setting", "all", "--runs", "20", "--out", str(tmp_path)], 2,
                       monkeypatch)
    assert ns.workers == 2 and ns.engine == "auto"
    jobs, shards = shard_jobs(ns, ["--setting", "all", "--runs", "20", "--out", str(tmp_path)], parser,
                              tmp_path / "shards")
    assert len(jobs) == 2 * 5 and set(shards) == set(parser.all_settings)
    for argv, _, _ in jobs:
        value = {name: argv[len(argv) - 1 - argv[::-1].index(name) + 1] for name in
                 ("--engine", "--async-epochs", "--workers", "--runs", "--setting")}
        assert value["--engine"] == "masked" and value["--async-epochs"] == "25"
        assert value["--workers"] == "1" and value["--runs"] == "10"
        shard = parser.parse_args(argv)  # what the shard process parses: no further split
        assert (shard.engine, shard.async_epochs, shard.workers) == ("masked", 25, 1)

    _, ns = parse("ship_steering_small", ["--low-agent", "sb3-sac", "--runs", "20"], 2, monkeypatch)
    assert ns.engine == "runner"
