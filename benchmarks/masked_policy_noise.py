"""Ship small H's high level (masked GPOMDP): policy noise for the emitting elements only, or for all.

    python benchmarks/masked_policy_noise.py [--batch 50 10] [--repeats 6]

Two MaskedRunners of the ship-small H graph (one thread, AOT, the reset pass on every cycle
with the state in place: the recipe's ``--masked-reset-pass every-cycle``), equal but for
the high level's ``act``:

* ``every element``: ``policy.sample`` draws the Gaussian noise of all R x E elements on
  every pass (float64 Box-Muller), and the engine keeps the emitting elements' actions;
* ``emitting elements``: :meth:`~hcgl_torch.masked.gpomdp.MaskedGPOMDP.act` as shipped,
  which draws only the emitting elements' rows (:func:`~hcgl_torch.masked.agents.normal_where`:
  none, at most ``START_DRAWS``, or the full draw).

Each runner plays ``run_epochs`` over epochs 0-2 (untimed: packages compiled or loaded, the
runs brought to training's episode lengths), then they alternate ``learn(20)`` calls.
Prints the median µs per cycle of each over ``--repeats`` alternations and the speed-up.
Both play the same numbers (``tests/test_masked_engine.py``:
``test_gpomdp_act_draws_the_emitting_elements_as_the_policy``), so the J printed agree up
to the compiled kernels' rounding.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.masked import MaskedRunner  # noqa: E402
from hcgl_torch.masked.gpomdp import MaskedGPOMDP  # noqa: E402


def act_every_element(self: MaskedGPOMDP, st: dict, obs: torch.Tensor, mask: torch.Tensor, rng) -> torch.Tensor:  # noqa: ANN001
    """The act before the change: the policy's full draw."""
    a = self.agent
    return a.policy.sample(obs, rng, a.deterministic, mask.any(1), weights=st["W"], std=st["std"])


def make_runner(R: int, E: int) -> MaskedRunner:
    env = ShipSteering(small=True, batch_size=[R, E], seed=50)
    graph = small.hierarchical_graph(env, R, small.make_parser().parse_args([]))
    return MaskedRunner(env, graph, seed=50, compile="aot", skip_idle_resets=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=(50, 10), metavar=("RUNS", "ENVS"))
    p.add_argument("--repeats", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(1)
    R, E = args.batch
    shipped = MaskedGPOMDP.act
    runners = {}
    for name, act in (("every element", act_every_element), ("emitting elements", shipped)):
        MaskedGPOMDP.act = act  # read when the runner's cycles are traced, in its first calls
        try:
            runner = runners[name] = make_runner(R, E)
            runner.run_epochs(list(range(3)), 20, 5)
            runner.learn(5)  # learn's own variant (one phase)
        finally:
            MaskedGPOMDP.act = shipped
        if runner._aot.failed:
            raise SystemExit("the AOT compile failed: the numbers would be the fallback's")
    times: dict[str, list[float]] = {name: [] for name in runners}
    last_j: dict[str, float] = {}
    for _ in range(args.repeats):
        for name, runner in runners.items():
            c0, t = runner.total_cycles, time.perf_counter()
            last_j[name] = float(runner.learn(20).J.mean())
            times[name].append((time.perf_counter() - t) / max(runner.total_cycles - c0, 1) * 1e6)
    base = statistics.median(times["every element"])
    for name, v in times.items():
        med = statistics.median(v)
        print(f"H {R}x{E} {name:18s}: median {med:7,.0f} µs per cycle ({base / med:.2f}x)  "
              f"{[round(x) for x in v]}  last J {last_j[name]:.4f}")


if __name__ == "__main__":
    main()
