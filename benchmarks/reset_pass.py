"""Share of the reset pass in ship-small H's cycle, in step or with runs on their own.

    python benchmarks/reset_pass.py [--mode instep|async] [--epochs 2]

Plays ship-small H_GPOMDP_PGPE (100 x 10, eager env step) for epochs 0..``--epochs`` (200
learning and 50 evaluation episodes) and prints ms per cycle, the time in env step + graph
pass, and the number, cost and share of the reset passes (env partial reset + graph pass
on the reset elements: one on every cycle where some element starts an episode).
"""

from __future__ import annotations

import argparse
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


def timed(fn, totals: dict, key: str):  # noqa: ANN001, ANN201
    """``fn`` adding its seconds and calls to ``totals[key]``."""

    def call(*args):  # noqa: ANN002, ANN202
        t0 = time.perf_counter()
        out = fn(*args)
        totals[key] = (totals[key][0] + time.perf_counter() - t0, totals[key][1] + 1)
        return out

    return call


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=["instep", "async"], default="instep")
    p.add_argument("--epochs", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    env = ShipSteering(small=True, batch_size=[100, 10], seed=0, compile_step=False)
    runner = Runner(env, small.hierarchical_graph(env, 100, small.make_parser().parse_args([])), seed=0)
    totals = {"cycle": (0.0, 0), "reset": (0.0, 0)}
    runner._cycle = timed(runner._cycle, totals, "cycle")
    runner._reset_done = timed(runner._reset_done, totals, "reset")
    epochs = list(range(args.epochs + 1))
    t0 = time.perf_counter()
    if args.mode == "async":
        runner.run_epochs(epochs, 200, 50)
    else:
        for epoch in epochs:
            if epoch > 0:
                runner.learn(200)
            runner.evaluate(50)
    total = time.perf_counter() - t0
    n = runner.total_cycles
    (t_cycle, _), (t_reset, n_reset) = totals["cycle"], totals["reset"]
    print(f"{args.mode}: {n} cycles, {total:.1f} s = {1e3 * total / n:.2f} ms/cycle; step + pass "
          f"{1e3 * t_cycle / n:.2f} ms/cycle; {n_reset} reset passes ({n_reset / n:.2f} per cycle, "
          f"{1e3 * t_reset / max(1, n_reset):.2f} ms each, {100 * t_reset / total:.0f}% of the time)")


if __name__ == "__main__":
    main()
