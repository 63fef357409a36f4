"""R runs batched in one process equal R one-run processes with seeds s, s+1, ..."""

from __future__ import annotations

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
from tests.env_steps import ShortSegway  # noqa: E402

ARGS = SimpleNamespace(gpomdp_estimator="2018", accumulator_mode="episode", heading="original")


def build(kind: str, runs: int, seed: int, envs: int = 1):
    if kind == "ship_small_H":
        env = ShipSteering(small=True, batch_size=[runs, envs], seed=seed)
        return env, small_recipe.hierarchical_graph(env, runs, ARGS)
    if kind == "ship_big_ghavamzadeh":
        env = ShipSteering(small=False, batch_size=[runs, envs], seed=seed)
        return env, big_recipe.ghavamzadeh_graph(env, runs, ARGS)
    env = ShortSegway(batch_size=[runs, envs], seed=seed)
    return env, segway_recipe.hierarchical_graph(env, runs, "H_REPS_RWR")


def curve(kind: str, runs: int, seed: int, episodes: int) -> torch.Tensor:
    env, graph = build(kind, runs, seed)
    runner = Runner(env, graph, seed=seed)
    if kind.startswith("segway"):
        graph.block("high").frozen = False
    out = []
    for _ in range(2):
        runner.learn(episodes)
        out.append(runner.evaluate(2).J)
    return torch.stack(out, 1)  # [R, 2]


@pytest.mark.parametrize("kind,episodes", [("ship_small_H", 12), ("segway_H", 4), ("ship_big_ghavamzadeh", 2)])
def test_batched_runs_equal_separate_runs(kind, episodes):
    batched = curve(kind, 3, seed=5, episodes=episodes)
    separate = torch.cat([curve(kind, 1, seed=5 + r, episodes=episodes) for r in range(3)])
    torch.testing.assert_close(batched, separate, rtol=1e-6, atol=1e-6)
    assert not torch.equal(batched[0], batched[1])  # the runs really differ


def _learn_and_evaluate(kind: str, fast: bool | None, episodes: int, eval_episodes: int) -> tuple[torch.Tensor, Runner]:
    env, graph = build(kind, 3, seed=5, envs=4 if kind == "ship_small_H" else 1)
    runner = Runner(env, graph, seed=5)
    if fast is not None:
        runner.fast_env = fast
    out = []
    for _ in range(2):
        out.append(runner.learn(episodes).J)
        out.append(runner.evaluate(eval_episodes).J)
    return torch.stack(out, 1), runner


# Ghavamzadeh's early episodes run to thousands of steps at E = 1: one learning episode per
# call and two evaluation episodes already cross many partial resets (18 episodes end, on
# different cycles for the 3 runs)
@pytest.mark.parametrize("kind,episodes,eval_episodes", [("ship_small_H", 12, 4), ("ship_big_ghavamzadeh", 1, 2)])
def test_fast_env_path_equals_torchrl_step_and_reset(kind, episodes, eval_episodes):
    """The runner's direct env.fast_step / fast_reset give the numbers of env.step / env.reset."""
    fast, runner_fast = _learn_and_evaluate(kind, None, episodes, eval_episodes)
    assert runner_fast.fast_env  # taken by default for the toolkit's envs
    slow, runner_slow = _learn_and_evaluate(kind, False, episodes, eval_episodes)
    assert torch.equal(fast, slow)
    assert runner_fast.total_cycles == runner_slow.total_cycles
    assert runner_fast.total_steps == runner_slow.total_steps


def test_fast_env_path_is_not_taken_through_a_transform():
    from torchrl.envs import RewardScaling, TransformedEnv

    env = TransformedEnv(ShipSteering(small=True, batch_size=[2, 2], seed=0), RewardScaling(0.0, 2.0))
    runner = Runner(env, small_recipe.hierarchical_graph(env, 2, ARGS), seed=0)
    assert not runner.fast_env
    plain = ShipSteering(small=True, batch_size=[2, 2], seed=0)
    want = Runner(plain, small_recipe.hierarchical_graph(plain, 2, ARGS), seed=0).evaluate(3).J
    assert torch.equal(runner.evaluate(3).J, 2 * want)  # the transform is applied (same actions)
