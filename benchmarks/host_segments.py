"""A graph with a host-side agent on each execution mode of the one Runner.

Ship small's hierarchy with the paper's GPOMDP high level and a deep low level (SB3 SAC by
default; ``--low-agent torchrl-sac`` for the batched TorchRL one) on ``Runner(compile=None)``
(event driven), ``compile="eager"`` (the masked cycle, the deep agent called on the host) and
``compile="dynamo"`` (the masked cycle compiled around the host calls, which are graph
breaks). Prints µs per control cycle after a warm-up call (compilation excluded), the modes
alternated ``--repeats`` times, their medians and ratios to the first mode. The deep agent's
updates dominate a cycle; the numbers say what the compiled segments around it save or cost.

Run: ``python benchmarks/host_segments.py [--runs 2 --envs 5 --episodes 6 --low-agent sb3-sac]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402


def build(args: argparse.Namespace, mode: str | None) -> Runner:
    env = ShipSteering(small=True, batch_size=[args.runs, args.envs], seed=0)
    recipe_args = small.make_parser().parse_args(["--low-agent", args.low_agent])
    graph = small.hierarchical_graph(env, args.runs, recipe_args)
    return Runner(env, graph, seed=args.seed, compile=mode)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--envs", type=int, default=5)
    p.add_argument("--episodes", type=int, default=6, help="episodes per run of the timed learn call")
    p.add_argument("--low-agent", default="sb3-sac")
    p.add_argument("--modes", default="none,eager,dynamo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    modes = args.modes.split(",")
    runners = {name: build(args, None if name == "none" else name) for name in modes}
    for runner in runners.values():
        runner.learn(args.envs)  # warm-up: compiles, fills the replay past learning_starts
    times: dict[str, list[float]] = {name: [] for name in modes}
    for _ in range(args.repeats):  # alternated: the machine's speed drifts
        for name, runner in runners.items():
            cycles, t = runner.total_cycles, time.perf_counter()
            stats = runner.learn(args.episodes)
            times[name].append(1e6 * (time.perf_counter() - t) / (runner.total_cycles - cycles))
            print(f"  compile={name:7s} {times[name][-1]:9.0f} us/cycle  J {stats.J.mean():.2f}", flush=True)
    base = statistics.median(times[modes[0]])
    for name in modes:
        us = statistics.median(times[name])
        print(f"compile={name:7s} median {us:9.0f} us/cycle  x{us / base:.2f} of compile={modes[0]}")

if __name__ == "__main__":
    main()
