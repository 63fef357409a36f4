"""A flat ship-small recipe's masked cycle (AOT), by how many elements start an episode.

    python benchmarks/masked_flat.py [--setting RWR|REPS|PGPE|GPOMDP] [--batch 50 5] [--epochs 4] [--episodes 200]
                                     [--default-malloc]

One ``Runner(compile="aot")`` (the recipe's flat graph, one thread) plays ``run_epochs`` over the first
``--epochs`` epochs (untimed: it compiles the packages and brings the runs to the episode
lengths of training), then ``learn(episodes)`` with every cycle timed. Prints the cycles
and the median µs per cycle grouped by the number of elements that started an episode in
it: 0 (no reset pass), 1..8 (the black-box draw of the starting elements only,
``START_DRAWS``) and more (the full draw); the mean over all cycles includes the first one,
which exports (and compiles or loads) ``learn``'s own variant. ``--default-malloc`` leaves glibc's malloc as it
is instead of :func:`~hcgl_torch.compiling.keep_freed_memory` (run it in a fresh process).
"""

from __future__ import annotations

import argparse
import collections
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
from hcgl_torch.agents.state import START_DRAWS  # noqa: E402
from hcgl_torch.engine import masked_path  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", choices=["RWR", "REPS", "PGPE", "GPOMDP"], default="RWR")
    p.add_argument("--batch", type=int, nargs=2, default=[50, 5], metavar=("RUNS", "ENVS"))
    p.add_argument("--epochs", type=int, default=4, help="untimed epochs first")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--default-malloc", action="store_true", help="without keep_freed_memory")
    args = p.parse_args()
    if args.default_malloc:
        masked_path.keep_freed_memory = lambda: False
    torch.set_num_threads(1)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=50)
    graph = small.flat_graph(env, R, small.make_parser().parse_args(["--setting", args.setting]))
    runner = Runner(env, graph, seed=50, compile="aot")
    t0 = time.perf_counter()
    runner.run_epochs(list(range(args.epochs)), args.episodes, 50)
    print(f"untimed epochs 0-{args.epochs - 1}: {time.perf_counter() - t0:.1f} s", flush=True)
    inner, times = runner._cycle_fn, collections.defaultdict(list)

    def timed(S: dict) -> torch.Tensor:
        before = int(S["run"]["started"].sum())
        t = time.perf_counter()
        flags = inner(S)
        dt = time.perf_counter() - t
        times[int(S["run"]["started"].sum()) - before].append(dt)
        return flags

    runner._cycle_fn = timed
    stats = runner.learn(args.episodes)
    groups = {"0": [0], f"1-{START_DRAWS}": range(1, START_DRAWS + 1)}
    groups[f">{START_DRAWS}"] = [k for k in times if k > START_DRAWS]
    for name, keys in groups.items():
        v = [t for k in keys for t in times.get(k, [])]
        if v:
            print(f"starts {name:>5}: {len(v):6d} cycles, median {statistics.median(v) * 1e6:7,.0f} µs")
    every = [t for v in times.values() for t in v]
    print(f"all: {len(every)} cycles, mean {statistics.fmean(every) * 1e6:,.0f} µs; J {stats.J.mean():.3f}")


if __name__ == "__main__":
    main()
