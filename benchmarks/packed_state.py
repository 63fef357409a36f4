"""Does packing the masked cycle's state into a few tensors make its compiled call cheaper?

    python benchmarks/packed_state.py [--batch 100 10] [--cycles 2000] [--repeats 3]

`benchmarks/compile_call_cost.py` found that a compiled call costs ~250 µs plus ~5 µs for
every tensor it reads and ~10 µs more for every tensor it rebinds, so the design note
(`docs/masked_engine.md`) asks the engine to own its state as a few packed tensors. This
script tests that on the hand-written masked ship-small H cycle of
`benchmarks/masked_cycle.py`, whose state is a dict of 35 tensors:

* **dict**: the cycle compiled as it is (it rebinds the dict's entries; dynamo replays
  those writes after each call);
* **packed, functional**: the same cycle behind one flat buffer per dtype (float32,
  int64, bool): the compiled function takes the buffers, views its tensors out of them,
  runs the cycle and returns new buffers (``torch.cat`` of the results);
* **packed, in place**: the same, but the results are copied back into the input
  buffers' slices (``copy_``), so nothing is reallocated and only the written slices move.

Each variant also runs in the toolkit's exact order (store, fit, act per level): two
compiled segments split at the high level's fit point, each level's fit compiled on its
own and called only on cycles where a run is due (one host flag per level), as
``masked_cycle.py``'s last row. Every variant starts from the same state and runs the same
cycles; the script checks that their states agree to float rounding before timing. µs per
cycle, median of the repeats, variants alternated within each repeat.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import masked_cycle as mc  # noqa: E402  (benchmarks/ is the script's folder)

from envs import ShipSteering  # noqa: E402

State = dict[str, torch.Tensor]


class Packing:
    """The layout of a state dict as one flat buffer per dtype: ``pack`` / ``unpack``."""

    def __init__(self, s: State) -> None:
        self.groups: dict[torch.dtype, list[tuple[str, torch.Size, int, int]]] = {}
        sizes: dict[torch.dtype, int] = {}
        for name, value in s.items():
            at = sizes.get(value.dtype, 0)
            self.groups.setdefault(value.dtype, []).append((name, value.shape, at, value.numel()))
            sizes[value.dtype] = at + value.numel()
        self.where = {name: (g, at) for g, layout in enumerate(self.groups.values()) for name, _, at, _ in layout}

    def pack(self, s: State) -> tuple[torch.Tensor, ...]:
        return tuple(torch.cat([s[name].reshape(-1) for name, *_ in layout]) for layout in self.groups.values())

    def unpack(self, bufs: tuple[torch.Tensor, ...]) -> State:
        return {name: buf[at:at + n].view(shape)
                for buf, layout in zip(bufs, self.groups.values()) for name, shape, at, n in layout}

    def write_back(self, bufs: tuple[torch.Tensor, ...], s: State, before: State) -> None:
        """Copy the entries of ``s`` that the step rebound into their slices of ``bufs``."""
        for buf, layout in zip(bufs, self.groups.values()):
            for name, _shape, at, n in layout:
                if s[name] is not before[name]:
                    buf[at:at + n].copy_(s[name].reshape(-1))


def packed_functional(step: Callable[[State], object], packing: Packing) -> Callable:
    def run(*bufs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        s = packing.unpack(bufs)
        step(s)
        return packing.pack(s)

    return run


def packed_in_place(step: Callable[[State], object], packing: Packing) -> Callable:
    def run(*bufs: torch.Tensor) -> None:
        s = packing.unpack(bufs)
        before = dict(s)
        step(s)
        packing.write_back(bufs, s, before)

    return run


def flag(packing: Packing, bufs: tuple[torch.Tensor, ...], name: str) -> bool:
    """One host read of a scalar flag of the packed state (no unpacking on the host)."""
    group, at = packing.where[name]
    return bool(bufs[group][at])


@dataclass
class Form:
    """One way to hold the state: how a step function is wrapped before compiling, how the
    state starts, how a compiled step is called on it (returning the state after the
    call), and how the host reads a flag of it."""

    wrap: Callable[[Callable[[State], object]], Callable]
    start: Callable[[State], object]
    call: Callable[[Callable, object], object]
    flag: Callable[[object, str], bool]


def forms(packing: Packing) -> dict[str, Form]:
    def call_dict(fn: Callable, s: State) -> State:
        fn(s)  # the dict's entries are rebound in place
        return s

    def call_in_place(fn: Callable, bufs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        fn(*bufs)
        return bufs

    packed_flag = partial(flag, packing)
    return {
        "dict of 35 tensors": Form(lambda f: f, lambda s: s, call_dict, lambda s, name: bool(s[name])),
        "packed, functional": Form(partial(packed_functional, packing=packing), packing.pack,
                                   lambda fn, bufs: fn(*bufs), packed_flag),
        "packed, in place": Form(partial(packed_in_place, packing=packing), packing.pack, call_in_place, packed_flag),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[100, 10], metavar=("RUNS", "ENVS"), help="R x E")
    p.add_argument("--cycles", type=int, default=2000, help="timed cycles per variant and repeat")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=0, compile_step=False)
    c, init = env._c, mc.start_state(R, E, env)
    opts = {"dynamic": False, "fullgraph": True}
    packing = Packing(mc.initial_state(R, E, env))

    def whole(s: State) -> None:
        mc.cycle(s, c, init)

    def seg_b(s: State) -> None:
        mc.act_and_step(s, c, init)

    states: dict[str, object] = {}  # each variant's state, threaded through its calls

    def whole_cycle(key: str, form: Form) -> Callable[[], None]:
        compiled = torch.compile(form.wrap(whole), **opts)
        states[key] = form.start(mc.initial_state(R, E, env))

        def run() -> None:
            states[key] = form.call(compiled, states[key])

        return run

    def split_cycle(key: str, form: Form) -> Callable[[], None]:
        """The toolkit's order: the high level's store, its fit where a run is due, the rest
        of the cycle, the low level's fit where a run is due."""
        store_h, fit_h, act_step, fit_l = (torch.compile(form.wrap(f), **opts)
                                           for f in (mc.high_store, mc.fit_high, seg_b, mc.fit_low))
        states[key] = form.start(mc.initial_state(R, E, env))

        def run() -> None:
            st = form.call(store_h, states[key])
            if form.flag(st, "due_h"):
                st = form.call(fit_h, st)
            st = form.call(act_step, st)
            if form.flag(st, "due_l"):
                st = form.call(fit_l, st)
            states[key] = st

        return run

    all_forms = forms(packing)
    variants: dict[str, Callable[[], None]] = {}
    for name, form in all_forms.items():
        variants[f"{name}, whole cycle"] = whole_cycle(f"{name}, whole cycle", form)
    for name, form in all_forms.items():
        variants[f"{name}, split at the fit points"] = split_cycle(f"{name}, split at the fit points", form)

    # compile everything and check that the six agree (fits are due after the first episodes)
    t0 = time.perf_counter()
    for _ in range(400):
        for fn in variants.values():
            fn()
    print(f"batch [{R}, {E}], 1 thread; compiling and 400 check cycles took {time.perf_counter() - t0:.0f} s")
    # the whole cycle has no fits; the split one fits when due: each packed form against its dict form
    ref_name = next(iter(all_forms))
    for cycle_kind in ("whole cycle", "split at the fit points"):
        ref = states[f"{ref_name}, {cycle_kind}"]
        for name in list(all_forms)[1:]:
            got = packing.unpack(states[f"{name}, {cycle_kind}"])
            for key in ("mu_h", "std_h", "mu_l", "sigma_l", "n_l", "n_h", "t", "state", "S_gr"):
                torch.testing.assert_close(got[key], ref[key], rtol=1e-4, atol=1e-4,
                                           msg=f"{name}, {cycle_kind}: {key}")
    fitted = int((states[f"{ref_name}, split at the fit points"]["std_h"] != 40.0).any(1).sum())
    print(f"states agree after 400 cycles; the split forms fitted the high level of {fitted} of {R} runs")

    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():
            for _ in range(50):
                fn()
            t0 = time.perf_counter()
            for _ in range(args.cycles):
                fn()
            times[name].append((time.perf_counter() - t0) / args.cycles * 1e6)
    base = statistics.median(times[f"{ref_name}, whole cycle"])
    print("| variant | µs per cycle (median) | repeats | vs dict, whole |\n|---|---|---|---|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| {name} | {med:.0f} | {' / '.join(f'{t:.0f}' for t in ts)} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
