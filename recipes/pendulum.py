"""Flat Pendulum-v1 with one deep learning block: SB3 SAC or TorchRL SAC.

    python recipes/pendulum.py --agent sb3-sac --steps 20000 --seed 0
    python recipes/pendulum.py --agent torchrl-sac --steps 20000 --seed 0

The graph is a single :class:`~hcgl_torch.LearningBlock` (observation -> action, env reward),
fitted every env step (``gradient_steps=-1``: one gradient step per stored transition),
driven by :class:`~hcgl_torch.Runner` over ``envs.make_gym_env("Pendulum-v1")`` (batch
``[E]``: one run). After learning, the mean policy is evaluated and the mean (undiscounted)
evaluation return is printed; the target is better than -400 within 20k steps.
"""

# ruff: noqa: E402  (the command line is parsed before the slow imports, so --help answers at once)
from __future__ import annotations

import sys
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # loaded by path (tests): its sibling cli
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from cli import OneLineErrors, cli_parser, positive_int

AGENTS = ["sb3-sac", "torchrl-sac"]

EXAMPLES = """\
examples:
  # SB3 SAC for 20k env steps, then 10 evaluation episodes of the mean policy
  python recipes/pendulum.py --agent sb3-sac
  # TorchRL SAC, its losses in TensorBoard
  python recipes/pendulum.py --agent torchrl-sac --log-dir runs/pendulum_torchrl
  # a quick check
  python recipes/pendulum.py --steps 2000 --eval-episodes 2"""


def make_parser() -> OneLineErrors:
    p = cli_parser(__doc__, EXAMPLES, prog="pendulum.py")
    p.add_argument("--agent", choices=AGENTS, default="sb3-sac", help="the learning block's agent")
    p.add_argument("--steps", type=positive_int, default=20_000, help="learning env steps (rounded up to episodes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env and the agent")
    p.add_argument("--envs", type=positive_int, default=1, help="parallel Pendulum copies")
    p.add_argument("--eval-episodes", type=positive_int, default=10, help="evaluation episodes of the mean policy")
    p.add_argument("--log-dir", default=None,
                   help="TensorBoard folder: the runner's J/L and the agent's losses (none by default)")
    p.add_argument("--hidden", type=positive_int, nargs="+", default=[64, 64], help="hidden layer sizes of the MLPs")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    return p


def check(parser: OneLineErrors, args) -> None:  # noqa: ANN001
    """The combinations argparse cannot check, before any work."""
    if args.log_dir is not None:
        blocking = next((q for q in [Path(args.log_dir), *Path(args.log_dir).parents] if q.exists()), None)
        if blocking is not None and not blocking.is_dir():
            parser.error(f"--log-dir {args.log_dir}: {blocking} is a file, not a folder")


if __name__ == "__main__":
    _parser = make_parser()
    check(_parser, _parser.parse_args())  # --help, bad options: answered here, before torch is imported

import math
import time

import torch

from envs import make_gym_env
from hcgl_torch import ControlGraph, LearningBlock, Runner
from hcgl_torch.agents.sb3 import SB3Agent
from hcgl_torch.agents.torchrl_agents import TorchRLAgent

EPISODE_STEPS = 200  # Pendulum-v1's time limit
BLOCK = "pendulum"


