"""What one ``torch.compile``'d call costs at the batch of a recipe, against eager ops.

    python benchmarks/compile_floor.py [--batch 100 10] [--calls 2000]

Times (1) one eager elementwise op, (2) the same op compiled (the fixed cost of entering a
compiled graph: guards, the wrapper, one kernel launch), and (3) a 16-op slice of a learning
block's per-cycle bookkeeping (masks, step counts, discounted returns) eagerly and compiled.
If (2) is several eager ops, compiling the graph's small regions between its host syncs
(``bool(mask.any())``) cannot pay; only long op runs without a sync (the Segway RK4 step) gain.
"""

from __future__ import annotations

import argparse
import time

import torch


def bookkeeping(active, steps, need_start, last, disc, ret, r):  # noqa: ANN001, ANN201
    cont = active & ~need_start
    steps = steps + cont.to(torch.int64)
    local_last = cont & (steps >= 100)
    ends = cont & (local_last | last)
    ret = torch.where(cont, ret + disc * r.to(torch.float64), ret)
    disc = torch.where(cont, disc * 0.99, disc)
    return steps, local_last, ends, ret.masked_fill(ends, 0.0), disc.masked_fill(ends, 1.0)


def per_call_us(fn, args: tuple, calls: int) -> float:  # noqa: ANN001
    for _ in range(50):
        fn(*args)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(*args)
    return (time.perf_counter() - t0) / calls * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[100, 10])
    p.add_argument("--calls", type=int, default=2000)
    args = p.parse_args()
    torch.set_num_threads(1)
    b = tuple(args.batch)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(b, generator=gen)
    state = (torch.rand(b, generator=gen) > 0.5, torch.randint(0, 100, b, generator=gen),
             torch.rand(b, generator=gen) > 0.9, torch.rand(b, generator=gen) > 0.99,
             torch.rand(b, generator=gen, dtype=torch.float64), torch.rand(b, generator=gen, dtype=torch.float64),
             torch.rand(b, generator=gen))

    def add_one(t):  # noqa: ANN001, ANN202
        return t + 1

    one_op = torch.compile(add_one, dynamic=False, fullgraph=True)
    sixteen = torch.compile(bookkeeping, dynamic=False, fullgraph=True)
    print(f"batch {list(b)}, 1 thread, {args.calls} calls")
    print("| call | eager µs | compiled µs |\n|---|---|---|")
    print(f"| one elementwise op | {per_call_us(add_one, (x,), args.calls):.1f} | "
          f"{per_call_us(one_op, (x,), args.calls):.1f} |")
    print(f"| 16-op bookkeeping slice | {per_call_us(bookkeeping, state, args.calls):.1f} | "
          f"{per_call_us(sixteen, state, args.calls):.1f} |")


if __name__ == "__main__":
    main()
