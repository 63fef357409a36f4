"""Ship steering, small field (paper §4.1 and §4.2).

    python recipes/ship_steering_small.py --setting H_GPOMDP_PGPE --runs 100

Settings: the hierarchical H_GPOMDP_PGPE graph (a GPOMDP high level picks a position
setpoint, held until the PGPE low level's sub-episode ends) and the flat GPOMDP, PGPE,
REPS and RWR baselines on a 5x5x8 tiling. H_SAC_PGPE is the same graph with a TorchRL SAC
high level (run-stacked over the runs) reading the state scaled to [-1, 1], its reward the
option's return discounted from the option start (semi-Markov: gamma ** option length);
H_GPOMDP_SAC keeps the paper's high level over a TorchRL SAC low level; H_SAC_SAC has both
deep levels, each with its mix's defaults.
"""

# ruff: noqa: E402  (the command line is parsed before the slow imports, so --help answers at once)
from __future__ import annotations

import argparse

from cli import base_parser

SETTINGS = ["H_GPOMDP_PGPE", "H_SAC_PGPE", "H_GPOMDP_SAC", "H_SAC_SAC", "GPOMDP", "PGPE", "REPS", "RWR"]
# the tuned deep mixes: setting -> (high agent, low agent) of hierarchical_graph
DEEP_SETTINGS = {"H_SAC_PGPE": ("torchrl-sac", "pgpe"), "H_GPOMDP_SAC": ("gpomdp", "torchrl-sac"),
                 "H_SAC_SAC": ("torchrl-sac", "torchrl-sac")}
# their deep levels' options: one gradient step per stored transition, on all R runs' stacked
# nets at once (a fit of any run costs a step of all R): small nets keep it cheap; the low level
# acts on every env step, so it explores at random for its first 100 cycles (E = 10)
TUNED_HIGH = {"hidden": (64, 64), "batch_size": 128}
TUNED_LOW = {"hidden": (64, 64), "batch_size": 128, "learning_starts": 1000}
# J's possible range: -1 per step, 0 at the gate, -100 on leaving the field, discounted by 0.99,
# sum to at least -100 (-100 (1 - 0.99^t) - 100 0.99^t = -100 for a ship leaving at step t)
J_RANGE = (-100.0, 0.0)
# E per run that reproduces the paper (docs/results.md): at E = 25 the H low level's fits see
# too many sub-episodes drawn under stale parameters (-60.9 against the published -59.8); the
# flat settings run the original's sequential protocol (E = 1): at E = 5 a black-box fit
# batch mixes samples of older distributions, and PGPE ends 4.5 below the published -66.0
DEFAULT_ENVS = {"H_GPOMDP_PGPE": 10, "H_SAC_PGPE": 10, "H_GPOMDP_SAC": 10, "H_SAC_SAC": 10,
                "GPOMDP": 1, "PGPE": 1, "REPS": 1, "RWR": 1}
# the tiled settings run in float64 as the original: in float32 the start heading pi/2, rounded
# down, lies in another heading tile (docs/results.md, "Float64 and E = 1 for the tiled settings")
FLOAT64_SETTINGS = ("GPOMDP", "PGPE", "REPS", "RWR")


