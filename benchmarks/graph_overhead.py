"""Per-cycle overhead of the engine: a 6-block graph at several batch sizes.

Measures (threads pinned) the graph pass alone (``graph.run_pass`` on a fixed frame)
and a full runner cycle on the trivial CounterEnv (env step + graph pass + bookkeeping),
eagerly and with ``ControlGraph(compile_pass=True)`` (``--no-compile``: eager only), the
two measured alternately in one process.

    python benchmarks/graph_overhead.py [--threads 1] [--batches 1 4096] [--no-compile]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from hcgl_torch import PID, ControlGraph, FunctionBlock, RewardAccumulator, Runner, SampleHold
from hcgl_torch.keys import Frame
from hcgl_torch.testing import CounterEnv


def six_block_graph(env: CounterEnv, compile_pass: bool = False) -> ControlGraph:
    return ControlGraph([
        FunctionBlock(lambda o: torch.remainder(o[..., 0], 5) == 0, ["observation"], [("tick", "alarm")],
                      name="tick"),
        RewardAccumulator("acc", "reward", reset_keys=[("tick", "alarm")], gamma=0.99),
        SampleHold("hold", ["observation"], ["origin"], alarm_keys=[("tick", "alarm")]),
        FunctionBlock(lambda o, h: o - h, ["observation", "origin"], ["err"], name="err"),
        PID("pid", "err", "u", kp=1.0, ki=0.1, kd=0.01),
        FunctionBlock(lambda u, a: 0.0 * u + 0.0 * a, ["u", "acc"], ["action"], name="out"),
    ], env=env, check_finite=False, compile_pass=compile_pass)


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
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the compiled pass (a C++ compiler is needed)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {args.threads}")
    modes = [False, True] if args.compile else [False]
    print("| batch | mode | graph pass µs | runner cycle µs | env steps/s |\n|---|---|---|---|---|")
    for b in args.batches:
        made = {mode: setup(b, mode) for mode in modes}  # compiled before any timing
        samples: dict[bool, list[tuple[float, float]]] = {mode: [] for mode in modes}
        for _ in range(args.repeats):  # alternate the modes: the VM's speed drifts
            for mode in modes:
                samples[mode].append((time_it(made[mode][0], 1, args.inner), time_it(made[mode][1], 1, args.inner)))
        for mode in modes:
            t_pass = statistics.median(p for p, _ in samples[mode])
            t_cycle = statistics.median(c for _, c in samples[mode])
            name = "compiled" if mode else "eager"
            print(f"| {b} | {name} | {t_pass * 1e6:.1f} | {t_cycle * 1e6:.1f} | {b / t_cycle:,.0f} |")


def setup(b: int, compile_pass: bool):  # noqa: ANN201
    """A graph pass and a runner cycle at batch ``[1, b]``, as two argument-less callables
    (called a few times already, so a compiled pass has compiled its variants)."""
    env = CounterEnv((1, b), horizon=10**9)
    graph = six_block_graph(env, compile_pass)
    runner = Runner(env, graph)
    td = env.reset()
    ones = torch.ones(td.batch_size, dtype=torch.bool)
    runner.state = graph.new_state()
    frame = Frame.from_tensordict(td)
    graph.run_pass(frame, runner.state, first=ones, last=~ones, live=ones)
    td.set("action", frame[("action",)])
    zeros = ~ones

    def graph_pass():
        graph.run_pass(frame, runner.state, zeros, zeros, ones, any_first=False, all_live=True)

    state = {"td": td}

    def cycle():
        state["td"], _ = runner._cycle(state["td"], ones, True)

    for _ in range(3):
        graph_pass()
        cycle()
    return graph_pass, cycle


if __name__ == "__main__":
    main()
