"""What a process pays before the masked cycle's first call: the export, and on an empty
cache the package compile, on ship small H.

    python benchmarks/aot_export.py [--batch 50 10] [--repeats 3] [--compile-repeats 1] [--threads 1]

Export: one MaskedRunner's cycle is exported ``--repeats`` times per variant, the variants
alternated in one process (the package is compiled once per program into a temporary
cache, then loaded): ``torch.cond`` (dynamo traces the branches, the code before
2026-12-22), ``traced_cond`` with per-node stack traces, and ``traced_cond`` without them
(the default). Compile (``--compile-repeats N``): the default program compiled ``N`` times
per variant, alternated, with inductor's caches off: the wrapper's g++ after the kernels'
(serial) and beside them (:func:`~hcgl_torch.masked.aot_build.parallel_wrapper_build`, the
default). Prints seconds (median, min) per variant.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402

import hcgl_torch.masked.agents as agents  # noqa: E402
import hcgl_torch.masked.aot as aot  # noqa: E402
import hcgl_torch.masked.aot_build as aot_build  # noqa: E402
import hcgl_torch.masked.cycle as cycle  # noqa: E402
from envs import ShipSteering  # noqa: E402
from hcgl_torch.masked import MaskedRunner  # noqa: E402
from hcgl_torch.masked.traced_cond import traced_cond  # noqa: E402

#: name -> (the cond run_if and the reset pass use under torch.export, trace context)
EXPORTS = {
    "torch.cond (dynamo)": (torch.cond, contextlib.nullcontext),
    "traced_cond, stack traces": (traced_cond, contextlib.nullcontext),
    "traced_cond (default)": (traced_cond, aot_build.no_stack_traces),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[50, 10], metavar=("RUNS", "ENVS"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--compile-repeats", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    graph = small.hierarchical_graph(env, R, small.make_parser().parse_args([]))
    runner = MaskedRunner(env, graph, seed=3, compile="aot")
    runner._aot.cache_dir = Path(tempfile.mkdtemp(prefix="hcgl_aot_bench_"))

    export, seconds, programs = torch.export.export, {name: [] for name in EXPORTS}, {}

    def timed_export(*a, **k):  # noqa: ANN002, ANN003, ANN202
        t = time.perf_counter()
        program = export(*a, **k)
        seconds[current].append(time.perf_counter() - t)
        programs[current] = program
        return program

    torch.export.export = timed_export
    for rep in range(args.repeats + 1):  # the first round compiles the packages: not counted
        for current, (cond, trace_context) in EXPORTS.items():
            agents.traced_cond = cycle.traced_cond = cond
            aot.no_stack_traces = trace_context
            runner._aot._loaded.clear()
            runner._aot._bound = None
            runner.learn(1)
            if rep == 0:
                seconds[current].clear()
    torch.export.export = export
    print(f"ship small H at {R} x {E}, export of the masked cycle, {args.repeats} repeats:")
    for name, s in seconds.items():
        print(f"  {name:28s} median {statistics.median(s):6.2f} s   min {min(s):6.2f} s")

    if args.compile_repeats:
        program, build = programs["traced_cond (default)"], {"serial": [], "parallel wrapper (default)": []}
        configs = {**aot.INDUCTOR_CONFIGS, "force_disable_caches": True}
        for _ in range(args.compile_repeats):
            for name in build:
                path = Path(tempfile.mkdtemp(prefix="hcgl_aot_bench_")) / "cycle.pt2"
                parallel = aot_build.parallel_wrapper_build
                if name == "serial":
                    aot_build.parallel_wrapper_build = contextlib.nullcontext
                t = time.perf_counter()
                aot_build.compile_package(program, path, configs)
                build[name].append(time.perf_counter() - t)
                aot_build.parallel_wrapper_build = parallel
        print(f"package compile, inductor caches off, {args.compile_repeats} repeats:")
        for name, s in build.items():
            print(f"  {name:28s} median {statistics.median(s):6.2f} s   min {min(s):6.2f} s")


if __name__ == "__main__":
    main()
