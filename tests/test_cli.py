"""The recipes as command-line tools: --help at once, bad input refused in one line with exit
code 2 before any folder is made, --resume FOLDER continuing a run from its saved options,
results printed at the end, safe checkpoints."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from hcgl_torch.experiment import UnsafeCheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

TINY = ["--runs", "2", "--envs", "2", "--epochs", "1", "--episodes", "2", "--eval-episodes", "2", "--no-progress",
        "--threads", "1", "--no-compile"]
SCRIPTS = ["ship_steering_small", "ship_steering_big", "segway", "pendulum", "compare", "merge_runs"]


def main(module: str, argv: list[str]) -> None:
    importlib.import_module(module).main(argv)


def run_dirs(out: Path) -> list[Path]:
    return sorted(d for d in out.iterdir() if d.is_dir()) if out.exists() else []


def refused(module: str, argv: list[str], capsys) -> str:  # noqa: ANN001
    """The one stderr line of a refused command line (exit code 2)."""
    with pytest.raises(SystemExit) as exc:
        main(module, argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# ---------------------------------------------------------------------------- --help
@pytest.mark.parametrize("script", SCRIPTS)
def test_help_answers_at_once_without_importing_torch(script):
    probe = (f"import runpy, sys; sys.argv = ['{script}.py', '--help']; sys.path.insert(0, {str(RECIPES)!r})\n"
             f"try:\n    runpy.run_path({str(RECIPES / (script + '.py'))!r}, run_name='__main__')\n"
             "except SystemExit as e:\n    print('exit', e.code, 'torch' in sys.modules)")
    started = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=ROOT)
    seconds = time.perf_counter() - started
    assert out.stdout.strip().endswith("exit 0 False"), out.stdout[-300:] + out.stderr[-500:]
    assert "examples:" in out.stdout and "usage:" in out.stdout
    assert seconds < 2.0, seconds


def test_every_option_has_help_and_its_default():
    parser = importlib.import_module("ship_steering_small").make_parser()
    text = parser.format_help()
    for action in parser._actions:
        assert action.help, action.dest
    assert "(default: 25)" in text and "(default: 0)" in text  # --epochs, --seed


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("argv,names", [
    (["--runs", "0"], "--runs"), (["--runs", "-3"], "--runs"), (["--envs", "0"], "--envs"),
    (["--epochs", "-1"], "--epochs"), (["--episodes", "0"], "--episodes"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--threads", "0"], "--threads"), (["--workers", "0"], "--workers"), (["--runs", "x"], "--runs"),
    (["--workers", "3", "--runs", "2"], "--workers 3"), (["--async-epochs", "-1"], "--async-epochs"),
    (["--async-epochs", "2", "--evaluation", "deterministic"], "--async-epochs"),
])
def test_bad_values_are_one_line_with_exit_code_2_and_no_folder(tmp_path, argv, names, capsys):
    err = refused("ship_steering_small", [*argv, "--out", str(tmp_path / "out")], capsys)
    assert names in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("module,argv", [
    ("ship_steering_small", ["--low-agent", "sb3-sac", "--engine", "masked"]),
    ("ship_steering_small", ["--low-agent", "sb3-sac", "--engine", "masked", "--workers", "2", "--runs", "2"]),
    ("ship_steering_small", ["--setting", "H_SAC_PGPE", "--engine", "masked"]),
])
def test_a_graph_the_masked_engine_cannot_run_is_refused_before_any_shard(tmp_path, module, argv, capsys):
    err = refused(module, [*argv, "--out", str(tmp_path / "out")], capsys)
    assert "--engine masked cannot run --setting" in err and "--engine runner" in err
    assert not (tmp_path / "out").exists()


def test_bad_values_exit_2_from_the_shell(tmp_path):
    out = subprocess.run([sys.executable, str(RECIPES / "segway.py"), "--episodes", "0", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip() == ("segway.py: error: argument --episodes: expected a positive integer, got 0 "
                                  "(--help lists the options)")
    assert run_dirs(tmp_path) == []


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    err = refused("segway", ["--out", str(tmp_path / "file" / "runs")], capsys)
    assert "--out" in err and "is a file" in err


@pytest.mark.parametrize("module,argv,names", [
    ("pendulum", ["--episodes", "0"], "--episodes"), ("pendulum", ["--hidden", "64", "0"], "--hidden"),
    ("compare", ["/nonexistent/run"], "no such folder"), ("merge_runs", ["/nonexistent/run"], "no such folder"),
])
def test_the_other_recipes_refuse_bad_input_in_one_line(module, argv, names, capsys):
    assert names in refused(module, argv, capsys)


# ---------------------------------------------------------------------------- --resume
def test_resume_of_what_is_not_a_run_folder_creates_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert "no such folder" in refused("ship_steering_small", ["--resume", str(tmp_path / "typo"),
                                                               "--out", str(out)], capsys)
    assert not (tmp_path / "typo").exists() and not out.exists()
    (tmp_path / "empty").mkdir()
    assert "not a run folder" in refused("ship_steering_small", ["--resume", str(tmp_path / "empty")], capsys)
    assert list((tmp_path / "empty").iterdir()) == []
    assert "not a folder" in refused("segway", ["--resume", __file__], capsys)


class Interrupted(Exception):
    pass


def interrupt_after(monkeypatch, checkpoints: int) -> None:  # noqa: ANN001
    """Make the experiment stop (as if killed) once it has written ``checkpoints`` checkpoints."""
    from hcgl_torch.experiment import Experiment

    save, count = Experiment._save_checkpoint, [0]

    def save_then_stop(self, next_epoch: int) -> None:  # noqa: ANN001
        save(self, next_epoch)
        count[0] += 1
        if count[0] == checkpoints:
            raise Interrupted

    monkeypatch.setattr(Experiment, "_save_checkpoint", save_then_stop)


def test_resume_folder_alone_reproduces_the_uninterrupted_run(tmp_path, monkeypatch, capsys):
    """Non-default options, saved in the folder: ``--resume FOLDER`` alone continues with them,
    byte for byte; another --threads and --no-progress change nothing."""
    argv = ["--setting", "REPS", "--no-rounds", "--evaluation", "deterministic", "--seed", "3",
            "--runs", "2", "--envs", "3", "--epochs", "2", "--episodes", "3", "--eval-episodes", "2", "--threads", "2",
            "--no-compile", "--no-progress"]
    main("segway", [*argv, "--out", str(tmp_path / "full")])
    with monkeypatch.context() as m:
        interrupt_after(m, 2)  # epochs 0 and 1 done, then "killed"
        with pytest.raises(Interrupted):
            main("segway", [*argv, "--out", str(tmp_path / "part")])
    (folder,) = run_dirs(tmp_path / "part")
    assert not (folder / "DONE").exists()
    capsys.readouterr()
    main("segway", ["--resume", str(folder), "--threads", "1"])
    (full,) = run_dirs(tmp_path / "full")
    assert (folder / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    assert (folder / "DONE").exists()
    printed = capsys.readouterr().out
    assert f"run folder: {folder}" in printed and "final J" in printed and "TensorBoard:" in printed

    # finished: a clear message and the results, nothing written (no new TensorBoard file)
    files = sorted(p.name for p in folder.iterdir())
    with pytest.raises(SystemExit) as exc:
        main("segway", ["--resume", str(folder)])
    assert exc.value.code == 0
    printed = capsys.readouterr().out
    assert "has finished its 2 epochs" in printed and "final J" in printed
    assert sorted(p.name for p in folder.iterdir()) == files

    # an option that differs is refused, naming only it
    err = refused("segway", ["--resume", str(folder), "--envs", "2", "--seed", "3", "--epochs", "3"],
                  capsys)
    assert "--envs (saved 3, given 2)" in err and "--seed" not in err and "--epochs" not in err
    assert "--resume" in refused("ship_steering_big", ["--resume", str(folder)], capsys)  # another recipe's folder

    # a larger --epochs extends it; the folder then says it has 3 epochs
    main("segway", ["--resume", str(folder), "--epochs", "3"])
    rows = (folder / "metrics.csv").read_text().splitlines()
    before = (full / "metrics.csv").read_text().splitlines()
    assert rows[: len(before)] == before
    assert [r.split(",")[0] for r in rows[1:]] == [str(e) for e in range(4) for _ in range(2)]
    config = json.loads((folder / "config.json").read_text())
    assert config["epochs"] == 3 and config["args"]["epochs"] == 3 and config["options"]["rounds"] is False
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main("segway", ["--resume", str(folder)])
    assert "has finished its 3 epochs" in capsys.readouterr().out
    assert "--epochs 2" in refused("segway", ["--resume", str(folder), "--epochs", "2"], capsys)


def test_resume_of_a_folder_without_saved_arguments_reads_its_fields(tmp_path, monkeypatch, capsys):
    """Folders written before config.json kept the command line: the options come from its
    fields and ``options`` (the setting without the deep agents' suffix)."""
    argv = ["--setting", "RWR", "--seed", "5", "--out", str(tmp_path), *TINY[:4], "--epochs", "2", *TINY[6:]]
    with monkeypatch.context() as m:
        interrupt_after(m, 1)
        with pytest.raises(Interrupted):
            main("segway", argv)
    (folder,) = run_dirs(tmp_path)
    config = json.loads((folder / "config.json").read_text())
    del config["args"]
    (folder / "config.json").write_text(json.dumps(config))
    parser = importlib.import_module("segway").make_parser()
    args = parser.parse_args(["--resume", str(folder)])
    assert (args.setting, args.seed, args.runs, args.envs, args.epochs, args.rounds) == ("RWR", 5, 2, 2, 2, True)
    small = importlib.import_module("ship_steering_small").make_parser()
    assert small.saved_options({"setting": "H_GPOMDP_PGPE_gpomdp_sb3-sac"})["setting"] == "H_GPOMDP_PGPE"


def test_resume_with_workers_or_several_settings_is_refused(tmp_path, capsys):
    main("segway", ["--setting", "RWR", "--out", str(tmp_path), *[a for a in TINY if a != "--no-progress"]])
    (folder,) = run_dirs(tmp_path)
    bar = capsys.readouterr().err
    assert "1/1 [" in bar and "2/2 [" not in bar  # the epoch bar counts the learning epochs, not epoch 0
    assert "--workers" in refused("segway", ["--resume", str(folder), "--workers", "2"], capsys)


# ---------------------------------------------------------------------------- checkpoints
def test_a_checkpoint_carrying_a_pickled_object_is_refused(tmp_path, monkeypatch, capsys):
    argv = ["--setting", "REPS", "--out", str(tmp_path), *TINY[:4], "--epochs", "2", *TINY[6:]]
    with monkeypatch.context() as m:
        interrupt_after(m, 1)
        with pytest.raises(Interrupted):
            main("segway", argv)
    (folder,) = run_dirs(tmp_path)
    ckpt = load_checkpoint(folder / "checkpoint.pt")  # what the experiment writes loads with weights_only
    assert isinstance(ckpt["graph"], dict)
    ckpt["payload"] = argparse.Namespace(run="code")  # any object loading would have to construct
    torch.save(ckpt, folder / "checkpoint.pt")
    with pytest.raises(UnsafeCheckpointError, match="refused, it holds objects other than tensors"):
        load_checkpoint(folder / "checkpoint.pt")
    files = sorted(p.name for p in folder.iterdir())
    err = refused("segway", ["--resume", str(folder)], capsys)
    assert "checkpoint.pt: refused" in err
    assert sorted(p.name for p in folder.iterdir()) == files  # before any TensorBoard file


# ---------------------------------------------------------------------------- outputs
@pytest.mark.parametrize("agent,episodes,scalars", [("sb3-sac", 4, {"actor_loss", "critic_loss", "ent_coef"}),
                                                    ("torchrl-sac", 10, {"loss_actor", "loss_qvalue", "alpha"})])
def test_deep_agents_log_their_fit_scalars_under_the_block_name(tmp_path, capsys, agent, episodes, scalars):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    main("ship_steering_small", ["--low-agent", agent, "--out", str(tmp_path), *TINY[:6], "--episodes", str(episodes),
                                 *TINY[8:]])  # > 100 transitions in a run: past SAC's warm-up
    (folder,) = run_dirs(tmp_path)
    (events,) = folder.glob("events.out.tfevents.*")  # the run's one TensorBoard file
    acc = EventAccumulator(str(events))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {f"low/fit/{s}" for s in scalars} <= tags, sorted(tags)
    assert [e.step for e in acc.Scalars(f"low/fit/{sorted(scalars)[0]}")] == [1]  # learning epoch 1
    printed = capsys.readouterr().out.splitlines()[-3:]
    assert printed[0] == f"run folder: {folder}" and "final J" in printed[1]
    assert printed[2].startswith("TensorBoard: ") and printed[2].endswith(f"--logdir {folder}")


def test_plots_clip_the_bands_and_count_the_runs(tmp_path, monkeypatch):
    import matplotlib.axes

    from hcgl_torch.experiment import plot_curves

    bands, legends, ticks = [], [], []
    fill, legend = matplotlib.axes.Axes.fill_between, matplotlib.axes.Axes.legend

    def record_fill(self, x, lo, hi, **kw):  # noqa: ANN001, ANN202
        bands.append((torch.as_tensor(lo), torch.as_tensor(hi)))
        return fill(self, x, lo, hi, **kw)

    def record_legend(self, *args, **kw):  # noqa: ANN001, ANN202
        legends.append(kw.get("title"))
        self.figure.canvas.draw()
        ticks.append([t for t in self.get_xticks() if 0 <= t <= 2])
        return legend(self, *args, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "fill_between", record_fill)
    monkeypatch.setattr(matplotlib.axes.Axes, "legend", record_legend)
    summary = {"epochs": [0, 1, 2], "runs": 2, "J_mean": [-99.0, -80.0, -60.0], "J_ci": [10.0, 5.0, 70.0],
               "L_mean": [10.0, 20.0, 30.0], "L_ci": [15.0, 1.0, 1.0], "J_range": [-100.0, 0.0], "L_range": [0, 5000]}
    plot_curves({"H": summary}, tmp_path)
    (j_lo, j_hi), (l_lo, l_hi) = bands
    assert j_lo.tolist() == [-100.0, -85.0, -100.0] and j_hi.tolist() == [-89.0, -75.0, 0.0]
    assert l_lo.tolist() == [0.0, 19.0, 29.0]
    assert legends == ["mean ± 95% CI, n = 2 runs"] * 2
    assert all(float(t).is_integer() for tk in ticks for t in tk)
    assert (tmp_path / "J.png").exists() and (tmp_path / "L.png").exists()


def test_graph_diagram_without_graphviz_writes_svg_and_png(tmp_path, monkeypatch):
    import shutil

    ship = importlib.import_module("ship_steering_small")
    monkeypatch.setattr(shutil, "which", lambda name: None)
    env = ship.ShipSteering(small=True, batch_size=[2, 2])
    graph = ship.hierarchical_graph(env, 2, ship.make_parser().parse_args([]))
    written = graph.render(tmp_path / "graph")
    assert sorted(p.suffix for p in written) == [".dot", ".png", ".svg"]
    svg = (tmp_path / "graph.svg").read_text()
    assert svg.lstrip().startswith("<?xml") and "setpoint" in svg and "low.alarm" in svg


def test_gymnasium_ids_need_the_import_or_the_module_prefix(tmp_path):
    probe = ("import gymnasium\n"
             "try:\n    gymnasium.make('hcgl/ShipSteering-v0')\n"
             "except gymnasium.error.NamespaceNotFound:\n    print('not found without the import')\n"
             "env = gymnasium.make('envs:hcgl/SegwayLinearMotion-v0')\n"
             "print(env.spec.id, env.spec.max_episode_steps, env.reset(seed=0)[0].shape)\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.stdout.splitlines() == ["not found without the import", "hcgl/SegwayLinearMotion-v0 1500 (4,)"], \
        out.stdout + out.stderr[-800:]
