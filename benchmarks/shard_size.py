"""Cost per control cycle against a seed shard's size: ship small H at R x E for several R.

    python benchmarks/shard_size.py [--runs 5 10 25 50] [--envs 10] [--episodes 20] [--repeats 3]

For each R the masked engine (AOT packages, the reset pass on every cycle as the ship-small
recipe) and the Runner, built as in ``benchmarks/masked_engine.py``, all alternated in one
process (this VM's speed drifts between minutes), one thread; after a warm-up call of each
(which compiles or loads each size's package), ``--repeats`` rounds of one ``learn(episodes)``
call each. Printed: µs per cycle, and the masked engine's relative to the largest R: how
much of a shard's time a smaller shard saves (``docs/scaling.md``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from masked_engine import make, us_per_cycle  # noqa: E402

from hcgl_torch.runner import Runner  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, nargs="+", default=[5, 10, 25, 50], help="shard sizes R")
    p.add_argument("--envs", type=int, default=10)
    p.add_argument("--episodes", type=int, default=20, help="episodes per run in each timed learn call")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    engines = {}
    for R in args.runs:
        engines["masked", R] = make(Runner, R, args.envs, "2018", compile="aot", skip_idle_resets=False)
        engines["Runner", R] = make(Runner, R, args.envs, "2018")
    for key, runner in engines.items():
        t0 = time.perf_counter()
        runner.learn(args.episodes)
        print(f"warm-up {key[0]} {key[1]} x {args.envs}: {time.perf_counter() - t0:.0f} s", flush=True)
        if getattr(runner, "_aot", None) is not None and runner._aot.failed:
            raise SystemExit(f"{key}: the AOT compile failed: the numbers would be the fallback's")
    times: dict = {key: [] for key in engines}
    for rep in range(args.repeats):
        for key, runner in engines.items():
            times[key].append(us_per_cycle(runner, args.episodes)[0])
        print(f"repeat {rep}: " + ", ".join(f"{k[0]} {k[1]} {v[-1]:.0f} µs" for k, v in times.items()), flush=True)
    med = {key: statistics.median(v) for key, v in times.items()}
    top = max(args.runs)
    print(f"\nship small H, E = {args.envs}, 1 thread, learn({args.episodes}), median of {args.repeats}")
    print(f"| shard | masked µs per cycle | relative to {top} runs | Runner µs per cycle |\n|---|---|---|---|")
    for R in args.runs:
        print(f"| {R} x {args.envs} | {med['masked', R]:.0f} | {med['masked', R] / med['masked', top]:.2f} | "
              f"{med['Runner', R]:.0f} |")


if __name__ == "__main__":
    main()
