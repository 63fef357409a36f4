"""Flat Pendulum-v1: one deep learning block (SB3 or TorchRL SAC, TD3, PPO), the deep agents' sanity check.

    python recipes/pendulum.py --agent sb3-sac
    python recipes/pendulum.py --agent torchrl-ppo --runs 10

The graph is one learning block (observation -> torque, env reward) over R x E copies of
gymnasium's Pendulum-v1 (``envs.gym_runs.GymRunsEnv``, batch [R, E]; run r seeded seed + r).
Defaults per agent: SAC and TD3 learn 10 epochs x 10 episodes (20k env steps per run, one
gradient step per env step, E = 1); PPO rl-baselines3-zoo's tuned Pendulum-v1 settings (E = 4,
gamma 0.9, lr 1e-3, 10 epochs of minibatches of 64 per fit, GAE lambda 0.95, clip 0.2; SB3's
with gSDE resampled every 4 steps) on 10 epochs x 48 episodes (96k steps, a fit every 24
episodes: 4,800 transitions against the zoo's 4 x 1,024). Every MLP is --hidden (64-64). J is
the undiscounted return of the mean policy (--evaluation deterministic), in [-3255, 0].
"""

# ruff: noqa: E402  (the command line is parsed before the slow imports, so --help answers at once)
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # loaded by path (tests): its sibling cli
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from cli import base_parser, positive_int

AGENTS = ["sb3-sac", "sb3-td3", "sb3-ppo", "torchrl-sac", "torchrl-td3", "torchrl-ppo"]
DEFAULT_ENVS = {a: 4 if a.endswith("ppo") else 1 for a in AGENTS}
EPISODES = {a: 48 if a.endswith("ppo") else 10 for a in AGENTS}  # per epoch and run
PPO_EPISODES_PER_FIT = 24  # 6 rounds of the 4 envs: 4,800 transitions (the zoo: 4 envs x 1,024 steps)
EPISODE_STEPS = 200  # Pendulum-v1's time limit
# per step the cost is theta^2 + 0.1 thdot^2 + 0.001 u^2 <= pi^2 + 0.1 * 8^2 + 0.001 * 2^2
J_RANGE = (-(3.141592653589793**2 + 6.4 + 0.004) * EPISODE_STEPS, 0.0)

EPILOG = """\
examples:
  # SAC of SB3 on 10 runs of 20k steps, then the mean and 95% interval of the final return
  python recipes/pendulum.py --agent sb3-sac
  # TorchRL's TD3, and PPO with the zoo's settings (96k steps per run)
  python recipes/pendulum.py --agent torchrl-td3
  python recipes/pendulum.py --agent sb3-ppo
  # a quick look: 2 runs, 2 short epochs
  python recipes/pendulum.py --agent torchrl-sac --runs 2 --epochs 2 --episodes 2 --eval-episodes 2
  # several agents, each its own run folder, as processes sharing the cores
  python recipes/pendulum.py --agent sb3-sac,torchrl-sac
  # continue an interrupted run (its options are read from the folder)
  python recipes/pendulum.py --resume runs/pendulum_sb3-sac_YYYYmmdd-HHMMSS

Each run writes a folder under --out: config.json, metrics.csv, summary.json, J.png, L.png,
graph diagram, TensorBoard events (the agent's losses under pendulum/fit/, the mean over runs),
checkpoint.pt (networks, optimisers, replay buffers and env generators: a resumed run gives
the numbers of an uninterrupted one)."""


def make_parser() -> argparse.ArgumentParser:
    """The recipe's command line (the shared one of ``cli.base_parser``, ``--agent`` naming
    its setting)."""
    parser = base_parser(__doc__, AGENTS, epochs=10, episodes=10, eval_episodes=10, default_setting="sb3-sac",
                         envs=DEFAULT_ENVS, rounds=False, experiment="pendulum", script="recipes/pendulum.py")
    parser.epilog = EPILOG
    parser.add_argument("--agent", dest="setting", metavar="AGENT",
                        help=f"the learning block's agent: {', '.join(AGENTS)}; several separated by commas, or "
                             "all (the same as --setting; default: sb3-sac)")
    parser.add_argument("--hidden", type=positive_int, nargs="+", default=[64, 64], metavar="UNITS",
                        help="hidden layer sizes of every MLP (actor and critics)")
    for action in parser._actions:
        if action.dest == "episodes":
            action.help = "learning episodes per epoch and run (default per agent: SAC, TD3 10; PPO 48)"
    parser.set_defaults(runs=10, episodes=None, evaluation="deterministic")
    parser.masked_support(lambda a: "its deep agents run on the Runner only")
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """Parsed and checked arguments, each agent's default episodes filled in."""
    args = parser.parse_args(argv)
    if args.episodes is None and len(args.settings) == 1:
        args.episodes = EPISODES[args.setting]
    return args


if __name__ == "__main__":
    parse(make_parser())  # --help, bad options: answered here, before torch is imported

import math

import torch
from common import config_from_args, print_results, run_experiment, run_in_workers

