"""Milliseconds per control cycle of the ship-big recipes' graphs while learning.

    python benchmarks/ship_big_cycle.py [--runs 20] [--envs 50] [--settings H_GPOMDP_PGPE ghavamzadeh]

Builds each setting's graph exactly as ``recipes/ship_steering_big.py`` does (eager env
step), plays one warm-up ``learn`` of one episode per element, then times ``--repeats``
such calls and prints the median ms per cycle, env-steps/s and the live fraction (env
steps / (cycles x R x E): the share of batch elements still in an episode).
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

from envs import ShipSteering  # noqa: E402
from hcgl_torch import Runner  # noqa: E402


def measure(setting: str, runs: int, envs: int, repeats: int) -> tuple[float, float, float]:
    env = ShipSteering(small=False, batch_size=[runs, envs], seed=0, compile_step=False)
    args = big.make_parser().parse_args(["--setting", setting, "--runs", str(runs), "--envs", str(envs)])
    build = big.ghavamzadeh_graph if setting == "ghavamzadeh" else big.hierarchical_graph
    graph = build(env, runs, args)
    runner = Runner(env, graph)
    runner.learn(envs)  # warm-up: buffers grow, first fits
    per_cycle, rates, live = [], [], []
    for _ in range(repeats):
        c0 = runner.total_cycles
        t0 = time.perf_counter()
        steps = int(runner.learn(envs).steps.sum())
        dt = time.perf_counter() - t0
        cycles = runner.total_cycles - c0
        per_cycle.append(1e3 * dt / cycles)
        rates.append(steps / dt)
        live.append(steps / (cycles * runs * envs))
    return statistics.median(per_cycle), statistics.median(rates), statistics.median(live)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--envs", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--settings", nargs="+", default=big.SETTINGS, choices=big.SETTINGS)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), R x E = {args.runs} x {args.envs}, "
          f"median of {args.repeats}")
    print(f"{'setting':>14} {'ms/cycle':>9} {'env-steps/s':>12} {'live':>6}")
    for setting in args.settings:
        ms, rate, live = measure(setting, args.runs, args.envs, args.repeats)
        print(f"{setting:>14} {ms:>9.2f} {rate:>12,.0f} {live:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