def make_agent(
    kind: str, seed: int, steps: int, tensorboard_log: str | None = None, hidden: tuple[int, ...] = (64, 64)
):  # noqa: ANN201
    """SAC with the RL-zoo Pendulum settings (lr 1e-3, batch 256, tau 0.005, one gradient step
    per env step) but ``hidden`` MLPs (64-64 by default: the zoo's 256-256 learns as well and
    costs ~2.5x the time on two CPU cores)."""
    if kind == "sb3-sac":
        return SB3Agent(
            "SAC",
            gamma=0.99,
            action_low=-2.0,
            action_high=2.0,
            learning_starts=100,
            gradient_steps=-1,
            batch_size=256,
            seed=seed,
            name=BLOCK,
            total_timesteps=steps,
            tensorboard_log=tensorboard_log,
            learning_rate=1e-3,
            buffer_size=max(steps, 1000),
            policy_kwargs={"net_arch": list(hidden)},
        )
    if kind == "torchrl-sac":
        return TorchRLAgent(
            "SAC",
            gamma=0.99,
            action_low=-2.0,
            action_high=2.0,
            learning_starts=100,
            gradient_steps=-1,
            batch_size=256,
            hidden=tuple(hidden),
            lr=1e-3,
            tau=0.005,
            buffer_size=max(steps, 1000),
            seed=seed,
            name=BLOCK,
        )
    raise ValueError(f"unknown agent {kind!r}; choose from {AGENTS}")


def build(
    kind: str,
    steps: int,
    seed: int = 0,
    num_envs: int = 1,
    tensorboard_log: str | None = None,
    hidden: tuple[int, ...] = (64, 64),
):  # noqa: ANN201
    """(env, graph, agent) of the flat Pendulum graph."""
    env = make_gym_env("Pendulum-v1", num_envs=num_envs, seed=seed)
    agent = make_agent(kind, seed, steps, tensorboard_log, hidden)
    block = LearningBlock(
        BLOCK, agent, in_keys=["observation"], out_key="action", reward_key="reward", steps_per_fit=num_envs
    )
    return env, ControlGraph([block], env=env), agent


def run(
    kind: str = "sb3-sac",
    steps: int = 20_000,
    seed: int = 0,
    num_envs: int = 1,
    eval_episodes: int = 10,
    eval_every: int = 5_000,
    log_dir: str | None = None,
    verbose: bool = True,
    hidden: tuple[int, ...] = (64, 64),
) -> dict:
    """Learn for ``steps`` env steps (whole episodes), evaluate the mean policy.

    Returns ``{"eval_return", "train_return", "steps", "seconds"}``.
    """
    torch.manual_seed(seed)
    env, graph, agent = build(kind, steps, seed, num_envs, log_dir, hidden)
    runner = Runner(env, graph, gamma=1.0, seed=seed, log_dir=log_dir)
    episodes = max(1, math.ceil(steps / EPISODE_STEPS))
    chunk = max(1, eval_every // EPISODE_STEPS)
    start = time.perf_counter()
    done_eps, train_j = 0, float("nan")
    while done_eps < episodes:
        n = min(chunk, episodes - done_eps)
        stats = runner.learn(n)
        done_eps += n
        train_j = stats.J.mean().item()
        if verbose:
            print(
                f"[{kind}] {runner.total_steps:6d} env steps  train return {train_j:8.1f}  "
                f"({time.perf_counter() - start:6.1f} s)",
                flush=True,
            )
    agent.deterministic = True
    stats = runner.evaluate(eval_episodes)
    agent.deterministic = False
    seconds = time.perf_counter() - start
    runner.close()
    if hasattr(agent, "close"):
        agent.close()
    result = {
        "eval_return": stats.J.mean().item(),
        "train_return": train_j,
        "steps": runner.total_steps,
        "seconds": seconds,
    }
    if verbose:
        print(
            f"[{kind}] mean evaluation return over {eval_episodes} episodes: {result['eval_return']:.1f} "
            f"(wall time {seconds:.0f} s)"
        )
    return result


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser()
    args = parser.parse_args(argv)
    check(parser, args)
    torch.set_num_threads(args.threads)
    result = run(
        args.agent,
        args.steps,
        args.seed,
        args.envs,
        args.eval_episodes,
        log_dir=args.log_dir,
        hidden=tuple(args.hidden),
    )
    if args.log_dir is not None:
        from cli import results_lines

        print(results_lines([args.log_dir])[-1])  # the TensorBoard command
    return result


if __name__ == "__main__":
    main()
