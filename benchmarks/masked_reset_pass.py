"""The masked cycle's reset pass behind ``torch.cond`` or on every cycle, state out of or in place.

    python benchmarks/masked_reset_pass.py [--setting H|GPOMDP|PGPE|REPS|RWR] [--batch 50 5] [--repeats 8]
    python benchmarks/masked_reset_pass.py --big [--batch 50 50] [--repeats 4]

One ``Runner(compile="aot")`` (the ship-small recipe's graph, one thread, AOT) plays ``run_epochs`` over
epochs 0-2 (untimed: it compiles or loads the packages and brings the runs to training's
episode lengths), then alternates ``learn(20)`` calls between four configurations, each
with its own package (compiled or loaded in an untimed ``learn(5)`` first). ``--big``: ship
big H (``recipes/ship_steering_big.py``'s default setting, 50 x 50), one untimed ``learn(E)``
instead of the epochs and ``learn(4 E)`` calls timed (four episodes per element, so that
episodes start all through the call, as in the recipe's 800-episode epochs; in a
``learn(E)`` call every element plays one episode and no cycle after the first resets):

* ``when-needed``: the reset pass behind ``torch.cond``, run only on cycles where some
  element starts an episode; the package returns the entries it changes (the default of
  ``Runner(compile="aot")``);
* ``every-cycle, outputs``: the reset pass on every cycle, masked; entries returned;
* ``every-cycle, in place``: the same, every entry computed into its input's buffer
  (``AOTCycle.write_in_place``; the ship-small recipe's ``--masked-reset-pass every-cycle``);
* ``when-needed, in place``: the reset pass behind the cond, every entry computed into its
  input's buffer (the cond's outputs copied there).

Prints the median µs per cycle of each over ``--repeats`` alternations, and the last call's
mean J. The calls continue one another, so this benchmark does not compare the
configurations' numbers; ``tests/test_masked_engine.py`` does (both reset-pass modes, eagerly
against the Runner and compiled against the eager cycle).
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

import ship_steering_big as big  # noqa: E402
import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402

#: (name, skip_idle_resets, write_in_place)
CONFIGS = [("when-needed", True, False), ("every-cycle, outputs", False, False), ("every-cycle, in place", False, True),
           ("when-needed, in place", True, True)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", choices=["H", "GPOMDP", "PGPE", "REPS", "RWR"], default="PGPE")
    p.add_argument("--batch", type=int, nargs=2, default=None, metavar=("RUNS", "ENVS"),
                   help="default: the recipe's E (10 for H, 5 for the flat settings), 50 runs")
    p.add_argument("--repeats", type=int, default=8)
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="cpu: the process's CPU time (steadier than wall time beside other jobs)")
    p.add_argument("--big", action="store_true", help="ship big H (its recipe's default setting), --setting unused")
    args = p.parse_args()
    torch.set_num_threads(1)
    R, E = args.batch or (50, 50 if args.big else 10 if args.setting == "H" else 5)
    env = ShipSteering(small=not args.big, batch_size=[R, E], seed=50, compile_step=False)
    if args.big:
        args.setting = "big H"
        graph = big.hierarchical_graph(env, R, big.make_parser().parse_args([]))
    elif args.setting == "H":
        graph = small.hierarchical_graph(env, R, small.make_parser().parse_args([]))
    else:
        graph = small.flat_graph(env, R, small.make_parser().parse_args(["--setting", args.setting]))
    runner = Runner(env, graph, seed=50, compile="aot")
    episodes = 4 * E if args.big else 20
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    if not args.big:
        runner.run_epochs(list(range(3)), 200, 50)

    def play(config: tuple[str, bool, bool], episodes: int) -> tuple[float, float]:
        runner.skip_idle_resets, runner.write_in_place = config[1], config[2]
        c0, t = runner.total_cycles, clock()
        stats = runner.learn(episodes)
        return (clock() - t) / max(runner.total_cycles - c0, 1) * 1e6, float(stats.J.mean())

    times: dict[str, list[float]] = {c[0]: [] for c in CONFIGS}
    for config in CONFIGS:
        play(config, E if args.big else 5)
    for _ in range(args.repeats):
        for config in CONFIGS:
            us, j = play(config, episodes)
            times[config[0]].append(us)
    if runner._aot.failed:
        raise SystemExit("the AOT compile failed: the numbers would be the fallback's")
    base = statistics.median(times[CONFIGS[0][0]])
    for name, v in times.items():
        med = statistics.median(v)
        print(f"{args.setting} {R}x{E} {name:22s}: median {med:7,.0f} µs per cycle ({base / med:.2f}x)  "
              f"{[round(x) for x in v]}")
    print(f"last J {j:.4f}")


if __name__ == "__main__":
    main()
