"""What float64 costs against float32: a flat ship-small recipe's cycle in both dtypes, alternated.

    python benchmarks/dtype_cost.py [--setting GPOMDP PGPE REPS RWR] [--batch 50 5] [--episodes 10]
                                    [--rounds 3] [--engine runner|masked]

Per setting, one runner per dtype (the recipe's flat graph, one thread; ``--engine masked``
compiles the masked cycle ahead of time as the recipe does, one package per dtype), first brought past its
first cycles by an untimed ``learn``; then ``--rounds`` times, for each dtype in turn, a
timed ``learn(episodes)``. Prints the median ms per cycle per dtype and their ratio.
Alternating the two in one process keeps a shared machine's load out of the ratio.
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
from hcgl_torch.runner import Runner  # noqa: E402


def make(setting: str, dtype: torch.dtype, runs: int, envs: int, engine: str) -> Runner:
    env = ShipSteering(small=True, batch_size=[runs, envs], seed=0, dtype=dtype)
    graph = small.flat_graph(env, runs, small.make_parser().parse_args(["--setting", setting]))
    if engine == "runner":
        return Runner(env, graph, seed=0)
    # the recipe's masked engine: the reset pass on every cycle (--masked-reset-pass every-cycle)
    return Runner(env, graph, seed=0, compile="aot", skip_idle_resets=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", nargs="+", choices=["GPOMDP", "PGPE", "REPS", "RWR"], default=["GPOMDP", "PGPE"])
    p.add_argument("--batch", type=int, nargs=2, default=[50, 5], metavar=("RUNS", "ENVS"))
    p.add_argument("--episodes", type=int, default=10, help="learning episodes per run and timed call")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--engine", choices=["runner", "masked"], default="runner")
    args = p.parse_args()
    torch.set_num_threads(1)
    dtypes = (torch.float32, torch.float64)
    for setting in args.setting:
        runners = {dt: make(setting, dt, *args.batch, args.engine) for dt in dtypes}
        for r in runners.values():
            r.learn(2)  # untimed: first passes, compiling or loading a package
        ms = {dt: [] for dt in dtypes}
        for _ in range(args.rounds):
            for dt, r in runners.items():
                c0, t0 = r.total_cycles, time.perf_counter()
                r.learn(args.episodes)
                ms[dt].append(1e3 * (time.perf_counter() - t0) / max(1, r.total_cycles - c0))
        m32, m64 = (statistics.median(ms[dt]) for dt in dtypes)
        print(f"{setting:7s} {args.engine} {args.batch[0]}x{args.batch[1]}: float32 {m32:.3f} ms/cycle, "
              f"float64 {m64:.3f} ms/cycle, ratio {m64 / m32:.2f} (rounds: "
              f"{', '.join(f'{a:.3f}/{b:.3f}' for a, b in zip(ms[dtypes[0]], ms[dtypes[1]]))})", flush=True)


if __name__ == "__main__":
    main()
