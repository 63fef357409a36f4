"""Where a compiled recipe command's CPU time goes: the package calls, the engine's Python
around them, the host loop, the package's export and load, the trajectories' plot run.

    python benchmarks/masked_split.py recipes/ship_steering_big.py --runs 50 --workers 1 --epochs 1 \\
        --no-progress --out /tmp/split

Runs the recipe's ``main`` with the given arguments (one process: pass ``--workers 1``) with
timers around the pieces of the Runner's compiled path, then prints each piece's thread CPU
seconds, calls and µs per call, largest first. The pieces nest: ``package`` (the AOT
package's C++ entry point) is inside ``cycle call`` (``AOTCycle.__call__``: also the leaf list,
the returned tensors rebound into the state and the old ones freed), which is inside
``run_epochs``; ``bind`` (export, compile or load from the cache, the first-call check) is
inside the first ``cycle call``; ``trajectories`` (the recipe's plot of one episode per
element, on the event-driven path) and ``checkpoint`` / ``results`` are outside. The
process's total CPU (every thread, inductor's compile workers not included) is printed first.
"""

from __future__ import annotations

import collections
import importlib
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import hcgl_torch.engine.aot as aot_module  # noqa: E402
from hcgl_torch import experiment, runner  # noqa: E402

SECONDS: collections.Counter = collections.Counter()
CALLS: collections.Counter = collections.Counter()
CLOCK = time.thread_time  # the main thread: the package runs its kernels there (one thread)


def counting(fn, label: str):  # noqa: ANN001, ANN201
    """``fn`` wrapped to add its CPU time and calls to ``label``."""

    def wrapper(*args: object, **kwargs: object) -> object:
        t0 = CLOCK()
        try:
            return fn(*args, **kwargs)
        finally:
            SECONDS[label] += CLOCK() - t0
            CALLS[label] += 1

    return wrapper


def timed(owner: object, name: str, label: str) -> None:
    """Replace ``owner.name`` by a wrapper adding its CPU time to ``label``."""
    setattr(owner, name, counting(getattr(owner, name), label))


def time_packages() -> None:
    """Every AOT package loaded from now on counts its calls as ``package``."""
    load = aot_module._load
    aot_module._load = lambda path: counting(load(path), "package")


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        raise SystemExit(__doc__)
    recipe = importlib.import_module(Path(sys.argv[1]).stem)
    time_packages()
    timed(aot_module.AOTCycle, "__call__", "cycle call")
    timed(aot_module.AOTCycle, "_bind", "bind")
    timed(runner.Runner, "run_epochs", "run_epochs")
    timed(runner.Runner, "_moved_on", "phase moves")
    timed(experiment.Experiment, "_save_checkpoint", "checkpoint")
    timed(experiment.Experiment, "_write_results", "results")
    if hasattr(recipe, "draw_trajectories"):
        timed(recipe, "draw_trajectories", "trajectories")
    t0 = time.process_time()
    recipe.main(sys.argv[2:])
    total = time.process_time() - t0
    print(f"recipe main: {total:.1f} s CPU")
    for label, s in SECONDS.most_common():
        per_call = 1e6 * s / CALLS[label]
        print(f"{label:>14} {s:8.2f} s {100 * s / total:5.1f} %  {CALLS[label]:7d} calls {per_call:10.1f} µs/call")


if __name__ == "__main__":
    main()