def is_hierarchical(setting: str) -> bool:
    """Whether ``setting`` runs Fig. 1's graph (:func:`hierarchical_graph`)."""
    return setting == "H_GPOMDP_PGPE" or setting in DEEP_SETTINGS


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def make_parser() -> argparse.ArgumentParser:
    """The recipe's command line; its defaults are the paper's settings."""
    parser = base_parser(__doc__, SETTINGS, epochs=25, episodes=200, eval_episodes=50,
                         default_setting="H_GPOMDP_PGPE", envs=DEFAULT_ENVS, rounds=False,
                         masked_reset_pass="every-cycle", experiment="ship_small", async_epochs=25,
                         script="recipes/ship_steering_small.py")  # 250-500 elements, ~95-step episodes
    parser.add_argument("--gpomdp-estimator", choices=["2018", "correct"], default="2018",
                        help="GPOMDP gradient: the original's executed estimator or the correct one")
    parser.add_argument("--accumulator-mode", choices=["episode", "option"], default="episode",
                        help="high-level reward discount counted from the episode (original) or option start")
    parser.add_argument("--low-agent", choices=["pgpe", "sb3-sac", "sb3-td3", "sb3-ppo", "torchrl-sac",
                                                "torchrl-ppo"], default="pgpe",
                        help="H setting: the low level's agent (the paper: pgpe)")
    parser.add_argument("--high-agent", choices=["gpomdp", "sb3-td3", "sb3-sac", "torchrl-sac"], default="gpomdp",
                        help="H setting: the high level's agent (the paper: gpomdp)")
    parser.add_argument("--pgpe-step", type=positive_float, default=1.5, metavar="EPS",
                        help="--setting PGPE: the adaptive step size of its fits (the paper's 1.5)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default=None,
                        help="the env's and agents' float dtype (default per setting: float64 for "
                             f"{', '.join(FLOAT64_SETTINGS)}, float32 for the H settings)")
    hierarchical = "--setting H_GPOMDP_PGPE"
    parser.scope("gpomdp_estimator", lambda a: a.setting == "GPOMDP" or
                 (a.setting == "H_GPOMDP_PGPE" and a.high_agent == "gpomdp"),
                 "a GPOMDP agent (--setting GPOMDP, or H_GPOMDP_PGPE with --high-agent gpomdp)")
    for dest in ("accumulator_mode", "low_agent", "high_agent"):
        parser.scope(dest, lambda a: a.setting == "H_GPOMDP_PGPE", hierarchical)
    parser.scope("pgpe_step", lambda a: a.setting == "PGPE", "--setting PGPE")
    parser.all_settings = [s for s in SETTINGS if s not in DEEP_SETTINGS]  # --setting all: the paper's
    parser.masked_support(lambda a: "its deep agents run on the Runner only" if a.setting in DEEP_SETTINGS or (
        a.setting == "H_GPOMDP_PGPE" and (a.low_agent != "pgpe" or a.high_agent != "gpomdp")) else None)
    return parser


if __name__ == "__main__":
    make_parser().parse_args()  # --help, bad options: answered here, before torch is imported

import math
import sys

import torch
from common import (
    compile_env_step,
    config_from_args,
    env_dtype,
    heading_and_distance,
    print_results,
    record_first_episodes,
    run_experiment,
    run_in_workers,
)

from envs import ShipSteering
from envs.render import render_ship_trajectories
from hcgl_torch import ControlGraph, FunctionBlock, LearningBlock, RewardAccumulator
from hcgl_torch.agents import (
    GPOMDP,
    PGPE,
    REPS,
    RWR,
    AdaptiveStep,
    DeterministicControlPolicy,
    DeterministicPolicy,
    DiagonalGaussianPolicy,
    GaussianDiagonalDistribution,
    PolynomialBasis,
    Tiles,
)


def deep_agent(spec: str, runs: int, low, high, seed: int, **options):
    """A deep agent from a CLI name: sb3-sac, sb3-td3, sb3-ppo, torchrl-sac, torchrl-ppo
    (``options``: the TorchRL agent's)."""
    library, algo = spec.split("-")
    if library == "sb3":
        from hcgl_torch.agents import SB3Agent

        return SB3Agent(algo.upper(), runs=runs, gamma=0.99, action_low=low, action_high=high, seed=seed)
    from hcgl_torch.agents import TorchRLAgent

    return TorchRLAgent(algo.upper(), runs=runs, gamma=0.99, action_low=low, action_high=high, seed=seed, **options)


