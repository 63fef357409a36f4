"""Segway linear motion (paper §4.5 and §4.6).

    python recipes/segway.py --setting H_RWR_RWR --runs 100

Hierarchical settings: the high level maps the position x to an angle reference
alpha_ref = w x (black-box RWR or REPS, one w per episode); the low level is a positive-gain
controller u = |k| . [wrap(alpha - alpha_ref), alpha_dot, beta_dot] learned by RWR. The high
level is frozen for the first learning epochs. Flat settings: REPS and RWR on the 4-parameter
policy u = |w1| wrap(alpha - w0 x) + |w2| alpha_dot + |w3| beta_dot.
"""

# ruff: noqa: E402  (the command line is parsed before the slow imports, so --help answers at once)
from __future__ import annotations

import argparse

from cli import base_parser, nonnegative_int

SETTINGS = ["H_RWR_RWR", "H_REPS_RWR", "REPS", "RWR"]
J_RANGE = (None, 0.0)  # every reward is <= 0 (a cost, -10000 where the segway falls)


def make_parser() -> argparse.ArgumentParser:
    """The recipe's command line; its defaults are the paper's settings."""
    parser = base_parser(__doc__, SETTINGS, epochs=25, episodes=100, eval_episodes=100, default_setting="H_RWR_RWR",
                         envs=25, experiment="segway", script="recipes/segway.py")
    parser.add_argument("--high-frozen-epochs", type=nonnegative_int, default=2,
                        help="learning epochs during which the high level is masked (does not fit)")
    parser.scope("high_frozen_epochs", lambda a: a.setting.startswith("H_"), "the hierarchical settings (H_*)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default=None,
                        help="the env's and agents' float dtype (default: float32)")
    parser.add_argument("--state-write", choices=["fixed", "original"], default="fixed",
                        help="flat settings: original reproduces the original's bug (reference section 4.6): its "
                             "policy wrote wrap(alpha - w0 x) into the env's state at reset, so every episode "
                             "started from the angle wrap(-pi/8 + w0)")
    parser.scope("state_write", lambda a: not a.setting.startswith("H_"), "the flat settings (REPS, RWR)")
    parser.masked_support(lambda a: None)  # every Segway graph runs on the masked engine (--engine auto picks it)
    return parser


if __name__ == "__main__":
    make_parser().parse_args()  # --help, bad options: answered here, before torch is imported

import math

import torch
from common import (
    compile_env_step,
    config_from_args,
    env_dtype,
    print_results,
    record_first_episodes,
    run_experiment,
    run_in_workers,
    wrap_angle,
)

from envs import SegwayLinearMotion
from envs.render import render_segway_trajectories
from hcgl_torch import ControlGraph, FunctionBlock, LearningBlock
from hcgl_torch.agents import (
    REPS,
    RWR,
    DeterministicControlPolicy,
    DeterministicPolicy,
    FunctionPolicy,
    GaussianDiagonalDistribution,
)


def angle_error(observation: torch.Tensor, alpha_ref: torch.Tensor) -> torch.Tensor:
    """f2: [wrap(alpha - alpha_ref), alpha_dot, beta_dot]."""
    e = wrap_angle(observation[..., 1:2] - alpha_ref)
    return torch.cat([e, observation[..., 2:4]], dim=-1)


