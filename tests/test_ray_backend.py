"""--backend ray: seed shards as Ray tasks on a local instance (127.0.0.1, 2 CPUs), a killed
worker's shard resumed from its checkpoint, and sweeps (recipes/sweep.py)."""

from __future__ import annotations

import csv
import importlib
import json
import sys
from pathlib import Path

import pytest
import torch

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

ray_backend = importlib.import_module("ray_backend")

# one Ray instance per module, on one pytest worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("ray")

BASE = ["--setting", "PGPE", "--runs", "4", "--envs", "2", "--epochs", "2", "--episodes", "4", "--eval-episodes", "2",
        "--no-compile", "--no-progress", "--seed", "3"]
TINY = [*BASE, "--workers", "2", "--threads", "2"]  # two shards of one thread: seeds 3-4 and 5-6
TIMING = ("wall_clock_s", "core_seconds")


@pytest.fixture(scope="module")
def ray_instance():
    import ray  # imported before connect, as torchrl does in a recipe

    assert ray_backend.connect(None, num_cpus=2)  # a fresh local instance, started here
    address = ray.get_runtime_context().gcs_address
    assert address.startswith("127.0.0.1:"), address  # the node address: loopback
    yield ray
    ray.shutdown()


def run(module: str, argv: list[str]):
    return importlib.import_module(module).main(argv)


def only(folder: Path, prefix: str) -> Path:
    found = [d for d in folder.iterdir() if d.is_dir() and d.name.startswith(prefix)]
    assert len(found) == 1, found
    return found[0]


def test_ray_backend_gives_the_local_backends_folders_after_a_killed_worker(ray_instance, tmp_path, monkeypatch,
                                                                          capsys):
    """The same shards on the local pool and as Ray tasks: the same merged folder and shard
    layout. On Ray the shard with seeds 5-6 SIGKILLs its own worker after the checkpoint
    before epoch 2, on its first attempt; Ray runs the task again, which resumes the folder,
    so the merged numbers are still the uninterrupted local run's. The driver's one progress
    bar counts both shards' epochs to the end."""
    run("ship_steering_small", [*TINY, "--out", str(tmp_path / "local")])
    monkeypatch.setenv(ray_backend.KILL_ENV, "5:2")
    capsys.readouterr()
    run("ship_steering_small", [*(a for a in TINY if a != "--no-progress"), "--backend", "ray", "--out",
                                str(tmp_path / "ray")])
    states = capsys.readouterr().err.split("\r")  # tqdm's states of the bar
    assert any("2 shard(s) on Ray: 100%" in s and "6/6 " in s for s in states), states[-3:]
    local, merged = (only(tmp_path / k, "ship_small_PGPE_merged") for k in ("local", "ray"))
    assert (merged / "metrics.csv").read_text() == (local / "metrics.csv").read_text()
    assert len((merged / "metrics.csv").read_text().splitlines()) == 1 + 3 * 4
    got, want = (json.loads((f / "summary.json").read_text()) for f in (merged, local))
    assert {k: v for k, v in got.items() if k not in TIMING} == {k: v for k, v in want.items() if k not in TIMING}
    for name in ("J.png", "L.png", "config.json"):
        assert (merged / name).exists()
    # the shards where the local pool puts them: a log and a run folder with its TensorBoard events each
    shards, local_shards = (only(tmp_path / k, "shards_") for k in ("ray", "local"))
    assert sorted(d.name for d in shards.iterdir()) == sorted(d.name for d in local_shards.iterdir()) == \
        ["seed3", "seed5"]
    for seed in ("seed3", "seed5"):
        (run_dir,) = [d for d in (shards / seed).iterdir() if d.is_dir()]
        assert list(run_dir.glob("events.out.tfevents.*")) and (run_dir / "DONE").exists()
    log = (shards / "seed5" / "log.txt").read_text()
    killed = log.index(f"{ray_backend.KILL_ENV}: killing worker")
    assert log.index("worker lost: resuming", killed) > killed  # the first attempt's log is kept
    assert "killing" not in (shards / "seed3" / "log.txt").read_text()  # an uninterrupted Ray shard