def hierarchical_graph(env: ShipSteering, runs: int, args, high_eps: float = 10.0, high_std: float = 40.0,
                       high_episodes_per_fit: int = 20, reach: float = 0.2) -> ControlGraph:
    """Fig. 1: accumulator -> high (GPOMDP setpoint) -> f1 (bearing, distance) -> low (PGPE gain).

    The defaults are the small field's (§4.1); the big field (§4.3) passes its own.
    ``args.high_agent`` / ``args.low_agent`` (if present) swap in a deep agent for a level.
    A setting of :data:`DEEP_SETTINGS` names its agents; a deep high level there reads the
    state scaled to [-1, 1], acts on [-1, 1]^2 (``setpoint = F (a + 1) / 2``) and gets the
    option's return discounted from the option start (what its ``gamma ** duration`` targets
    assume; the paper's accumulator discounts from the episode start, for its undiscounted GPOMDP).
    """
    f = env.field_size
    setting = getattr(args, "setting", "H_GPOMDP_PGPE")
    if setting in DEEP_SETTINGS:
        high_spec, low_spec = DEEP_SETTINGS[setting]
    else:
        high_spec, low_spec = getattr(args, "high_agent", "gpomdp"), getattr(args, "low_agent", "pgpe")
    tuned_high = setting in DEEP_SETTINGS and high_spec != "gpomdp"
    tuned_low = setting in DEEP_SETTINGS and low_spec != "pgpe"
    if high_spec == "gpomdp":
        high_agent = GPOMDP(DiagonalGaussianPolicy(PolynomialBasis(), mean_init=[f / 2, f / 2],
                                                   std_init=[high_std, high_std]),
                            AdaptiveStep(high_eps), runs=runs, gamma=1.0, estimator=args.gpomdp_estimator)
        high_fit = {"episodes_per_fit": high_episodes_per_fit}
    else:  # one option per transition, semi-Markov (discounted by gamma ** option length)
        box = ([-1.0, -1.0], [1.0, 1.0]) if tuned_high else ([0.0, 0.0], [f, f])
        high_agent = deep_agent(high_spec, runs, *box, getattr(args, "seed", 0), **(TUNED_HIGH if tuned_high else {}))
        high_fit = {"steps_per_fit": 1}
    if low_spec == "pgpe":
        low_agent = PGPE(DeterministicControlPolicy(PolynomialBasis([0], [1])),
                         GaussianDiagonalDistribution(mu=[0.0], sigma=[1e-3]), AdaptiveStep(5e-4), runs=runs,
                         gamma=0.99)
        low_fit = {"episodes_per_fit": 10}
    elif tuned_low:
        low_agent = deep_agent(low_spec, runs, [-1.0], [1.0], getattr(args, "seed", 0), **TUNED_LOW)
        low_fit = {"steps_per_fit": 1}
    else:
        low_agent = deep_agent(low_spec, runs, [-env.omega_max], [env.omega_max], getattr(args, "seed", 0))
        low_fit = {"steps_per_fit": 512 if low_spec.endswith("ppo") else 1}
    high = LearningBlock("high", high_agent, in_keys=["high_obs" if tuned_high else "observation"],
                         out_key="high_action" if tuned_high else "setpoint", reward_key="option_reward",
                         alarm_keys=[("low", "alarm")], horizon=100, **high_fit)
    # the tuned deep high level acts on [-1, 1]^2 (its critic's action input then has the
    # scale of its state input), mapped onto the field
    scaled_high = [FunctionBlock(state_scaler(f, env.omega_max), ["observation"], ["high_obs"], name="scale"), high,
                   FunctionBlock(lambda a: f / 2 * (a + 1.0), ["high_action"], ["setpoint"], name="unscale")]
    # the tuned deep low level likewise: (dtheta / pi, distance / F) in, a turning rate in
    # [-1, 1] out, times omega_max
    low_in, low_out, low_reach = ((["low_obs"], "low_action", reach / f) if tuned_low else
                                  ([("err", "dtheta"), ("err", "distance")], "action", reach))
    low = LearningBlock("low", low_agent, in_keys=low_in, out_key=low_out, reward_key="low_reward",
                        termination=lambda obs: obs[..., 1] <= low_reach, horizon=100, **low_fit)
    scaled_low = [
        FunctionBlock(lambda dtheta, distance: torch.cat([dtheta / math.pi, distance / f], -1),
                      [("err", "dtheta"), ("err", "distance")], ["low_obs"], name="low_scale"), low,
        FunctionBlock(lambda a: env.omega_max * a, ["low_action"], ["action"], name="low_unscale")]
    return ControlGraph([
        RewardAccumulator("option_reward", in_key="reward", reset_keys=[("low", "alarm")], gamma=0.99,
                          mode="option" if tuned_high else args.accumulator_mode),
        *(scaled_high if tuned_high else [high]),
        FunctionBlock(heading_and_distance, ["setpoint", "observation"], ["err"], name="f1"),
        FunctionBlock(torch.cos, [("err", "dtheta")], ["low_reward"], name="f2"),
        *(scaled_low if tuned_low else [low]),
    ], env=env)


