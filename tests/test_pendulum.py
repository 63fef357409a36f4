"""recipes/pendulum.py as a recipe (run folder, resume, agents of both libraries) and the env it
runs on, envs.gym_runs.GymRunsEnv (gymnasium copies with a run dimension)."""

from __future__ import annotations

import csv
import importlib
import json
import sys
from pathlib import Path

import pytest
import torch

from envs.gym_runs import GymRunsEnv
from hcgl_torch.experiment import read_metrics

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

pendulum = importlib.import_module("pendulum")
TINY = ["--runs", "2", "--epochs", "1", "--episodes", "1", "--eval-episodes", "1", "--no-progress", "--threads", "1"]
AVAILABLE = list(pendulum.AGENTS)


def only_run_dir(out: Path) -> Path:
    dirs = [d for d in out.iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def refused(argv: list[str], capsys) -> str:  # noqa: ANN001
    with pytest.raises(SystemExit) as exc:
        pendulum.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# ---------------------------------------------------------------------------- the env
def test_run_r_of_a_batched_env_is_the_env_seeded_seed_plus_r():
    batched = GymRunsEnv("Pendulum-v1", runs=3, envs=2, seed=4)
    alone = GymRunsEnv("Pendulum-v1", runs=1, envs=2, seed=6)
    a, b = batched.reset(), alone.reset()
    assert a.batch_size == (3, 2) and batched.horizon == 200
    torch.testing.assert_close(a["observation"][2], b["observation"][0], rtol=0, atol=0)
    action = torch.linspace(-2, 2, 6).reshape(3, 2, 1)
    a["action"], b["action"] = action, action[2:]
    torch.testing.assert_close(batched.fast_step(a)["observation"][2], alone.fast_step(b)["observation"][0])
    assert not torch.equal(a["observation"][0], a["observation"][1])  # runs differ


def test_partial_reset_and_generator_state():
    env = GymRunsEnv("Pendulum-v1", runs=2, envs=1, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(2, 1, 1)
    stepped = env.step(td)["next"]
    state = env.rng.state_dict()
    mask = torch.tensor([[True], [False]])
    again = env.fast_reset(mask)
    assert not torch.equal(again["observation"][0], stepped["observation"][0])
    assert torch.equal(again["observation"][1], stepped["observation"][1])  # not reset: unchanged
    env.rng.load_state_dict(state)  # the same generator state draws the same start
    assert torch.equal(env.fast_reset(mask)["observation"][0], again["observation"][0])
    reset = stepped.clone()
    reset.set("_reset", mask.unsqueeze(-1))
    assert not bool(env.reset(reset)["done"][0])  # TorchRL's partial reset


# ---------------------------------------------------------------------------- the command line
def test_every_torchrl_agent_of_the_recipe_is_one_torchrl_agent_has():
    from hcgl_torch.agents.torchrl_agents import ALGORITHMS

    offered = {a.split("-")[1].upper() for a in pendulum.AGENTS if a.startswith("torchrl-")}
    assert offered == {"SAC", "TD3", "PPO"} and offered <= set(ALGORITHMS)


@pytest.mark.parametrize("argv,names", [
    (["--engine", "masked"], "--engine masked cannot run"), (["--agent", "sb3-dqn"], "expected one of"),
    (["--hidden", "64", "0"], "--hidden"), (["--episodes", "0"], "--episodes"),
])
def test_bad_options_are_one_line(argv, names, capsys, tmp_path):
    assert names in refused([*argv, "--out", str(tmp_path / "out")], capsys)
    assert not (tmp_path / "out").exists()


def test_defaults_per_agent():
    parser = pendulum.make_parser()
    sac, ppo = pendulum.parse(parser, ["--agent", "sb3-sac"]), pendulum.parse(parser, ["--setting", "torchrl-ppo"])
    assert (sac.runs, sac.envs, sac.episodes, sac.epochs, sac.evaluation) == (10, 1, 10, 10, "deterministic")
    assert sac.epochs * sac.episodes * pendulum.EPISODE_STEPS == 20_000
    assert (ppo.envs, ppo.episodes) == (4, 48) and ppo.episodes % pendulum.PPO_EPISODES_PER_FIT == 0


# ---------------------------------------------------------------------------- the recipe
@pytest.mark.parametrize("agent", AVAILABLE)
def test_each_agent_writes_a_run_folder(tmp_path, agent):
    pendulum.main(["--agent", agent, "--out", str(tmp_path), *TINY])
    folder = only_run_dir(tmp_path)
    for name in ["config.json", "metrics.csv", "summary.json", "J.png", "L.png", "graph.dot", "checkpoint.pt", "DONE"]:
        assert (folder / name).exists(), name
    assert list(folder.glob("events.out.tfevents.*"))
    config = json.loads((folder / "config.json").read_text())
    assert config["setting"] == agent and config["batch_size"] == [2, 4 if agent.endswith("ppo") else 1]
    rows = list(csv.DictReader(open(folder / "metrics.csv")))
    assert [(r["epoch"], r["run"]) for r in rows] == [("0", "0"), ("0", "1"), ("1", "0"), ("1", "1")]
    assert all(pendulum.J_RANGE[0] <= float(r["J"]) <= 0 and float(r["L"]) == 200 for r in rows)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["epochs"] == [0, 1] and summary["runs"] == 2 and len(summary["J_ci"]) == 2
    if agent.endswith("sac"):  # past its 100 warm-up steps: the losses, under the block's name
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(folder))
        events.Reload()
        losses = [t for t in events.Tags()["scalars"] if t.startswith("pendulum/fit/") and "loss" in t]
        assert len(losses) >= 2, events.Tags()["scalars"]


RESUMED = [pytest.param(a, marks=[pytest.mark.slow] if a.endswith("ppo") else []) for a in AVAILABLE
           if a in ("sb3-sac", "torchrl-sac", "sb3-ppo", "torchrl-ppo")]


@pytest.mark.parametrize("agent", RESUMED)
def test_resume_gives_identical_results(tmp_path, agent):
    """Networks, optimisers, replay buffers, generators (gSDE's noise too) and the env's copies
    come back from the checkpoint: the resumed run is the uninterrupted one. PPO: one fit per
    epoch (24 episodes, ~10 s a run)."""
    episodes = str(pendulum.PPO_EPISODES_PER_FIT) if agent.endswith("ppo") else "1"
    base = ["--agent", agent, "--runs", "1", "--episodes", episodes, "--eval-episodes", "1", "--no-progress",
            "--threads", "1"]
    full, part = tmp_path / "full", tmp_path / "part"
    pendulum.main([*base, "--epochs", "2", "--out", str(full)])
    pendulum.main([*base, "--epochs", "1", "--out", str(part)])
    folder = only_run_dir(part)
    pendulum.main([*base, "--epochs", "2", "--resume", str(folder)])
    assert read_metrics(folder) == read_metrics(only_run_dir(full))
    assert len(read_metrics(folder)) == 3


def test_run_r_of_the_recipe_equals_a_one_run_recipe_seeded_seed_plus_r(tmp_path):
    base = ["--agent", "sb3-sac", "--epochs", "1", "--episodes", "1", "--eval-episodes", "1", "--no-progress",
            "--threads", "1"]
    pendulum.main([*base, "--runs", "2", "--seed", "3", "--out", str(tmp_path / "two")])
    pendulum.main([*base, "--runs", "1", "--seed", "4", "--out", str(tmp_path / "one")])
    two, one = read_metrics(only_run_dir(tmp_path / "two")), read_metrics(only_run_dir(tmp_path / "one"))
    assert [m[2:] for m in two if m[1] == 1] == [m[2:] for m in one]
