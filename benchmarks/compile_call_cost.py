"""What a compiled call costs as its state grows: tensors read, and tensors rebound.

    python benchmarks/compile_call_cost.py [--batch 1000] [--tensors 8 64 256] [--calls 1000]

A control cycle compiled as one or a few calls carries the whole graph state in and out.
This times a function that reads N state tensors ``[B]`` (two elementwise ops on each, added
into a running sum), compiled (``fullgraph``, static shapes) and eager, with the state as one
flat dict or as 8 nested dicts, and with or without writing each result back into the
dict (what a block's state update is to dynamo: a rebound input, i.e. one more graph
output and a Python-side write after the call). Printed: µs per call.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compile_floor import per_call_us  # noqa: E402  (benchmarks/ is the script's folder)


def make_state(n: int, batch: int, nested: bool) -> dict:
    flat = {f"t{i}": torch.rand(batch) for i in range(n)}
    if not nested:
        return flat
    keys = list(flat)
    return {f"block{j}": {k: flat[k] for k in keys[j::8]} for j in range(8)}


def make_update(nested: bool, rebind: bool):  # noqa: ANN201
    def update(state: dict) -> torch.Tensor:
        groups = list(state.values()) if nested else [state]
        total = None
        for group in groups:
            for key in list(group):
                x = group[key] * 1.0001 + 0.1
                if rebind:
                    group[key] = x
                total = x if total is None else total + x
        return total

    return update


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--tensors", type=int, nargs="+", default=[8, 64, 256])
    p.add_argument("--calls", type=int, default=1000)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"B = {args.batch}, 1 thread, µs per call")
    print("| tensors | layout | rebound | eager | compiled |\n|---|---|---|---|---|")
    for n in args.tensors:
        for nested in (False, True):
            for rebind in (False, True):
                torch._dynamo.reset()  # each case is its own function: no shared recompile budget
                fn = make_update(nested, rebind)
                compiled = torch.compile(fn, fullgraph=True, dynamic=False)
                eager_us = per_call_us(fn, (make_state(n, args.batch, nested),), args.calls)
                compiled_us = per_call_us(compiled, (make_state(n, args.batch, nested),), args.calls)
                print(f"| {n} | {'8 nested dicts' if nested else 'flat dict'} | {'yes' if rebind else 'no'} | "
                      f"{eager_us:.0f} | {compiled_us:.0f} |", flush=True)


if __name__ == "__main__":
    main()