def state_scaler(field: float, omega_max: float):  # noqa: ANN202
    """``observation -> [2x/F - 1, 2y/F - 1, theta/pi, omega/omega_max]``: the field's box on [-1, 1]."""
    center = torch.tensor([field / 2, field / 2, 0.0, 0.0])
    half = torch.tensor([field / 2, field / 2, math.pi, omega_max])

    def scaled_state(observation: torch.Tensor) -> torch.Tensor:
        return (observation - center.to(observation)) / half.to(observation)

    return scaled_state


def ship_tiles() -> Tiles:
    """One tiling of 5x5x8 over (x, y, theta) in [0,150]^2 x [-pi, pi]: 200 one-hot features."""
    return Tiles(1, [5, 5, 8], [0.0, 0.0, -math.pi], [150.0, 150.0, math.pi], dims=[0, 1, 2])


def flat_graph(env: ShipSteering, runs: int, args) -> ControlGraph:
    """One learning block from the state to the action (§4.2)."""
    setting = args.setting
    if setting == "GPOMDP":
        agent = GPOMDP(DiagonalGaussianPolicy(ship_tiles(), std_init=0.1, action_dim=1), AdaptiveStep(1e-5),
                       runs=runs, gamma=0.99, estimator=args.gpomdp_estimator)
        episodes = 40
    else:
        policy = DeterministicPolicy(ship_tiles())
        dist = GaussianDiagonalDistribution(mu=torch.zeros(policy.n_params), sigma=0.4)
        if setting == "PGPE":
            agent = PGPE(policy, dist, AdaptiveStep(getattr(args, "pgpe_step", 1.5)), runs=runs, gamma=0.99)
        elif setting == "REPS":
            agent = REPS(policy, dist, eps=1.0, runs=runs, gamma=0.99)
        else:
            agent = RWR(policy, dist, beta=0.7, runs=runs, gamma=0.99)
        episodes = 20
    agent_block = LearningBlock(setting.lower(), agent, in_keys=["observation"], out_key="action",
                                reward_key="reward", horizon=env.horizon, episodes_per_fit=episodes)
    return ControlGraph([agent_block], env=env)


def draw_trajectories(runner, folder) -> None:
    """Record one evaluation episode per run and draw up to 10 ship paths."""
    paths = record_first_episodes(runner, lambda td: td["observation"][..., :2])
    render_ship_trajectories(paths[:10], folder / "trajectories.png", env=runner.env)


def main(argv: list[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    folders = run_in_workers(__file__, args, argv, parser)
    if folders:
        print_results(folders)
        return
    torch.set_num_threads(args.threads)

    env = ShipSteering(small=True, batch_size=[args.runs, args.envs], seed=args.seed,
                       dtype=env_dtype(args, FLOAT64_SETTINGS), compile_step=compile_env_step(args))
    build = hierarchical_graph if is_hierarchical(args.setting) else flat_graph
    graph = build(env, args.runs, args)
    high_agent, low_agent = DEEP_SETTINGS.get(args.setting, (args.high_agent, args.low_agent))
    accumulator = "option" if args.setting in DEEP_SETTINGS and high_agent != "gpomdp" else args.accumulator_mode
    config = config_from_args("ship_small", args, dtype=args.dtype, gpomdp_estimator=args.gpomdp_estimator,
                              accumulator_mode=accumulator, low_agent=low_agent,
                              high_agent=high_agent, pgpe_step=args.pgpe_step)
    if args.setting == "H_GPOMDP_PGPE" and (args.low_agent != "pgpe" or args.high_agent != "gpomdp"):
        config.setting += f"_{args.high_agent}_{args.low_agent}"
    if args.resume and "sb3" in args.low_agent + args.high_agent:
        # the TorchRL agents keep their replay (its used rows) in the checkpoint; SB3's are allocated in full
        print("note: the SB3 agents' replay buffers are not in the checkpoint (100 runs' buffers would be GBs); "
              "the resumed run refills them, so its numbers differ from an uninterrupted run's", file=sys.stderr)
    run_experiment(parser, args, config, env, graph, trajectories=draw_trajectories, j_range=J_RANGE)


if __name__ == "__main__":
    main()
