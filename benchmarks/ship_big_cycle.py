"""Milliseconds per control cycle of the ship-big recipes' graphs while learning.

    python benchmarks/ship_big_cycle.py [--runs 20] [--envs 50] [--settings H_GPOMDP_PGPE ghavamzadeh]
    python benchmarks/ship_big_cycle.py --compile aot --runs 50 --settings H_GPOMDP_PGPE [--clock cpu]

Builds each setting's graph exactly as ``recipes/ship_steering_big.py`` does (eager env
step), plays one warm-up ``learn`` of one episode per element, then times ``--repeats``
such calls and prints the median ms per cycle, env-steps/s and the live fraction (env
steps / (cycles x R x E): the share of batch elements still in an episode).

``--compile aot`` (or ``dynamo``) runs the Runner's compiled path, as the recipe's default
command runs H_GPOMDP_PGPE (the warm-up call compiles or loads the package; ``HCGL_AOT_CACHE``
picks the cache folder); with ``aot`` the table also splits each cycle into the package's
own call (its C++ entry point, timed around it) and the rest (the engine's Python: binding
the state's tensors, rebinding the returned ones, the host loop). ``--clock cpu`` times the
process's CPU instead of wall time (steadier beside other jobs; one thread).

``--materialize-outputs`` (compiled modes) stores every block output of the compiled cycle
in a buffer of its own, which the toolkit does not do: inductor inlines a pointwise value
used once into its consumer's loop, and on Ghavamzadeh's graph that recomputes each chain's
reward (atan2, expm1, hypot of every element) for each of the 751 columns of GPOMDP's
per-step sums. The flag measures what storing them changes, on every setting.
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

import hcgl_torch.engine.aot as aot_module  # noqa: E402
from envs import ShipSteering  # noqa: E402
from hcgl_torch import Runner  # noqa: E402
from hcgl_torch.blocks.base import Block  # noqa: E402

#: seconds spent inside the AOT packages' entry points (see :func:`time_packages`)
PACKAGE_SECONDS = [0.0]


def time_packages(clock) -> None:  # noqa: ANN001
    """Make every AOT package loaded from now on add the ``clock`` time of its calls to
    :data:`PACKAGE_SECONDS` (wraps ``hcgl_torch.engine.aot._load``'s entry point)."""
    load = aot_module._load

    def timed_load(path):  # noqa: ANN001, ANN202
        run = load(path)

        def timed(inputs: list) -> list:
            t0 = clock()
            try:
                return run(inputs)
            finally:
                PACKAGE_SECONDS[0] += clock() - t0

        return timed

    aot_module._load = timed_load


def materialize_outputs() -> None:
    """Make every block write its outputs of a compiled masked cycle as buffers of their own
    (inductor's ``as_strided`` lowering stores its input; the clone keeps a view of an input
    out of a ``torch.cond`` branch's outputs, which AOTInductor refuses)."""
    compute = Block._compute_checked

    def stored(value):  # noqa: ANN001, ANN202
        if isinstance(value, dict):
            return {k: stored(v) for k, v in value.items()}
        value = value.clone(memory_format=torch.contiguous_format)
        return value.as_strided(value.shape, value.stride())

    def compute_checked(self, frame, state, cycle) -> None:  # noqa: ANN001
        compute(self, frame, state, cycle)
        if cycle.masked and torch.compiler.is_compiling():
            for key in self.outputs:
                frame.write(key, stored(frame[key]))

    Block._compute_checked = compute_checked


def measure(setting: str, runs: int, envs: int, repeats: int, compile: str | None,
            clock) -> tuple[float, float, float, tuple[float, float] | None]:  # noqa: ANN001
    env = ShipSteering(small=False, batch_size=[runs, envs], seed=0, compile_step=False)
    args = big.make_parser().parse_args(["--setting", setting, "--runs", str(runs), "--envs", str(envs)])
    build = big.ghavamzadeh_graph if setting == "ghavamzadeh" else big.hierarchical_graph
    graph = build(env, runs, args)
    runner = Runner(env, graph, compile=compile)
    runner.learn(envs)  # warm-up: buffers grow, first fits (compiled: the package compiles or loads)
    if compile == "aot" and runner._aot.failed:
        raise SystemExit(f"{setting}: the AOT compile failed, the numbers would be the fallback's")
    per_cycle, rates, live, package, rest = [], [], [], [], []
    for _ in range(repeats):
        c0, p0 = runner.total_cycles, PACKAGE_SECONDS[0]
        t0 = clock()
        steps = int(runner.learn(envs).steps.sum())
        dt = clock() - t0
        cycles = runner.total_cycles - c0
        per_cycle.append(1e3 * dt / cycles)
        package.append(1e3 * (PACKAGE_SECONDS[0] - p0) / cycles)
        rest.append(per_cycle[-1] - package[-1])
        rates.append(steps / dt)
        live.append(steps / (cycles * runs * envs))
    return (statistics.median(per_cycle), statistics.median(rates), statistics.median(live),
            (statistics.median(package), statistics.median(rest)) if compile == "aot" else None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--envs", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--settings", nargs="+", default=big.SETTINGS, choices=big.SETTINGS)
    p.add_argument("--compile", choices=["none", "aot", "dynamo"], default="none",
                   help="the Runner's compile mode (none: the event-driven path)")
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="cpu: the process's CPU time (steadier than wall time beside other jobs)")
    p.add_argument("--materialize-outputs", action="store_true",
                   help="compiled modes: store every block output in a buffer of its own (see above)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.materialize_outputs:
        materialize_outputs()
    compile = None if args.compile == "none" else args.compile
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    if compile == "aot":
        time_packages(clock)
    print(f"torch {torch.__version__}, {args.threads} thread(s), R x E = {args.runs} x {args.envs}, "
          f"compile={compile}, {args.clock} clock, median of {args.repeats}"
          + (", block outputs stored" if args.materialize_outputs else ""))
    print(f"{'setting':>14} {'ms/cycle':>9} {'package':>8} {'rest':>6} {'env-steps/s':>12} {'live':>6}")
    for setting in args.settings:
        ms, rate, live, split = measure(setting, args.runs, args.envs, args.repeats, compile, clock)
        split = f"{split[0]:>8.2f} {split[1]:>6.2f}" if split is not None else f"{'-':>8} {'-':>6}"
        print(f"{setting:>14} {ms:>9.2f} {split} {rate:>12,.0f} {live:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
