"""The compiled path (`Runner(compile="aot")`) against the event-driven `Runner` on ship small H.

    python benchmarks/masked_engine.py [--batch 100 10] [--episodes 20] [--repeats 3] [--threads 1]
                                       [--compile aot|dynamo] [--skip-every-cycle]

Both drive the recipe's hierarchical graph (GPOMDP high level, PGPE low level, the paper's
settings) on the same env batch with the same seed; each repeat runs one ``learn(episodes)``
call of each, alternated in one process (this VM's speed drifts between minutes), after a
warm-up call of each that also compiles the masked cycle (``--compile aot``, the engine's
default: one package per variant, compiled or loaded from the package cache; ``dynamo``:
``torch.compile``). The masked engine runs twice: with the reset pass behind ``torch.cond``
(the compiled path's default) and on every cycle (``skip_idle_resets=False``, the ship-small
recipe's ``--masked-reset-pass every-cycle``). Printed: µs per control cycle, and the ratio to
the Runner.
The engines play the same episodes (same cycle counts: checked).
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

import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402


def make(cls: type, R: int, E: int, estimator: str, **kw: object) -> Runner:
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    graph = small.hierarchical_graph(env, R, small.make_parser().parse_args(["--gpomdp-estimator", estimator]))
    return cls(env, graph, seed=0, **kw)


def us_per_cycle(runner: Runner, episodes: int) -> tuple[float, int]:
    c0, t0 = runner.total_cycles, time.perf_counter()
    runner.learn(episodes)
    cycles = runner.total_cycles - c0
    return (time.perf_counter() - t0) / cycles * 1e6, cycles


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[100, 10], metavar=("RUNS", "ENVS"))
    p.add_argument("--episodes", type=int, default=20, help="episodes per run in each timed learn call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--estimator", default="2018", choices=["2018", "correct"])
    p.add_argument("--threads", type=int, default=1, help="torch threads (2: OpenMP kernels; only on a quiet machine)")
    p.add_argument("--compile", choices=["aot", "dynamo"], default="aot", help="how the masked cycle is compiled")
    p.add_argument("--skip-every-cycle", action="store_true", help="leave out the reset-pass-every-cycle variant")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    R, E = args.batch
    engines = {"Runner": make(Runner, R, E, args.estimator)}
    if not args.skip_every_cycle:
        engines["compiled, reset pass every cycle"] = make(Runner, R, E, args.estimator,
                                                               compile=args.compile, skip_idle_resets=False)
    engines["compiled"] = make(Runner, R, E, args.estimator, compile=args.compile)
    for name, runner in engines.items():  # warm-up (and compile)
        t0 = time.perf_counter()
        runner.learn(args.episodes)
        print(f"warm-up {name}: {time.perf_counter() - t0:.0f} s", flush=True)
        if getattr(runner, "_aot", None) is not None and runner._aot.failed:
            raise SystemExit(f"{name}: the AOT compile failed: the numbers would be the fallback's")
    times: dict[str, list[float]] = {name: [] for name in engines}
    for rep in range(args.repeats):
        cycles = {}
        for name, runner in engines.items():
            us, cycles[name] = us_per_cycle(runner, args.episodes)
            times[name].append(us)
        same = len(set(cycles.values())) == 1
        print(f"repeat {rep}: " + ", ".join(f"{n} {times[n][-1]:.0f} µs" for n in engines)
              + f" ({cycles['Runner']} cycles{'' if same else ', cycle counts differ: ' + str(cycles)})", flush=True)
    med = {n: statistics.median(v) for n, v in times.items()}
    print(f"\nship small H, batch [{R}, {E}], {args.threads} thread(s), learn({args.episodes}), "
          f"median of {args.repeats}")
    print("| engine | µs per cycle | speed-up |\n|---|---|---|")
    for n in engines:
        print(f"| {n} | {med[n]:.0f} | {med['Runner'] / med[n]:.2f}x |")


if __name__ == "__main__":
    main()
