"""µs per cycle of each kind of MaskedRunner call on ship small H: run_epochs, learn, evaluate.

    python benchmarks/masked_calls.py [--batch 100 10] [--rounds 2] [--threads 1] [--compile aot|dynamo]

One MaskedRunner (compiled) plays, in turn, ``run_epochs([1], 40, 10)`` (runs at their own
pace: the per-element learning mask), ``learn(40)`` and ``evaluate(10)``, ``--rounds`` times
after an untimed round that compiles the three cycles (cold inductor cache: minutes each).
Prints µs per cycle of every timed call, the compiled graphs dynamo holds (``--compile
dynamo``: a count that grows after the warm-up means recompiles; with ``aot`` the packages
compiled and loaded) and any fallback warning.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402
import torch._dynamo.utils as dynamo_utils  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.masked import MaskedRunner  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[100, 10], metavar=("RUNS", "ENVS"))
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--compile", choices=["aot", "dynamo"], default="aot")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    runner = MaskedRunner(env, small.hierarchical_graph(env, R, small.make_parser().parse_args([])), seed=3,
                          compile=args.compile)
    calls = {"run_epochs": lambda: runner.run_epochs([1], 40, 10), "learn": lambda: runner.learn(40),
             "evaluate": lambda: runner.evaluate(10)}
    for rnd in range(args.rounds + 1):
        for name, call in calls.items():
            c0, t0 = runner.total_cycles, time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                call()
            dt, cycles = time.perf_counter() - t0, runner.total_cycles - c0
            fallback = [str(w.message) for w in caught if "eagerly" in str(w.message) or "fallback" in str(w.message)]
            aot = getattr(runner, "_aot", None)
            packages = f", AOT packages compiled {aot.compiled} / loaded {aot.loaded_from_disk}" if aot else ""
            label = "warm-up" if rnd == 0 else f"round {rnd}"
            print(f"{label} {name}: {cycles} cycles, {dt:.1f} s, {dt / cycles * 1e6:,.0f} µs per cycle, "
                  f"{dynamo_utils.counters['stats']['unique_graphs']} graphs{packages}"
                  f"{' ' + str(fallback) if fallback else ''}",
                  flush=True)


if __name__ == "__main__":
    main()