def test_sweep_runs_every_grid_point_and_compares_them(ray_instance, tmp_path, capsys):
    rows = run("sweep", ["ship_steering_small", "--grid", "pgpe-step=0.5,3", "--out", str(tmp_path), "--no-progress",
                         "--", *BASE, "--episodes", "20", "--epochs", "1", "--threads", "1"])  # one PGPE fit
    sweep = only(tmp_path, "sweep_ship_steering_small")
    assert [(r["point"], r["setting"], r["runs"]) for r in rows] == [("pgpe-step=0.5", "PGPE", 4),
                                                                     ("pgpe-step=3", "PGPE", 4)]
    table = list(csv.DictReader(open(sweep / "sweep.csv")))
    assert [r["point"] for r in table] == ["pgpe-step=0.5", "pgpe-step=3"]
    # the step size reaches the agent: the same draws, other PGPE parameters after its fits
    learned = [torch.load(Path(r["folder"]) / "checkpoint.pt", weights_only=False)["graph"] for r in rows]
    assert learned[0].keys() == learned[1].keys()
    assert not all(torch.equal(learned[0][k], learned[1][k]) for k in learned[0] if torch.is_tensor(learned[0][k]))
    for r in rows:
        config = json.loads((Path(r["folder"]) / "config.json").read_text())
        assert config["options"]["pgpe_step"] == float(r["point"].split("=")[1])
        assert Path(r["folder"]).parent.parent == sweep  # one shard: its run folder moved to the point's folder
    assert (sweep / "compare_J.png").exists() and (sweep / "sweep.md").exists()
    printed = capsys.readouterr().out
    assert "| pgpe-step=3 | PGPE | 4 | 1 |" in printed and "pgpe-step=0.5 " in printed


@pytest.mark.parametrize("grid,message", [
    (["--grid", "no-such-option=1,2"], "grid point no-such-option=1: unrecognized arguments: --no-such-option 1"),
    (["--grid", "pgpe-step=1,x"], "grid point pgpe-step=x: argument --pgpe-step"),
    (["--grid", "pgpe-step=1,-1"], "grid point pgpe-step=-1: argument --pgpe-step: expected a positive number"),
    (["--grid", "pgpe-step="], "expected OPTION=VALUE1,VALUE2"),
])
def test_sweep_refuses_a_bad_grid_before_anything_runs(grid, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        run("sweep", ["ship_steering_small", *grid, "--out", str(tmp_path / "sweeps"), "--", "--setting", "PGPE"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "sweeps").exists()


def test_sweep_refuses_an_option_that_does_not_apply(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        run("sweep", ["ship_steering_small", "--grid", "pgpe-step=1,2", "--out", str(tmp_path), "--",
                      "--setting", "REPS"])
    assert exc.value.code == 2
    assert "--pgpe-step 1.0 applies only to --setting PGPE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run("sweep", ["ship_steering_small", "--grid", "pgpe-step=1", "--", "--out", str(tmp_path)])
    assert "--out is the sweep's to set" in capsys.readouterr().err


def test_the_readme_sweep_is_a_valid_grid():
    """The README's sweep command names options the recipe has, for the settings they apply to."""
    import shlex

    text = (RECIPES.parent / "README.md").read_text().replace("\\\n", " ")
    (line,) = [ln for ln in text.splitlines() if "recipes/sweep.py ship_steering_small --grid" in ln]
    sweep = importlib.import_module("sweep")
    args, recipe_argv = sweep.parse(shlex.split(line.split("recipes/sweep.py", 1)[1]))
    assert [label for label, _ in args.points] == ["pgpe-step=0.5", "pgpe-step=1.5", "pgpe-step=4.5"]
    parser = importlib.import_module(args.recipe).make_parser()
    for _, options in args.points:
        point = sweep.check_point(parser, [*recipe_argv, *options])
        assert (point.setting, point.runs) == ("PGPE", 100)
    assert parser.get_default("pgpe_step") == 1.5  # the paper's


def test_a_folder_the_driver_does_not_see_is_written_from_the_task(tmp_path):
    """Without shared storage: the task's run folder (all but its checkpoint) and log, handed
    back, land under the same paths on the driver; a folder it sees is left as it is."""
    folder, log = tmp_path / "node" / "shards" / "seed0" / "run", tmp_path / "node" / "shards" / "seed0" / "log.txt"
    result = {"folder": str(folder), "files": {"config.json": b"{}", "sub/events": b"tb"}, "log": b"shard log"}
    assert ray_backend._received(result, log) == folder
    assert (folder / "config.json").read_bytes() == b"{}" and (folder / "sub" / "events").read_bytes() == b"tb"
    assert log.read_bytes() == b"shard log"
    (folder / "config.json").write_text('{"seen": 1}')
    ray_backend._received(result, log)
    assert (folder / "config.json").read_text() == '{"seen": 1}'
    assert importlib.import_module("sweep").folder_name("--episodes 50 --pgpe-step 2") == "episodes_50_pgpe-step_2"


def test_an_address_where_no_cluster_answers_is_refused_before_any_folder(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        run("ship_steering_small", [*TINY, "--backend", "ray", "--ray-address", "127.0.0.1:1", "--out",
                                    str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "--ray-address 127.0.0.1:1: nothing answers there" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
