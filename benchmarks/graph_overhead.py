"""Per-cycle overhead of the engine: a 6-block graph at several batch sizes.

Measures (threads pinned) the graph pass alone (``graph.step`` on a fixed tensordict)
and a full runner cycle on the trivial CounterEnv (env step + graph pass + bookkeeping).

    python benchmarks/graph_overhead.py [--threads 1] [--batches 1 4096]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from hcgl_torch import PID, ControlGraph, FunctionBlock, RewardAccumulator, Runner, SampleHold
from hcgl_torch.keys import Frame
from hcgl_torch.testing import CounterEnv


def six_block_graph(env: CounterEnv) -> ControlGraph:
    return ControlGraph([
        FunctionBlock(lambda o: torch.remainder(o[..., 0], 5) == 0, ["observation"], [("tick", "alarm")],
                      name="tick"),
        RewardAccumulator("acc", "reward", reset_keys=[("tick", "alarm")], gamma=0.99),
        SampleHold("hold", ["observation"], ["origin"], alarm_keys=[("tick", "alarm")]),
        FunctionBlock(lambda o, h: o - h, ["observation", "origin"], ["err"], name="err"),
        PID("pid", "err", "u", kp=1.0, ki=0.1, kd=0.01),
        FunctionBlock(lambda u, a: 0.0 * u + 0.0 * a, ["u", "acc"], ["action"], name="out"),
    ], env=env, check_finite=False)


def time_it(fn, repeats: int, inner: int) -> float:
    """Median seconds per call over ``repeats`` blocks of ``inner`` calls."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--inner", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {args.threads}")
    print(f"{'batch':>6} {'graph pass us':>14} {'runner cycle us':>16} {'env steps/s':>12}")
    for b in args.batches:
        t_pass, t_cycle = measure(b, args.repeats, args.inner)
        print(f"{b:>6} {t_pass * 1e6:>14.1f} {t_cycle * 1e6:>16.1f} {b / t_cycle:>12.0f}")


def measure(b: int, repeats: int, inner: int) -> tuple[float, float]:
    """Seconds per graph pass and per runner cycle at batch ``[1, b]``."""
    env = CounterEnv((1, b), horizon=10**9)
    graph = six_block_graph(env)
    runner = Runner(env, graph)
    td = env.reset()
    ones = torch.ones(td.batch_size, dtype=torch.bool)
    runner.state = graph.new_state()
    frame = Frame.from_tensordict(td)
    graph.run_pass(frame, runner.state, first=ones, last=~ones, live=ones)
    td.set("action", frame[("action",)])
    zeros = ~ones
    t_pass = time_it(lambda: graph.run_pass(frame, runner.state, zeros, zeros, ones, any_first=False,
                                            all_live=True), repeats, inner)
    state = {"td": td}

    def cycle():
        state["td"], _ = runner._cycle(state["td"], ones, True)

    return t_pass, time_it(cycle, repeats, inner)

if __name__ == "__main__":
    main()
