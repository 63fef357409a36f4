"""Where a ship-small H cycle's torch ops go, and what TorchRL's env wrappers cost.

    python benchmarks/ops_per_cycle.py [--warmup-episodes 200] [--episodes 100]

Plays ship-small H_GPOMDP_PGPE at 100 x 10 (eager env step): ``--warmup-episodes`` learning
episodes and 50 evaluation episodes, then counts every aten op (a ``TorchDispatchMode``)
of ``learn(--episodes)`` per component: each block in the main pass and in the reset pass,
the env step and reset, and the runner's own bookkeeping. Per-op overhead (~5-10 us on
this machine) makes the op count a good proxy for the cycle's cost at this batch. Then
times ``env.step`` / ``env.reset`` (TorchRL's wrappers) against ``fast_step`` /
``fast_reset`` (what the runner calls) on the same batch.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402


class OpCounter(TorchDispatchMode):
    """Counts aten ops under the label on top of ``labels``."""

    def __init__(self, labels: list[str]) -> None:
        super().__init__()
        self.labels, self.counts = labels, collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN201
        self.counts[self.labels[-1]] += 1
        return func(*args, **(kwargs or {}))


def labelled(fn, labels: list[str], label, mode: list[str] | None = None):  # noqa: ANN001, ANN201
    """``fn`` running under ``label`` (a string, or a callable giving it); ``mode`` is set to
    the label while it runs (the reset pass)."""

    def call(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        labels.append(label() if callable(label) else label)
        if mode is not None:
            mode[0] = "reset"
        try:
            return fn(*args, **kwargs)
        finally:
            labels.pop()
            if mode is not None:
                mode[0] = "main"

    return call


def timed(fn, n: int = 2000) -> float:  # noqa: ANN001
    for _ in range(100):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--warmup-episodes", type=int, default=200)
    p.add_argument("--episodes", type=int, default=100)
    args = p.parse_args()
    torch.set_num_threads(1)
    env = ShipSteering(small=True, batch_size=[100, 10], seed=0, compile_step=False)
    graph = small.hierarchical_graph(env, 100, small.make_parser().parse_args([]))
    runner = Runner(env, graph, seed=0)
    runner.learn(args.warmup_episodes)
    runner.evaluate(50)

    labels, mode = ["runner"], ["main"]
    for block in graph.blocks:
        block.run = labelled(block.run, labels, lambda b=block: f"{mode[0]} pass: {b.name}")
    for name in ("step", "reset", "fast_step", "fast_reset"):
        setattr(env, name, labelled(getattr(env, name), labels, f"env {name}"))
    runner._reset_done = labelled(runner._reset_done, labels, "reset pass: graph", mode)
    counter = OpCounter(labels)
    c0 = runner.total_cycles
    with counter:
        runner.learn(args.episodes)
    n = runner.total_cycles - c0
    print(f"learn({args.episodes}) after {args.warmup_episodes} + 50 episodes: {n} cycles")
    print("| component | aten ops per cycle |\n|---|---|")
    for label, count in counter.counts.most_common():
        print(f"| {label} | {count / n:.1f} |")
    print(f"| total | {sum(counter.counts.values()) / n:.1f} |")

    td = env.fast_reset(torch.ones(100, 10, dtype=torch.bool))
    td.set("action", torch.zeros(100, 10, 1))
    mask = torch.zeros(100, 10, 1, dtype=torch.bool)
    mask[::9, 2] = True  # ~1% of the elements, as on a dense cycle

    def torchrl_reset():  # noqa: ANN202
        t = td.clone(False)
        t.set("_reset", mask)
        return env.reset(t)

    print("\n| call (B = 1000) | TorchRL wrapper µs | fast path µs |\n|---|---|---|")
    print(f"| step | {timed(lambda: env.step(td)):.0f} | {timed(lambda: env.fast_step(td)):.0f} |")
    print(f"| partial reset | {timed(torchrl_reset):.0f} | {timed(lambda: env.fast_reset(mask)):.0f} |")


if __name__ == "__main__":
    main()
