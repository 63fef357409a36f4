"""Do the vectorised and the scalar AOT kernels compute the same cycle? Each against the eager
cycle, from the same state, cycle by cycle, on ship small H's recipe variant (runs at their own
pace through epochs 0-5).

    python benchmarks/masked_aot_kernels.py [--batch 50 10] [--episodes 200] [--cycles 8000]

The runner plays with the vectorised package; before each of its cycles, the eager cycle,
the vectorised package and the scalar package (``SCALAR_CONFIGS``) each play one cycle from
copies of that state. Prints, per state entry, the largest difference of each package from
the eager result over all cycles (float entries: max |difference|; integer and bool
entries: the most differing elements in one cycle) and in how many cycles one package was
100x further off than the other. Both packages compile on first use (minutes each).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.utils._pytree import tree_flatten, tree_flatten_with_path, tree_unflatten

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.masked import MaskedRunner  # noqa: E402
from hcgl_torch.masked.aot import SCALAR_CONFIGS, AOTCycle  # noqa: E402


class _Enough(Exception):
    pass


def _copy(S: dict) -> dict:
    leaves, spec = tree_flatten(S)
    return tree_unflatten([x.clone() for x in leaves], spec)


def _difference(a: torch.Tensor, b: torch.Tensor) -> float:
    if a.numel() == 0:
        return 0.0
    if a.is_floating_point():
        return float((a - b).abs().nan_to_num(float("inf")).max())
    return float((a != b).sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[50, 10], metavar=("RUNS", "ENVS"))
    p.add_argument("--episodes", type=int, default=200, help="learning episodes per epoch (evaluation: a quarter)")
    p.add_argument("--cycles", type=int, default=8000)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    runner = MaskedRunner(env, small.hierarchical_graph(env, R, small.make_parser().parse_args([])), seed=3,
                          compile="aot")
    vectorised, play = runner._aot, runner._cycle_fn
    scalar = AOTCycle(runner._masked_cycle, inductor_configs=SCALAR_CONFIGS)
    worst: dict[str, list] = {}  # entry: [vectorised, scalar, cycles scalar 100x worse, cycles vectorised 100x worse]
    flags_differ = [0, 0]
    n = [0]

    def cycle(S: dict) -> torch.Tensor:
        n[0] += 1
        if n[0] > args.cycles:
            raise _Enough
        ref, vec, sca = _copy(S), _copy(S), _copy(S)
        flags = [runner._masked_cycle(ref), vectorised(vec, runner._call_variant), scalar(sca, runner._call_variant)]
        flags_differ[0] += not torch.equal(flags[0], flags[1])
        flags_differ[1] += not torch.equal(flags[0], flags[2])
        for (path, want), got_v, got_s in zip(tree_flatten_with_path(ref)[0], tree_flatten(vec)[0],
                                              tree_flatten(sca)[0]):
            name = ".".join(str(getattr(k, "key", k)) for k in path)
            w = worst.setdefault(name, [0.0, 0.0, 0, 0])
            dv, ds = _difference(want, got_v), _difference(want, got_s)
            w[0], w[1] = max(w[0], dv), max(w[1], ds)
            w[2] += ds > 100 * dv + 1e-5
            w[3] += dv > 100 * ds + 1e-5
        return play(S)

    runner._cycle_fn = cycle
    try:
        runner.run_epochs([0, 1, 2, 3, 4, 5], args.episodes, max(1, args.episodes // 4))
    except _Enough:
        pass
    print(f"{min(n[0], args.cycles)} cycles at {R} x {E}; packages compiled {vectorised.compiled + scalar.compiled}; "
          f"cycles whose flags differ from eager: vectorised {flags_differ[0]}, scalar {flags_differ[1]}")
    print("| state entry | vectorised | scalar | scalar 100x worse | vectorised 100x worse |\n|---|---|---|---|---|")
    for name, (dv, ds, s_worse, v_worse) in sorted(worst.items(), key=lambda kv: -max(kv[1][:2])):
        if dv or ds:
            print(f"| {name} | {dv:.3g} | {ds:.3g} | {s_worse} | {v_worse} |")
    print(f"the other {sum(1 for w in worst.values() if not (w[0] or w[1]))} entries: equal to eager in every cycle")


if __name__ == "__main__":
    main()
