"""Runs in step against runs on their own (``Runner.run_epochs``): cycles and wall clock.

    python benchmarks/async_epochs.py [--runs 100] [--envs 10] [--epochs 2] [--episodes 200] [--repeats 2]
                                      [--engine runner|masked]

Plays ship-small H_GPOMDP_PGPE, built as ``recipes/ship_steering_small.py`` does (eager env
step), for epochs 0..``--epochs`` both ways, alternating, in one process: in step
(``learn`` / ``evaluate`` in turn: every phase ends with the batch's slowest run) and with
every run on its own (``run_epochs``: a run goes on as soon as its own phase ends). Prints
the cycles and seconds of each (median over repeats) and their ratios, and checks that both
give every run the same J and L. With ``--engine masked`` both protocols run on the compiled
``Runner(compile="aot")`` (after an untimed warm-up of each that compiles its cycles); its two
protocols use different compiled graphs, whose rounding makes some runs' trajectories drift
apart, so it prints how many (run, epoch) values differ instead of checking them.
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
from hcgl_torch import Runner  # noqa: E402


def play(on_their_own: bool, args: argparse.Namespace, epochs: int | None = None, episodes: int | None = None,
         eval_episodes: int | None = None) -> tuple[int, float, torch.Tensor]:
    """(cycles, seconds, per-run J and L ``[R, epochs, 2]``) of one protocol."""
    env = ShipSteering(small=True, batch_size=[args.runs, args.envs], seed=0, compile_step=False)
    recipe_args = small.make_parser().parse_args(["--runs", str(args.runs)])
    graph = small.hierarchical_graph(env, args.runs, recipe_args)
    runner = Runner(env, graph, seed=0, compile="aot") if args.engine == "masked" else Runner(env, graph, seed=0)
    epochs = list(range((args.epochs if epochs is None else epochs) + 1))
    episodes = args.episodes if episodes is None else episodes
    eval_episodes = args.eval_episodes if eval_episodes is None else eval_episodes
    t0 = time.perf_counter()
    if on_their_own:
        stats = runner.run_epochs(epochs, episodes, eval_episodes)
    else:
        stats = []
        for epoch in epochs:
            if epoch > 0:
                runner.learn(episodes)
            stats.append(runner.evaluate(eval_episodes))
    dt = time.perf_counter() - t0
    return runner.total_cycles, dt, torch.stack([torch.stack([s.J, s.L], 1) for s in stats], 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--envs", type=int, default=10)
    p.add_argument("--epochs", type=int, default=2, help="learning epochs after the evaluation of epoch 0")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--engine", choices=["runner", "masked"], default="runner")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), ship small H, R x E = {args.runs} x {args.envs}, "
          f"epochs 0..{args.epochs}, {args.episodes} learning / {args.eval_episodes} evaluation episodes, "
          f"engine {args.engine}")
    if args.engine == "masked":
        for mode in (False, True):
            t0 = time.perf_counter()
            play(mode, args, epochs=1, episodes=2, eval_episodes=1)
            print(f"warm-up ({'on their own' if mode else 'in step'}): {time.perf_counter() - t0:.0f} s", flush=True)
    results: dict[bool, list[tuple[int, float]]] = {False: [], True: []}
    reference = None
    for _ in range(args.repeats):
        for mode in (False, True):  # alternated, so that both see the same machine
            cycles, seconds, jl = play(mode, args)
            results[mode].append((cycles, seconds))
            print(f"{'on their own' if mode else 'in step'}: {cycles} cycles, {seconds:.1f} s", flush=True)
            if reference is None:
                reference = jl
            if args.engine == "runner":
                torch.testing.assert_close(jl, reference, rtol=1e-6, atol=1e-6)
            else:  # two compiled graphs round differently, and trajectories drift apart from there
                off = ~torch.isclose(jl, reference, rtol=1e-6, atol=1e-6)
                print(f"  {int(off.any(-1).sum())} of {off.shape[0] * off.shape[1]} (run, epoch) J/L differ "
                      f"from the first play; mean J per epoch {jl[..., 0].mean(0).tolist()}", flush=True)
    rows = {}
    for mode, label in ((False, "in step"), (True, "on their own")):
        cycles = results[mode][0][0]
        seconds = statistics.median(s for _, s in results[mode])
        rows[mode] = (cycles, seconds)
        print(f"{label:>13}: {cycles:8d} cycles  {seconds:7.1f} s  {1e3 * seconds / cycles:5.2f} ms/cycle")
    (c0, s0), (c1, s1) = rows[False], rows[True]
    same = "same J and L per run" if args.engine == "runner" else "J and L as printed above"
    print(f"ratio in step / on their own: cycles {c0 / c1:.2f}x, wall clock {s0 / s1:.2f}x; {same}")


if __name__ == "__main__":
    main()
