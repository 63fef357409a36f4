"""Ship big Ghavamzadeh on the Runner: ms per control cycle and per learn call, two source trees alternated.

    python benchmarks/ghavamzadeh_cycle.py [--trees /tmp/ghav_base .] [--runs 10 50] [--episodes 50]

Each measurement is a fresh process (one thread) that imports the recipe, the toolkit and the
envs from one tree (``--trees``; the first is the baseline), builds the recipe's graph at
``runs x 50`` envs in float64 with its epsilon schedule as the per-cycle callback (epsilon
decaying, as from epoch 6), plays one warm-up ``learn`` of one episode per element, then times
``learn(--episodes)``: the time of an epoch when ``--episodes`` is the recipe's 800. The trees
alternate ``--repeats`` times per run count. Every tree must give the same numbers: the script
prints a digest of J, L and every learned parameter after the timed call and says whether the
trees agree (the cycles then agree too).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child(tree: str, runs: int, envs: int, episodes: int) -> dict:
    """One measurement in this process, everything imported from ``tree``."""
    sys.path[:0] = [str(Path(tree) / "recipes"), str(tree)]
    import torch

    torch.set_num_threads(1)
    import ship_steering_big as big

    from envs import ShipSteering
    from hcgl_torch import Runner

    args = big.make_parser().parse_args(["--setting", "ghavamzadeh", "--runs", str(runs), "--envs", str(envs)])
    env = ShipSteering(small=False, batch_size=[runs, envs], seed=0, dtype=torch.float64, compile_step=False)
    graph = big.ghavamzadeh_graph(env, runs, args)
    schedule = big.EpsilonSchedule(runs, episodes, hold_epochs=0)
    runner = Runner(env, graph, seed=0)
    schedule.before_epoch(1, graph)
    runner.learn(envs, callback=schedule)  # warm-up: buffers grow, first fits
    c0, t0 = runner.total_cycles, time.perf_counter()
    stats = runner.learn(episodes, callback=schedule)
    seconds = time.perf_counter() - t0
    cycles = runner.total_cycles - c0
    digest = hashlib.sha256()
    for x in (stats.J, stats.L, *(p.detach() for p in graph.parameters())):
        digest.update(x.contiguous().numpy().tobytes())
    return {"seconds": seconds, "cycles": cycles, "steps": int(stats.steps.sum()), "digest": digest.hexdigest()[:16]}


def measure(tree: str, runs: int, envs: int, episodes: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(tree).resolve())}
    cmd = [sys.executable, __file__, "--child", str(Path(tree).resolve()), "--runs", str(runs), "--envs", str(envs),
           "--episodes", str(episodes)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trees", nargs="+", default=[str(ROOT)], help="source trees (the first is the baseline)")
    p.add_argument("--runs", nargs="+", type=int, default=[10, 50])
    p.add_argument("--envs", type=int, default=50)
    p.add_argument("--episodes", type=int, default=50, help="learning episodes per run in the timed call")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.runs[0], args.envs, args.episodes)))
        return
    print(f"ship big Ghavamzadeh, Runner, float64, E = {args.envs}, learn({args.episodes}) after a warm-up; "
          f"one thread; trees alternated x {args.repeats}")
    print(f"{'runs':>5} {'tree':>28} {'cycles':>7} {'ms/cycle':>9} {'s/call':>8} {'env-steps/s':>12}  digest")
    for runs in args.runs:
        got: dict[str, list[dict]] = {t: [] for t in args.trees}
        for _ in range(args.repeats):
            for tree in args.trees:
                got[tree].append(measure(tree, runs, args.envs, args.episodes))
        base = None
        for tree, ms in got.items():
            best = min(m["seconds"] for m in ms)
            med = statistics.median(m["seconds"] for m in ms)
            m = ms[0]
            base = base or med
            print(f"{runs:>5} {tree[-28:]:>28} {m['cycles']:>7} {1e3 * best / m['cycles']:>9.2f} {med:>8.1f} "
                  f"{m['steps'] / best:>12,.0f}  {m['digest']}  (median {med:.1f} s, {base / med:.2f}x the first)")
        digests = {m["digest"] for ms in got.values() for m in ms}
        print(f"{'':>5} same numbers in every tree: {len(digests) == 1}", flush=True)


if __name__ == "__main__":
    main()
