"""Runs going through their epochs on their own (``Runner.run_epochs``, ``--async-epochs``)
give each run the numbers of the in-step protocol (learn, evaluate, learn, ...), in fewer
cycles: exactly the cycles of the slowest run."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recipes"))

import segway as segway_recipe  # noqa: E402
import ship_steering_big as big_recipe  # noqa: E402
import ship_steering_small as small_recipe  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch import Runner  # noqa: E402
from hcgl_torch.experiment import read_metrics  # noqa: E402
from tests.env_steps import ShortSegway  # noqa: E402

ARGS = SimpleNamespace(gpomdp_estimator="2018", accumulator_mode="episode", heading="original", setting="PGPE")
EPOCHS, EVAL = [0, 1, 2], 1
# learning episodes per epoch: enough for a few fits (ship H low level: every 10; PGPE: 20)
EPISODES = {"ship_small_H": 12, "ship_small_PGPE": 20, "segway_H": 4, "ship_big_ghavamzadeh": 2}


def build(kind: str):
    """env, graph, rounds, before_epoch hook, learn callback of a tiny [3, 2] setting."""
    if kind == "ship_small_H":
        env = ShipSteering(small=True, batch_size=[3, 2], seed=3)
        return env, small_recipe.hierarchical_graph(env, 3, ARGS), False, None, None
    if kind == "ship_small_PGPE":
        env = ShipSteering(small=True, batch_size=[3, 2], seed=3)
        return env, small_recipe.flat_graph(env, 3, ARGS), False, None, None
    if kind == "ship_big_ghavamzadeh":
        env = ShipSteering(small=False, batch_size=[3, 2], seed=3)
        schedule = big_recipe.EpsilonSchedule(3, EPISODES[kind], hold_epochs=0)  # decays from epoch 1
        return env, big_recipe.ghavamzadeh_graph(env, 3, ARGS), False, schedule.before_epoch, schedule.on_cycle
    env = ShortSegway(batch_size=[3, 4], seed=3)  # one learning round of 4 per epoch
    graph = segway_recipe.hierarchical_graph(env, 3, "H_REPS_RWR")
    graph.block("high").episodes_per_fit = 2  # so that the tiny budget fits it (the recipe: 50)

    def unfreeze(epoch, graph, runs):  # the recipe's hook: frozen in learning epoch 1
        graph.block("high").set_frozen(epoch <= 1, runs)

    return env, graph, True, unfreeze, None


def in_step(kind: str) -> tuple[torch.Tensor, Runner]:
    env, graph, rounds, hook, callback = build(kind)
    runner = Runner(env, graph, seed=3, rounds=rounds)
    out = []
    for epoch in EPOCHS:
        if epoch > 0:
            if hook is not None:
                hook(epoch, graph, torch.ones(3, dtype=torch.bool))
            runner.learn(EPISODES[kind], callback=callback)
        st = runner.evaluate(EVAL)
        out.append(torch.stack([st.J, st.L], 1))
    return torch.stack(out, 1), runner  # [R, epochs, (J, L)]


def on_their_own(kind: str) -> tuple[torch.Tensor, Runner]:
    env, graph, rounds, hook, callback = build(kind)
    runner = Runner(env, graph, seed=3, rounds=rounds)
    stats = runner.run_epochs(EPOCHS, EPISODES[kind], EVAL, before_epoch=hook, callback=callback)
    return torch.stack([torch.stack([s.J, s.L], 1) for s in stats], 1), runner


@pytest.mark.parametrize("kind", ["ship_small_H", "ship_small_PGPE", "segway_H", "ship_big_ghavamzadeh"])
def test_async_epochs_give_every_run_its_in_step_numbers(kind):
    want, sync = in_step(kind)
    got, desync = on_their_own(kind)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
    assert not torch.equal(want[0], want[1])  # the runs really differ
    # the same episodes were played: each run's own cycles and steps are those of the in-step runner
    assert torch.equal(desync.run_cycles, sync.run_cycles)
    assert desync.total_steps == sync.total_steps
    # and nothing waits: the loop lasts as long as the slowest run
    assert desync.total_cycles == int(desync.run_cycles.max()) <= sync.total_cycles
    assert desync.epoch == sync.epoch == len(EPOCHS)
    for block in sync.graph.learning_blocks:
        assert torch.equal(desync.graph.block(block.name).n_fits, block.n_fits)
    if kind == "segway_H":  # frozen in learning epoch 1 (4 episodes), fits of 2 episodes in epoch 2 only
        fits = sync.graph.block("high").n_fits
        assert bool((fits >= 1).all()) and bool((fits <= 2).all()), fits


def run_recipe(args: list[str]) -> None:
    importlib.import_module("ship_steering_small").main(args)


def test_async_epochs_resume_and_checkpoint_every_k(tmp_path):
    base = ["--setting", "H_GPOMDP_PGPE", "--runs", "2", "--envs", "2", "--episodes", "4", "--eval-episodes", "2",
            "--no-progress", "--threads", "1", "--no-compile", "--seed", "1", "--async-epochs", "2"]
    run_recipe([*base, "--epochs", "3", "--out", str(tmp_path / "whole")])
    whole = next((tmp_path / "whole").iterdir())
    run_recipe([*base, "--epochs", "1", "--out", str(tmp_path / "part")])
    part = next((tmp_path / "part").iterdir())
    assert torch.load(part / "checkpoint.pt", weights_only=False)["next_epoch"] == 2  # epochs 0-1 together
    run_recipe([*base, "--epochs", "3", "--out", str(tmp_path / "part"), "--resume", str(part)])
    assert read_metrics(part) == read_metrics(whole)
    in_step_run = tmp_path / "in_step"
    run_recipe([*base[:-2], "--epochs", "3", "--out", str(in_step_run)])
    got = torch.tensor([m[2:] for m in read_metrics(whole)])
    want = torch.tensor([m[2:] for m in read_metrics(next(in_step_run.iterdir()))])
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_async_epochs_refuse_deterministic_evaluation(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # the recipe's command line refuses it
        run_recipe(["--runs", "2", "--envs", "2", "--epochs", "1", "--episodes", "2", "--eval-episodes", "1",
                    "--no-progress", "--threads", "1", "--no-compile", "--async-epochs", "2",
                    "--evaluation", "deterministic", "--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and "--async-epochs needs --evaluation stochastic" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())  # no empty run folder left
