"""What starting one process of a recipe pool costs (``recipes/common.py``, ``_run_pool``):
a new Python process that imports the recipe, against a fork of the pool's fork server
(``pool_context``: it imported the recipe and ``POOL_PRELOAD`` once).

    python benchmarks/pool_start.py [--recipe ship_steering_small] [--repeats 5]

Each repeat starts one process of each kind, alternated, and waits for it; the process
imports the recipe (a fork finds it imported) and exits. The fork server's own start (one
import) is timed apart. Prints seconds per process (median, min) and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
sys.path.insert(0, str(RECIPES))

from common import pool_context  # noqa: E402


def _import(recipe: str) -> None:
    __import__(recipe)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recipe", default="ship_steering_small")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    t = time.perf_counter()
    ctx = pool_context(args.recipe)
    first = ctx.Process(target=_import, args=(args.recipe,))
    first.start()
    first.join()
    server = time.perf_counter() - t
    seconds: dict[str, list[float]] = {"new Python process": [], "fork of the fork server": []}
    for _ in range(args.repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(RECIPES)!r}); "
                        f"import {args.recipe}"], check=True)
        seconds["new Python process"].append(time.perf_counter() - t)
        t = time.perf_counter()
        proc = ctx.Process(target=_import, args=(args.recipe,))
        proc.start()
        proc.join()
        seconds["fork of the fork server"].append(time.perf_counter() - t)
    print(f"{args.recipe}: one process that imports it, {args.repeats} repeats "
          f"(the fork server's start with its import: {server:.2f} s)")
    for name, s in seconds.items():
        print(f"  {name:26s} median {statistics.median(s):6.3f} s   min {min(s):6.3f} s")
    new, fork = (statistics.median(s) for s in seconds.values())
    print(f"  ratio {new / fork:.1f}x")


if __name__ == "__main__":
    main()
