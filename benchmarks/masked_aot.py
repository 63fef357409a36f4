"""The masked cycle compiled ahead of time (AOTInductor) against torch.compile, or against an
AOT package with other kernels, on ship small H (or ship big H).

    python benchmarks/masked_aot.py [--against dynamo|scalar|tail-vec] [--graph small|big] [--batch 100 10]
                                    [--block 50] [--episodes 20] [--threads 1] [--cold]

One ``Runner(compile="aot")`` plays ``learn(episodes)`` twice (the first untimed: it compiles both
backends, minutes on a cold cache) with its cycle function switching between the two
backends every ``--block`` cycles, so that both see the same states and the same drift of
this VM's speed. ``--against dynamo``: ``torch.compile``; ``--against scalar``: an AOT package
with scalar kernels (``SCALAR_CONFIGS``) instead of inductor's vectorised ones; ``--against
tail-vec``: one whose vectorised loops end in masked-vector tails (``cpp.enable_loop_tail_vec``,
inductor's default) instead of the scalar kernel. ``--cold``: both AOT packages are
compiled into new temporary caches with inductor's caches off, and their compile seconds printed.
Both compute the same cycle: their J must agree (to rounding). Prints µs per cycle
(median, p10, mean) of each backend, the ratio, and how often an AOT output had to be
copied into the strides its package expects.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_big as big  # noqa: E402
import ship_steering_small as small  # noqa: E402

import hcgl_torch.engine.aot as aot_module  # noqa: E402
from envs import ShipSteering  # noqa: E402
from hcgl_torch.compiling import maybe_compile  # noqa: E402
from hcgl_torch.engine.aot import INDUCTOR_CONFIGS, SCALAR_CONFIGS, AOTCycle  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402

#: --against -> inductor options of the other AOT package
OTHER_CONFIGS = {"scalar": SCALAR_CONFIGS, "tail-vec": {**INDUCTOR_CONFIGS, "cpp.enable_loop_tail_vec": True}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--against", choices=["dynamo", *OTHER_CONFIGS], default="dynamo")
    p.add_argument("--graph", choices=["small", "big"], default="small", help="ship small H or ship big H")
    p.add_argument("--batch", type=int, nargs=2, default=[100, 10], metavar=("RUNS", "ENVS"))
    p.add_argument("--block", type=int, default=50, help="cycles per backend before switching")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cold", action="store_true", help="compile both AOT packages with inductor's caches off")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    R, E = args.batch
    recipe = small if args.graph == "small" else big
    env = ShipSteering(small=args.graph == "small", batch_size=[R, E], seed=0)
    runner = Runner(env, recipe.hierarchical_graph(env, R, recipe.make_parser().parse_args([])), seed=3,
                          compile="aot")
    aot = runner._cycle_fn
    if args.against == "dynamo":
        other_name, other = "torch.compile", maybe_compile(runner._masked_cycle, True)
    else:
        package = AOTCycle(runner._masked_cycle, inductor_configs=OTHER_CONFIGS[args.against])
        other_name, other = f"{args.against} aot", lambda S: package(S, runner._call_variant)
    compiles: dict[str, list[float]] = {other_name: [], "aot": []}
    name = other_name  # the backend playing the current cycle
    if args.cold:
        packages = [runner._aot] + ([package] if args.against != "dynamo" else [])
        for cold in packages:
            cold.cache_dir = Path(tempfile.mkdtemp(prefix="hcgl_aot_bench_"))
            cold.inductor_configs["force_disable_caches"] = True
        compile_package = aot_module.compile_package

        def timed_compile(*a, **k) -> None:  # noqa: ANN002, ANN003
            t = time.perf_counter()
            compile_package(*a, **k)
            compiles[name].append(time.perf_counter() - t)

        aot_module.compile_package = timed_compile
    times: dict[str, list[float]] = {other_name: [], "aot": []}
    n = [0]

    def cycle(S: dict) -> torch.Tensor:
        nonlocal name
        name = "aot" if (n[0] // args.block) % 2 else other_name
        n[0] += 1
        t0 = time.perf_counter()
        flags = (aot if name == "aot" else other)(S)
        times[name].append(time.perf_counter() - t0)
        return flags

    runner._cycle_fn = cycle
    t0 = time.perf_counter()
    runner.learn(args.episodes)
    print(f"warm-up learn({args.episodes}): {time.perf_counter() - t0:.1f} s (compiles; AOT packages compiled "
          f"{runner._aot.compiled}, loaded from disk {runner._aot.loaded_from_disk})", flush=True)
    for v in times.values():
        v.clear()
    stats = runner.learn(args.episodes)
    med = {}
    for name, v in times.items():
        s = sorted(v)
        med[name] = statistics.median(s)
        print(f"{name:>13}: {len(s)} cycles, median {med[name] * 1e6:,.0f} µs, p10 {s[len(s) // 10] * 1e6:,.0f}, "
              f"mean {statistics.fmean(s) * 1e6:,.0f}")
    print(f"{other_name} / aot (median): {med[other_name] / med['aot']:.2f}x; AOT outputs re-strided: "
          f"{runner._aot.restrided}; J {stats.J.mean():.4f}")
    for name, s in compiles.items():
        if s:
            print(f"{name:>13}: package compile {', '.join(f'{x:.1f}' for x in s)} s (inductor's caches off)")


if __name__ == "__main__":
    main()
