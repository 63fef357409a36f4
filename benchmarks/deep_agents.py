"""SAC on gymnasium Pendulum-v1 for a fixed number of env steps: plain SB3 ``learn`` against the
graph's deep agents (the SB3 adapter at R = 1, the TorchRL agent at R = 1, 8, 32).

Every configuration learns ``--steps`` env steps per run with the same settings as
``recipes/pendulum.py --agent ...-sac`` (64-64 MLPs, lr 1e-3, batch 256, 100 warm-up steps, one
gradient step per env step); only ``learn`` / ``runner.learn`` is timed (building the models
is not). The configurations are measured in turn, ``--repeats`` times in rotated order (this
VM's speed drifts between minutes), one torch thread; with ``--chunk N`` each repeat builds
every configuration and lets them learn N episodes each in turn until all are done, so that
the load of other jobs, which on a busy shared machine drifts within seconds, falls on all of
them alike (whole calls one after another then gave ratios 1.5x apart between repeats). Each
is timed by the wall clock and by the process's CPU time: with one thread the CPU seconds are
the work done, which other jobs on a shared machine inflate less than the wall clock
(``--clock`` picks the one the rates and ratios use). The table shows each one's best and
median time, env steps/s in total and per run, and the ratios the goals are about: each
adapter at R = 1 against plain SB3 (goal <= 1.3x), and the TorchRL agent at R = 32 against 32
plain SB3 runs one after another (their time estimated as 32 x one run's; goal >= 10x the
total steps/s).

    python benchmarks/deep_agents.py [--steps 2000] [--runs 1 8 32] [--repeats 2] [--clock cpu] [--chunk 1]

``--ship-small RUNS EPISODES`` times ship small H_GPOMDP_SAC's fits instead (its TorchRL SAC low
level with 10 elements per run, whose runs fit unaligned: :func:`ship_small_fits`).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for path in (ROOT, ROOT / "recipes"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))


EPISODE_STEPS = 200  # Pendulum-v1's time limit


def plain_sb3(steps: int, seed: int, hidden: tuple[int, ...]):  # noqa: ANN201
    """A plain SB3 SAC on gymnasium Pendulum-v1 (replay buffer for ``steps`` steps) and the
    call that learns a number of episodes (continuing the same run on later calls)."""
    import gymnasium
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", gymnasium.make("Pendulum-v1"), learning_rate=1e-3, batch_size=256, learning_starts=100,
                buffer_size=max(steps, 1000), gamma=0.99, tau=0.005, train_freq=1, gradient_steps=1,
                policy_kwargs={"net_arch": list(hidden)}, seed=seed, device="cpu", verbose=0)
    # reset_num_timesteps=False: a later call continues the same run (its episode, its counts);
    # the first call is learn(total_timesteps=...) from scratch either way
    return lambda episodes: model.learn(total_timesteps=episodes * EPISODE_STEPS, reset_num_timesteps=False)


def graph_agent(spec: str, runs: int, steps: int, seed: int, hidden: tuple[int, ...]):  # noqa: ANN201
    """``recipes/pendulum.py``'s graph for ``spec`` over R = ``runs`` runs that learn ``steps``
    steps each, and the call that learns a number of episodes per run (``runner.learn``)."""
    import pendulum

    from envs.gym_runs import GymRunsEnv
    from hcgl_torch import Runner

    env = GymRunsEnv("Pendulum-v1", runs=runs, envs=1, seed=seed)
    graph = pendulum.build_graph(env, spec, steps, hidden)
    runner = Runner(env, graph, seed=seed)
    return runner.learn


def ship_small_fits(runs: int, episodes: int) -> None:
    """Ship small H_GPOMDP_SAC (``recipes/ship_steering_small.py``'s setting, its 10 elements
    per run): the CPU time per cycle and per fit of its TorchRL SAC low level over
    ``episodes`` learning episodes, and the share of gradient steps that only some runs take
    (what the k-run copies of :class:`~hcgl_torch.agents.torchrl_subset.RunSubsets` save)."""
    import ship_steering_small as ship

    from envs.ship_steering import ShipSteering
    from hcgl_torch import Runner
    from hcgl_torch.agents.torchrl_batched import BatchedTorchRLAgent

    args = ship.make_parser().parse_args(["--setting", "H_GPOMDP_SAC", "--runs", str(runs)])
    env = ShipSteering(small=True, batch_size=[runs, args.envs], seed=0)
    graph = ship.hierarchical_graph(env, runs, args)
    counts = {"fits": 0, "fit_s": 0.0, "steps": 0, "run_steps": 0}
    fit, update = BatchedTorchRLAgent.fit, BatchedTorchRLAgent._update

    def timed_fit(agent, run_mask):  # noqa: ANN001, ANN202
        c0 = time.process_time()
        out = fit(agent, run_mask)
        if out:
            counts["fits"] += 1
            counts["fit_s"] += time.process_time() - c0
        return out

    def counted_update(agent, active, index):  # noqa: ANN001, ANN202
        counts["steps"] += 1
        counts["run_steps"] += int(active.sum())
        return update(agent, active, index)

    BatchedTorchRLAgent.fit, BatchedTorchRLAgent._update = timed_fit, counted_update
    runner = Runner(env, graph, seed=0)
    c0 = time.process_time()
    result = runner.learn(episodes)
    cpu = time.process_time() - c0
    BatchedTorchRLAgent.fit, BatchedTorchRLAgent._update = fit, update
    cycles = runner.total_cycles
    print(f"ship small H_GPOMDP_SAC, {runs} runs x {args.envs} elements, {episodes} learning episodes, "
          f"one thread: {cpu:.2f} s CPU, {cycles} cycles ({cpu / cycles * 1e3:.1f} ms each), "
          f"{counts['fits']} fits that stepped ({counts['fit_s'] / max(counts['fits'], 1) * 1e3:.1f} ms each), "
          f"{counts['steps']} gradient steps, {counts['run_steps'] / max(counts['steps'] * runs, 1):.0%} of their "
          f"run slots active; J {float(result.J.mean()):.2f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="env steps per run (a multiple of 200)")
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 8, 32], help="R of the TorchRL agent")
    parser.add_argument("--repeats", type=int, default=2, help="times each configuration is measured")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64], help="hidden layer sizes")
    parser.add_argument("--clock", choices=["cpu", "wall"], default="cpu",
                        help="the time the rates and ratios use: the process's CPU time or the wall clock")
    parser.add_argument("--chunk", type=int, default=0, metavar="EPISODES",
                        help="interleave: build every configuration, then let each learn EPISODES episodes in "
                             "turn until all are done (a run's work as in one call; other jobs' load then falls "
                             "on all configurations alike); 0: one whole learn call after another")
    parser.add_argument("--skip", nargs="*", default=[], choices=["sb3", "sb3-sac", "torchrl-sac"],
                        help="configurations to leave out")
    parser.add_argument("--ship-small", type=int, nargs=2, metavar=("RUNS", "EPISODES"),
                        help="instead: time ship small H_GPOMDP_SAC's fits (its TorchRL SAC low level)")
    args = parser.parse_args(argv)
    if args.ship_small:
        import torch

        torch.set_num_threads(args.threads)
        ship_small_fits(*args.ship_small)
        return
    if args.steps < EPISODE_STEPS or args.steps % EPISODE_STEPS:
        parser.error(f"--steps {args.steps}: expected a positive multiple of 200 (Pendulum's episodes)")
    if args.chunk < 0:
        parser.error(f"--chunk {args.chunk}: expected episodes >= 0")

    import torch

    torch.set_num_threads(args.threads)
    hidden = tuple(args.hidden)
    configs = [("plain SB3 learn", 1, lambda: plain_sb3(args.steps, 0, hidden))]
    configs += [("SB3 adapter", 1, lambda: graph_agent("sb3-sac", 1, args.steps, 0, hidden))]
    configs += [(f"TorchRL agent R={r}", r, lambda r=r: graph_agent("torchrl-sac", r, args.steps, 0, hidden))
                for r in args.runs]
    skip = {"sb3": "plain SB3 learn", "sb3-sac": "SB3 adapter", "torchrl-sac": "TorchRL"}
    configs = [c for c in configs if not any(c[0].startswith(skip[s]) for s in args.skip)]
    times: dict[str, list[float]] = {name: [] for name, _, _ in configs}
    walls: dict[str, list[float]] = {name: [] for name, _, _ in configs}
    episodes = args.steps // EPISODE_STEPS
    chunk = args.chunk or episodes
    for rep in range(args.repeats):
        order = configs[rep % len(configs):] + configs[:rep % len(configs)]
        learners = [(name, make()) for name, _, make in order] if args.chunk else None
        spent = {name: [0.0, 0.0] for name, _, _ in order}  # wall, cpu
        for done in range(0, episodes, chunk):  # the configurations in turn, chunk episodes each
            n = min(chunk, episodes - done)
            for name, learn in learners or [(name, make()) for name, _, make in order]:
                t0, c0 = time.perf_counter(), time.process_time()
                learn(n)
                spent[name][0] += time.perf_counter() - t0
                spent[name][1] += time.process_time() - c0
        for name, (wall, cpu) in spent.items():
            walls[name].append(wall)
            times[name].append(cpu if args.clock == "cpu" else wall)
            print(f"  repeat {rep + 1}: {name:22s} {wall:8.2f} s wall {times[name][-1]:8.2f} s {args.clock}",
                  file=sys.stderr, flush=True)

    print(f"SAC on Pendulum-v1, {args.steps} env steps per run, MLPs {'-'.join(map(str, hidden))}, "
          f"torch {torch.__version__}, {args.threads} thread(s), best and median of {args.repeats}; rates and "
          f"ratios from the {'CPU time' if args.clock == 'cpu' else 'wall clock'}")
    print(f"\n| configuration | runs | {args.clock} s (best) | {args.clock} s (median) | wall s (best) "
          "| env steps/s total | env steps/s per run | vs plain SB3 |\n|---|---|---|---|---|---|---|---|")
    base = min(times["plain SB3 learn"]) if "plain SB3 learn" in times else None
    for name, runs, _ in configs:
        best, med = min(times[name]), statistics.median(times[name])
        total = runs * args.steps / best
        if base is None:
            ratio = ""
        elif runs == 1:  # best against best, and the median of each repeat's own ratio
            per_repeat = statistics.median(t / b for t, b in zip(times[name], times["plain SB3 learn"]))
            ratio = f"{best / base:.2f}x the time (repeats: median {per_repeat:.2f}x)"
        else:  # against R plain runs one after another
            ratio = f"{total / (args.steps / base):.1f}x the steps/s of {runs} sequential"
        print(f"| {name} | {runs} | {best:.2f} | {med:.2f} | {min(walls[name]):.2f} | {total:,.0f} "
              f"| {args.steps / best:,.0f} | {ratio} |")


if __name__ == "__main__":
    main()