from envs.gym_runs import GymRunsEnv
from hcgl_torch import ControlGraph, LearningBlock, Runner

BLOCK = "pendulum"


def make_agent(spec: str, runs: int, steps: int, hidden: tuple[int, ...] = (64, 64)):  # noqa: ANN201
    """The agent of ``--agent spec`` for ``runs`` runs that learn ``steps`` env steps each.

    SAC: lr 1e-3, batch 256, tau 0.005, gamma 0.99, 100 warm-up steps (the zoo's Pendulum-v1
    SAC). TD3: the same with gamma 0.98, 1,000 warm-up steps, Gaussian action noise 0.1
    (SB3's; TorchRL's own). Both store one transition and take one gradient step per env step,
    replay buffers as large as the budget (kept in the checkpoint). PPO: the zoo's (module
    docstring). The models' seeds come from the runner's (run r: seed + r)."""
    library, algo = spec.split("-")
    algo = algo.upper()
    low, high = -2.0, 2.0
    buffer = max(steps, 1000)
    gamma = {"SAC": 0.99, "TD3": 0.98, "PPO": 0.9}[algo]
    common = {"runs": runs, "gamma": gamma, "action_low": low, "action_high": high, "name": BLOCK}
    if library == "sb3":
        from hcgl_torch.agents.sb3 import SB3Agent

        net = {"policy_kwargs": {"net_arch": list(hidden)}, "learning_rate": 1e-3}
        if algo == "PPO":
            return SB3Agent("PPO", **common, batch_size=64, n_epochs=10, gae_lambda=0.95, ent_coef=0.0,
                            clip_range=0.2, use_sde=True, sde_sample_freq=4, total_timesteps=steps, **net)
        return SB3Agent(algo, **common, learning_starts=100 if algo == "SAC" else 1000, gradient_steps=-1,
                        batch_size=256, buffer_size=buffer, total_timesteps=steps, save_replay_buffer=True, **net)
    from hcgl_torch.agents.torchrl_agents import TorchRLAgent

    if algo == "PPO":
        return TorchRLAgent("PPO", **common, hidden=tuple(hidden), lr=1e-3, batch_size=64, n_epochs=10,
                            gae_lambda=0.95, clip_epsilon=0.2, entropy_coeff=0.0)
    return TorchRLAgent(algo, **common, hidden=tuple(hidden), lr=1e-3, batch_size=256, buffer_size=buffer,
                        learning_starts=100 if algo == "SAC" else 1000, gradient_steps=-1, tau=0.005,
                        save_replay_buffer=True)


def build_graph(env: GymRunsEnv, spec: str, steps: int, hidden: tuple[int, ...] = (64, 64)) -> ControlGraph:
    """One learning block from the observation to the torque: off-policy agents fit after
    every env step of the run's E elements, PPO every :data:`PPO_EPISODES_PER_FIT` episodes."""
    agent = make_agent(spec, env.runs, steps, hidden)
    fit = {"episodes_per_fit": PPO_EPISODES_PER_FIT} if spec.endswith("ppo") else {"steps_per_fit": env.envs}
    block = LearningBlock(BLOCK, agent, in_keys=["observation"], out_key="action", reward_key="reward",
                          horizon=env.horizon, **fit)
    return ControlGraph([block], env=env)


def run(kind: str = "sb3-sac", steps: int = 20_000, seed: int = 0, eval_episodes: int = 10, envs: int = 1,
        verbose: bool = True, hidden: tuple[int, ...] = (64, 64)) -> dict:
    """One run without a run folder: learn ``steps`` env steps (whole episodes), then evaluate
    the mean policy; returns ``{"eval_return", "train_return", "steps"}``."""
    env = GymRunsEnv("Pendulum-v1", runs=1, envs=envs, seed=seed)
    graph = build_graph(env, kind, steps, hidden)
    runner = Runner(env, graph, seed=seed)
    learned = runner.learn(max(1, math.ceil(steps / EPISODE_STEPS)))
    agent = graph.block(BLOCK).agent
    agent.deterministic = True
    evaluated = runner.evaluate(eval_episodes)
    agent.deterministic = False
    result = {"eval_return": float(evaluated.J.mean()), "train_return": float(learned.J.mean()),
              "steps": runner.total_steps}
    runner.close()
    if verbose:
        print(f"[{kind}] {result['steps']} env steps, mean evaluation return {result['eval_return']:.1f}")
    return result


def main(argv: list[str] | None = None) -> None:
    parser = make_parser()
    args = parse(parser, argv)
    folders = run_in_workers(__file__, args, argv, parser)
    if folders:
        print_results(folders)
        return
    torch.set_num_threads(args.threads)
    env = GymRunsEnv("Pendulum-v1", runs=args.runs, envs=args.envs, seed=args.seed)
    steps = args.epochs * args.episodes * EPISODE_STEPS
    graph = build_graph(env, args.setting, steps, tuple(args.hidden))
    config = config_from_args("pendulum", args, hidden=list(args.hidden))
    run_experiment(parser, args, config, env, graph, j_range=J_RANGE)


if __name__ == "__main__":
    main()
