"""Env-steps per second of the batched HCGL environments.

Measures the raw batched step (``env._step``: dynamics + output tensordict) and the public
TorchRL ``env.step`` (adds TorchRL's bookkeeping) for ShipSteering small and
SegwayLinearMotion at several batch sizes, with torch pinned to 1 (and 2) threads. Each
number is the median over repeats of (batch * steps) / seconds.

Usage::

    .venv/bin/python benchmarks/env_step.py [--batches 1 16 256 4096] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from envs import SegwayLinearMotion, ShipSteering
from envs.base import BatchedEnv


def _make(name: str, batch: int, dtype: torch.dtype) -> BatchedEnv:
    if name == "ship_small":
        return ShipSteering(small=True, batch_size=(batch,), dtype=dtype)
    return SegwayLinearMotion(batch_size=(batch,), dtype=dtype)


def _action(env: BatchedEnv) -> torch.Tensor:
    """A small constant action (the cost does not depend on which elements are alive: the step
    is branch-free, terminated elements are masked)."""
    scale = -0.01 if isinstance(env, ShipSteering) else 0.0
    return torch.full((*env.batch_size, 1), scale, dtype=env.dtype)


def bench(
    fn: Callable[[], object], reset: Callable[[], object], steps: int, repeats: int
) -> tuple[float, float]:
    """(median, min) seconds per call of ``fn`` over ``repeats`` timed blocks of ``steps`` calls."""
    times = []
    for _ in range(repeats):
        reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        times.append((time.perf_counter() - t0) / steps)
    return statistics.median(times), min(times)


def measure(env: BatchedEnv, repeats: int, budget: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """(median, min) seconds per batched ``env._step`` and per ``env.step`` call."""
    td = TensorDict(action=_action(env), batch_size=env.batch_size)
    env.reset()
    for _ in range(20):  # warm-up
        env._step(td)
        env.step(td)
    t1 = bench(lambda: env._step(td), env.reset, 10, 1)[0]
    steps = max(20, min(2000, int(budget / max(t1, 1e-7) / repeats)))
    raw = bench(lambda: env._step(td), env.reset, steps, repeats)
    pub = bench(lambda: env.step(td), env.reset, steps, repeats)
    return raw, pub


def run(batches: list[int], threads: list[int], dtype: torch.dtype, repeats: int, budget: float) -> None:
    """Prints the table: env-steps/s of the median repeat (of the best one) [median us per step]."""
    print(f"dtype={dtype}, {repeats} repeats; env-steps/s median (best) [median us per batched step]")
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    header = f"{'env':<12}{'threads':>8}{'batch':>7}{'_step':>34}{'step':>34}"
    print(header)
    print("-" * len(header))
    for name in ("ship_small", "segway"):
        for nt in threads:
            torch.set_num_threads(nt)
            for b in batches:
                raw, pub = measure(_make(name, b, dtype), repeats, budget)
                cells = [f"{b / m:>11,.0f} ({b / lo:>11,.0f}) [{m * 1e6:>5.0f}]" for m, lo in (raw, pub)]
                print(f"{name:<12}{nt:>8}{b:>7}{cells[0]:>34}{cells[1]:>34}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--float64", action="store_true", help="benchmark the float64 envs")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--budget", type=float, default=0.3, help="seconds of timed steps per cell")
    a = p.parse_args()
    run(a.batches, a.threads, torch.float64 if a.float64 else torch.float32, a.repeats, a.budget)


if __name__ == "__main__":
    main()
