"""Env-steps per second: raw env, engine overhead, and full learning graphs.

    python benchmarks/throughput.py [--threads 1] [--batches 1 16 256 4096] [--repeats 3]

(a) raw batched ShipSteering (small) with random actions through TorchRL's
    ``env.step_and_maybe_reset`` (what a TorchRL user calls);
(a') the same through ``fast_step`` / ``fast_reset`` (what the ``Runner`` calls for the
    toolkit's envs; the fair baseline of (b)-(d));
(b) the same env through a graph of trivial function blocks with an alarm-gated hold;
(c) the hierarchical ship-small H_GPOMDP_PGPE graph with learning (``Runner.learn``);
(d) Segway H_RWR_RWR with learning;
(c') with ``--masked``: (c) on the masked engine (``Runner(compile="aot")``, compiled ahead of time, the
    reset pass on every cycle as the ship-small recipe runs it; a package per batch size, compiled
    in the warm-up the first time).
B = R x E with R = B runs of one env each. Median of ``--repeats``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import segway as segway_recipe  # noqa: E402
import ship_steering_small as ship_recipe  # noqa: E402

from envs import SegwayLinearMotion, ShipSteering  # noqa: E402
from hcgl_torch import ControlGraph, FunctionBlock, Runner, SampleHold  # noqa: E402


def median_rate(fn, repeats: int) -> float:
    """Median env-steps/s of ``fn() -> steps``."""
    fn()  # warm-up
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        steps = fn()
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


COMPILE = False  # --compile: every env runs its step through torch.compile, (b) also its graph pass


def raw_env(b: int, cycles: int, fast: bool = False):
    env = ShipSteering(small=True, batch_size=[b, 1], compile_step=COMPILE)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)

    def run() -> int:
        nonlocal td
        for _ in range(cycles):
            td.set("action", (torch.rand(b, 1, 1, generator=gen) - 0.5) * 0.5)
            if fast:  # the runner's path: a step, and a partial reset on cycles where one ended
                td = env.fast_step(td)
                done = td.get("done").reshape(b, 1)
                if bool(done.any()):
                    td = env.fast_reset(done)
            else:
                td = env.step_and_maybe_reset(td)[1]
        return b * cycles

    return run


def engine_only(b: int, cycles: int):
    env = ShipSteering(small=True, batch_size=[b, 1], compile_step=COMPILE)
    graph = ControlGraph([
        FunctionBlock(lambda o: torch.remainder(torch.floor(o[..., 0]), 10) == 0, ["observation"],
                      [("tick", "alarm")], name="tick"),
        SampleHold("hold", ["observation"], ["held"], alarm_keys=[("tick", "alarm")]),
        FunctionBlock(lambda o, h: 0.01 * (o[..., 2:3] - h[..., 2:3]), ["observation", "held"], ["action"],
                      name="act"),
    ], env=env, check_finite=False, compile_pass=COMPILE)
    runner = Runner(env, graph)

    def run() -> int:
        return int(runner.evaluate(1, log=False).steps.sum())

    return run


def learning_graph(kind: str, b: int, masked: bool = False):
    if kind == "ship":
        env = ShipSteering(small=True, batch_size=[b, 1], compile_step=COMPILE)
        args = SimpleNamespace(gpomdp_estimator="2018", accumulator_mode="episode", setting="H_GPOMDP_PGPE")
        graph = ship_recipe.hierarchical_graph(env, b, args)
    else:
        env = SegwayLinearMotion(batch_size=[b, 1], compile_step=COMPILE)
        graph = segway_recipe.hierarchical_graph(env, b, "H_RWR_RWR")
    if masked:

        runner = Runner(env, graph, compile="aot", skip_idle_resets=False)
    else:
        runner = Runner(env, graph)

    def run() -> int:
        return int(runner.learn(1).steps.sum())

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cycles", type=int, default=200, help="cycles per repeat for (a)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the env steps and (b)'s graph pass (warm-up compiles)")
    p.add_argument("--masked", action="store_true", help="also (c'): (c) on the masked engine, compiled ahead of time")
    args = p.parse_args()
    global COMPILE
    COMPILE = args.compile
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), median of {args.repeats}, "
          f"env step {'compiled' if args.compile else 'eager'}")
    names = ["(a) TorchRL", "(a') fast", "(b) engine", "(c) ship H", "(d) segway H"]
    ratios = ["(b)/(a')", "(c)/(a')", "(c)/(a)"]
    if args.masked:
        names.append("(c') masked")
        ratios.append("(c')/(a)")
    header = f"{'B':>6} " + " ".join(f"{n:>12}" for n in names) + " " + " ".join(f"{n:>8}" for n in ratios)
    print(header)
    for b in args.batches:
        a = median_rate(raw_env(b, args.cycles), args.repeats)
        f = median_rate(raw_env(b, args.cycles, fast=True), args.repeats)
        e = median_rate(engine_only(b, args.cycles), args.repeats)
        c = median_rate(learning_graph("ship", b), args.repeats)
        d = median_rate(learning_graph("segway", b), args.repeats)
        m = median_rate(learning_graph("ship", b, masked=True), args.repeats) if args.masked else None
        row = f"{b:>6} {a:>12,.0f} {f:>12,.0f} {e:>12,.0f} {c:>12,.0f} {d:>12,.0f}"
        row += f" {m:>12,.0f}" if m is not None else ""
        row += f" {e / f:>8.3f} {c / f:>8.3f} {c / a:>8.3f}" + (f" {m / a:>8.3f}" if m is not None else "")
        print(row, flush=True)


if __name__ == "__main__":
    main()
