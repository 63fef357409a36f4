"""A 6-block graph cycle at small batches: the masked engine (one AOT call) against the Runner.

    python benchmarks/masked_six_blocks.py [--batches 1 16 256] [--repeats 5] [--episodes 2]

The graph of ``benchmarks/graph_overhead.py`` (an alarm, a reward accumulator reset by it, a
sample-and-hold gated by it, an error, a PID, an output), on ShipSteering small at batch
``[1, b]``: there the env is the trivial CounterEnv, which has no pure step, so the masked
engine cannot run it. Each cycle here is a whole control cycle: the env step, the graph
pass, the episode bookkeeping and the reset pass (on every cycle, state in place).

Both runners play ``evaluate(--episodes)`` calls, alternated; printed: the median µs per
cycle of each (the host loop's Python included) and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from envs import ShipSteering
from hcgl_torch import PID, ControlGraph, FunctionBlock, RewardAccumulator, Runner, SampleHold


def six_block_graph(env: ShipSteering) -> ControlGraph:
    """``graph_overhead.six_block_graph`` on the ship's 4-dim observation and 1-dim action."""
    return ControlGraph([
        FunctionBlock(lambda o: torch.remainder(torch.floor(o[..., 0]), 5) == 0, ["observation"],
                      [("tick", "alarm")], name="tick"),
        RewardAccumulator("acc", "reward", reset_keys=[("tick", "alarm")], gamma=0.99),
        SampleHold("hold", ["observation"], ["origin"], alarm_keys=[("tick", "alarm")]),
        FunctionBlock(lambda o, h: o - h, ["observation", "origin"], ["err"], name="err"),
        PID("pid", "err", "u", kp=1.0, ki=0.1, kd=0.01),
        FunctionBlock(lambda u, a: 0.01 * u[..., 2:3] + 0.0 * a.reshape(u.shape[:-1] + (1,)), ["u", "acc"],
                      ["action"], name="out"),
    ], env=env, check_finite=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--episodes", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread")
    print("| batch | Runner µs per cycle | masked (AOT) µs per cycle | ratio |\n|---|---|---|---|")
    for b in args.batches:
        runners = {}
        for name, cls, kw in (("runner", Runner, {}), ("masked", Runner,
                                                        {"compile": "aot", "skip_idle_resets": False})):
            env = ShipSteering(small=True, batch_size=[1, b], seed=1)
            runners[name] = cls(env, six_block_graph(env), seed=1, **kw)
            runners[name].evaluate(1, log=False)  # compiles or loads the package
        if runners["masked"]._aot.failed:
            raise SystemExit("the AOT compile failed: the numbers would be the fallback's")
        times: dict[str, list[float]] = {name: [] for name in runners}
        for _ in range(args.repeats):
            for name, runner in runners.items():
                c0, t = runner.total_cycles, time.perf_counter()
                runner.evaluate(args.episodes, log=False)
                times[name].append((time.perf_counter() - t) / max(runner.total_cycles - c0, 1) * 1e6)
        a, m = statistics.median(times["runner"]), statistics.median(times["masked"])
        print(f"| {b} | {a:,.1f} | {m:,.1f} | {a / m:.1f}x |")


if __name__ == "__main__":
    main()