def low_reward(f2: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
    """-(3 e^2 + 0.1 alpha_dot^2 + 0.1 beta_dot^2), and -10000 where the segway fell."""
    r = -(3 * f2[..., 0] ** 2 + 0.1 * f2[..., 1] ** 2 + 0.1 * f2[..., 2] ** 2)
    return torch.where(observation[..., 1].abs() > math.pi / 2, r - 10000.0, r)


def hierarchical_graph(env: SegwayLinearMotion, runs: int, setting: str) -> ControlGraph:
    """Fig. 5: high (alpha_ref = w x) -> f2 (angle error) -> low (positive gains) -> torque."""
    high_policy = DeterministicPolicy(1)
    high_dist = GaussianDiagonalDistribution(mu=[0.0], sigma=[2e-2])
    if setting == "H_RWR_RWR":
        high_agent = RWR(high_policy, high_dist, beta=1e-2, runs=runs, gamma=0.99)
    else:
        high_agent = REPS(high_policy, high_dist, eps=5e-2, runs=runs, gamma=0.99)
    high = LearningBlock("high", high_agent, in_keys=[("position",)], out_key="alpha_ref", reward_key="reward",
                         horizon=env.horizon, episodes_per_fit=50, frozen=True)
    low_agent = RWR(DeterministicControlPolicy(3), GaussianDiagonalDistribution(mu=[0.0] * 3, sigma=2.0),
                    beta=2e-3, runs=runs, gamma=0.99)
    low = LearningBlock("low", low_agent, in_keys=["f2"], out_key="action", reward_key="low_reward",
                        horizon=env.horizon, episodes_per_fit=25)
    return ControlGraph([
        FunctionBlock(lambda obs: obs[..., 0:1], ["observation"], ["position"], name="x"),
        high,
        FunctionBlock(angle_error, ["observation", "alpha_ref"], ["f2"], name="f2"),
        FunctionBlock(low_reward, ["f2", "observation"], ["low_reward"], name="low_reward"),
        low,
    ], env=env)


def flat_policy(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """u = |w1| wrap(alpha - w0 x) + |w2| alpha_dot + |w3| beta_dot (per-element theta [R, E, 4])."""
    x, alpha, alpha_dot, beta_dot = obs.unbind(-1)
    w0, w1, w2, w3 = theta.unbind(-1)
    u = w1.abs() * wrap_angle(alpha - w0 * x) + w2.abs() * alpha_dot + w3.abs() * beta_dot
    return u.unsqueeze(-1)


def flat_policy_writing_state(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """:func:`flat_policy`'s ``u`` and the angle ``wrap(alpha - w0 x)`` the original's policy
    wrote into the state (``[u, alpha0]``: the env built with ``first_angle_from_action``
    starts each episode's first step from ``alpha0``)."""
    x, alpha = obs[..., 0], obs[..., 1]
    return torch.cat([flat_policy(theta, obs), wrap_angle(alpha - theta[..., 0] * x).unsqueeze(-1)], -1)


def flat_graph(env: SegwayLinearMotion, runs: int, setting: str) -> ControlGraph:
    """§4.6: one black-box learner of the 4 gains; with an env built with
    ``first_angle_from_action`` (``--state-write original``) its policy also emits the angle
    the original wrote into the env's state."""
    dist = GaussianDiagonalDistribution(mu=[0.0] * 4, sigma=2.0)
    if env.first_angle_from_action:
        policy = FunctionPolicy(flat_policy_writing_state, n_params=4, action_dim=2)
    else:
        policy = FunctionPolicy(flat_policy, n_params=4, action_dim=1)
    if setting == "REPS":
        agent = REPS(policy, dist, eps=5e-2, runs=runs, gamma=0.99)
    else:
        agent = RWR(policy, dist, beta=2e-3, runs=runs, gamma=0.99)
    block = LearningBlock(setting.lower(), agent, in_keys=["observation"], out_key="action", reward_key="reward",
                          horizon=env.horizon, episodes_per_fit=25)
    return ControlGraph([block], env=env)


def draw_trajectories(runner, folder) -> None:
    """One evaluation episode per run; alpha and x over time for up to 10 runs."""
    states = record_first_episodes(runner, lambda td: td["observation"])
    render_segway_trajectories(states[:10], folder / "trajectories.png", dt=0.01)


def main(argv: list[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    folders = run_in_workers(__file__, args, argv, parser)
    if folders:
        print_results(folders)
        return
    torch.set_num_threads(args.threads)

    env = SegwayLinearMotion(batch_size=[args.runs, args.envs], seed=args.seed, dtype=env_dtype(args, ()),
                             compile_step=compile_env_step(args),
                             first_angle_from_action=args.state_write == "original")
    hierarchical = args.setting.startswith("H_")
    graph = (hierarchical_graph if hierarchical else flat_graph)(env, args.runs, args.setting)

    def unfreeze_high(epoch: int, graph: ControlGraph, runs: torch.Tensor) -> None:
        # learning epochs are numbered from 1 (epoch 0 is the evaluation before learning)
        if hierarchical:
            graph.block("high").set_frozen(epoch <= args.high_frozen_epochs, runs)

    config = config_from_args("segway", args, high_frozen_epochs=args.high_frozen_epochs, dtype=args.dtype,
                              state_write=args.state_write)
    run_experiment(parser, args, config, env, graph, before_epoch=unfreeze_high, trajectories=draw_trajectories,
                   j_range=J_RANGE)


if __name__ == "__main__":
    main()
