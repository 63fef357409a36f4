"""Ship steering, big field (paper §4.3 and §4.4).

    python recipes/ship_steering_big.py --setting H_GPOMDP_PGPE --runs 100

H_GPOMDP_PGPE: the small-field hierarchy scaled to the 1000 m field. ghavamzadeh: a
tabular Q(lambda) high level picks one of 8 options (4 straight, 4 diagonal moves of 100 m);
a selector runs the straight or the diagonal GPOMDP low level, which sees the ship in the
option's local frame (a sample-and-hold latches the option's origin, a rototranslation maps
the state). ghavamzadeh_dqn: the same options and low levels under a TorchRL DQN high
level (run-stacked over the runs) reading the state scaled to [-1, 1], its reward the
option's return discounted from the option start (semi-Markov: gamma ** option length),
epsilon on Q(lambda)'s schedule.
"""

# ruff: noqa: E402  (the command line is parsed before the slow imports, so --help answers at once)
from __future__ import annotations

import argparse

from cli import base_parser

SETTINGS = ["H_GPOMDP_PGPE", "ghavamzadeh", "ghavamzadeh_dqn"]
GHAVAMZADEH = ("ghavamzadeh", "ghavamzadeh_dqn")


def make_parser() -> argparse.ArgumentParser:
    """The recipe's command line; its defaults are the paper's settings."""
    parser = base_parser(__doc__, SETTINGS, epochs=50, episodes=800, eval_episodes=50,
                         default_setting="H_GPOMDP_PGPE", envs=50, rounds=False, experiment="ship_big", async_epochs=10,
                         # 2,500 elements a shard: most cycles start an episode anyway
                         masked_reset_pass="every-cycle", script="recipes/ship_steering_big.py")
    parser.add_argument("--gpomdp-estimator", choices=["2018", "correct"], default="2018",
                        help="GPOMDP gradient (H: the high level; ghavamzadeh: the low levels): "
                             "the original's executed estimator or the correct one")
    parser.add_argument("--accumulator-mode", choices=["episode", "option"], default="episode",
                        help="high-level reward discount counted from the episode (original) or option start; "
                             "ghavamzadeh's accumulator has gamma 1, so there both modes are the same")
    parser.add_argument("--heading", choices=["original", "fixed"], default="original",
                        help="ghavamzadeh low-level heading error: the original's stale convention or fixed")
    parser.add_argument("--dtype", choices=["float32", "float64"], default=None,
                        help="the env's and agents' float dtype (default per setting: float64 for the ghavamzadeh "
                             "settings, whose low levels read tiles, as the original; float32 for H_GPOMDP_PGPE)")
    parser.scope("heading", lambda a: a.setting in GHAVAMZADEH, "--setting ghavamzadeh or ghavamzadeh_dqn")
    parser.scope("accumulator_mode", lambda a: a.setting != "ghavamzadeh_dqn",
                 "--setting H_GPOMDP_PGPE or ghavamzadeh (ghavamzadeh_dqn's is the option mode)")
    # H's and Ghavamzadeh's graphs run on the masked engine (ghavamzadeh_dqn's DQN: the Runner
    # only); Ghavamzadeh's is slower there: masking computes both
    # GPOMDP chains for every element every cycle, each with a [runs, 5000, 2 d + 1] table
    # (10 runs: ~2x the Runner's CPU per epoch, ~115 MB of tables per run), so auto keeps it on the Runner
    parser.all_settings = ["H_GPOMDP_PGPE", "ghavamzadeh"]  # --setting all: the paper's
    parser.masked_support(lambda a: "its deep agents run on the Runner only" if a.setting == "ghavamzadeh_dqn"
                          else None, slower=lambda a: "its selector's chains" if a.setting == "ghavamzadeh" else None)
    # ghavamzadeh's epsilon schedule is a before_epoch hook, which the masked engine cannot run
    # with async epochs: its runs go in step there
    parser.fast_async_epochs = lambda a: 0 if a.setting in GHAVAMZADEH else 10
    # on the Runner a Ghavamzadeh cycle costs about the same at 10 and 50 live runs
    # (benchmarks/ghavamzadeh_cycle.py), so its runs do not wait for the slowest there
    parser.runner_async_epochs = lambda a: 10 if a.setting == "ghavamzadeh" else 0
    return parser


if __name__ == "__main__":
    make_parser().parse_args()  # --help, bad options: answered here, before torch is imported

import math

import ship_steering_small as small_field
import torch
from common import (
    compile_env_step,
    config_from_args,
    env_dtype,
    print_results,
    run_experiment,
    run_in_workers,
    wrap_angle,
)
from ship_steering_small import J_RANGE, draw_trajectories

from envs import ShipSteering
from hcgl_torch import ControlGraph, FunctionBlock, LearningBlock, RewardAccumulator, SampleHold, Selector
from hcgl_torch.agents import GPOMDP, AdaptiveStep, DiagonalGaussianPolicy, QLambda, Tiles

LOW_ALARMS = [("straight", "alarm"), ("diagonal", "alarm")]
# ghavamzadeh_dqn's high level: one gradient step per option on all R runs' stacked nets (small
# nets and batch keep it cheap); random options for its first 1000; the option reward is scaled
# by DQN_REWARD_SCALE, so its Q values (the +-100 gate and border terms) are O(1) for the nets
TUNED_DQN = {"hidden": (64, 64), "batch_size": 128, "learning_starts": 1000, "buffer_size": 100_000}
DQN_REWARD_SCALE = 0.01


def hierarchical_graph(env: ShipSteering, runs: int, args) -> ControlGraph:
    """§4.3: the small-field graph on the 1000 m field: high mean [500, 500] (F/2), std 255,
    eps 50, fit every 80 episodes; the low level terminates within 2 m."""
    return small_field.hierarchical_graph(env, runs, args, high_eps=50.0, high_std=255.0,
                                          high_episodes_per_fit=80, reach=2.0)


# ------------------------------------------------------------------------ ghavamzadeh
def grid_state(observation: torch.Tensor) -> torch.Tensor:
    """20x20 grid index of (x, y) over [0, 1000 + 1e-8] (50 m cells): ix + 20 iy."""
    cell = (1000.0 + 1e-8) / 20
    ix = torch.clamp(torch.floor(observation[..., 0:1].double() / cell), 0, 19)
    iy = torch.clamp(torch.floor(observation[..., 1:2].double() / cell), 0, 19)
    return (ix + 20 * iy).to(observation.dtype)


def option_bonus(reward: torch.Tensor) -> torch.Tensor:
    """High-level reward: the env reward plus 100 at the step the gate is passed (reward 0)."""
    return reward + 100.0 * (reward == 0)


def rototranslation(observation: torch.Tensor, origin: torch.Tensor, option: torch.Tensor) -> torch.Tensor:
    """The ship in the option's local frame: options 0-3 move R, D, L, U (local start (40, 75)),
    4-7 move UR, DR, DL, UL (local start (40, 40)); the frame is rotated by k pi/2, k = option % 4."""
    a = option[..., 0].long()
    k = a % 4
    dx = observation[..., 0] - origin[..., 0]
    dy = observation[..., 1] - origin[..., 1]
    xs = torch.stack([dx, -dy, -dx, dy], -1)
    ys = torch.stack([dy, dx, -dy, -dx], -1)
    x_l = xs.gather(-1, k.unsqueeze(-1)).squeeze(-1) + 40.0
    y_l = ys.gather(-1, k.unsqueeze(-1)).squeeze(-1) + torch.where(a < 4, 75.0, 40.0)
    theta_l = wrap_angle(observation[..., 2] + k.to(observation.dtype) * (math.pi / 2))
    return torch.stack([x_l, y_l, theta_l], -1)


def low_reward_fn(goal: tuple[float, float], heading: str):
    """expm1(-dtheta^2 / (pi/6)^2) + 100 within 10 m of the local goal, -100 outside the box."""

    def reward(local: torch.Tensor) -> torch.Tensor:
        x, y, th = local.unbind(-1)
        theta_ref = torch.atan2(goal[1] - y, goal[0] - x)
        own = wrap_angle(math.pi / 2 - th) if heading == "original" else th
        dtheta = wrap_angle(theta_ref - own)
        r = torch.expm1(-dtheta**2 / (math.pi / 6) ** 2)
        close = torch.hypot(goal[0] - x, goal[1] - y) <= 10.0
        out = (x < 0) | (x > 150) | (y < 0) | (y > 150)
        return r + 100.0 * close - 100.0 * (out & ~close)

    return reward


def low_termination(goal: tuple[float, float]):
    def done(local: torch.Tensor) -> torch.Tensor:
        x, y = local[..., 0], local[..., 1]
        return (torch.hypot(goal[0] - x, goal[1] - y) <= 10.0) | (x < 0) | (x > 150) | (y < 0) | (y > 150)

    return done


def low_level(name: str, goal: tuple[float, float], runs: int, args) -> list:
    """A chain of the selector: the option's reward, then its GPOMDP learner."""
    tiles = Tiles(3, [5, 5, 10], [0.0, 0.0, -math.pi], [150.0, 150.0, math.pi], uniform=False)
    agent = GPOMDP(DiagonalGaussianPolicy(tiles, std_init=3e-2, action_dim=1), AdaptiveStep(1e-2), runs=runs,
                   gamma=0.99, estimator=args.gpomdp_estimator)
    heading = args.heading
    return [
        FunctionBlock(low_reward_fn(goal, heading), ["local"], [f"{name}_reward"], name=f"{name}_reward"),
        LearningBlock(name, agent, in_keys=["local"], out_key=f"{name}_action", reward_key=f"{name}_reward",
                      termination=low_termination(goal), horizon=5000, episodes_per_fit=50),
    ]


def ghavamzadeh_graph(env: ShipSteering, runs: int, args) -> ControlGraph:
    """§4.4: Q(lambda) over 8 options; selector over the straight and diagonal chains."""
    high = LearningBlock("high", QLambda(400, 8, alpha=0.08, lambda_=0.9, runs=runs, gamma=1.0, epsilon=0.1),
                         in_keys=["grid"], out_key="option", reward_key="option_reward", alarm_keys=LOW_ALARMS,
                         horizon=env.horizon, steps_per_fit=1)
    return options_graph(env, runs, args, [
        FunctionBlock(grid_state, ["observation"], ["grid"], name="grid"),
        FunctionBlock(option_bonus, ["reward"], ["bonus_reward"], name="bonus"),
        # gamma 1: df stays 1, so the two accumulator modes give identical rewards (docs/results.md)
        RewardAccumulator("option_reward", in_key="bonus_reward", reset_keys=LOW_ALARMS, gamma=1.0,
                          mode=args.accumulator_mode),
        high,
    ])


def ghavamzadeh_dqn_graph(env: ShipSteering, runs: int, args) -> ControlGraph:
    """§4.4's options and low levels under a DQN high level (:func:`scheduled_dqn`): it reads
    the state scaled to [-1, 1]; its reward is the option's bonus return discounted by 0.99
    from the option start (what its ``gamma ** duration`` targets assume), times
    :data:`DQN_REWARD_SCALE`."""
    high = LearningBlock("high", scheduled_dqn(runs, seed=getattr(args, "seed", 0), **TUNED_DQN),
                         in_keys=["high_obs"], out_key="option", reward_key="option_reward", alarm_keys=LOW_ALARMS,
                         horizon=env.horizon, steps_per_fit=1)
    return options_graph(env, runs, args, [
        FunctionBlock(small_field.state_scaler(env.field_size, env.omega_max), ["observation"], ["high_obs"],
                      name="scale"),
        FunctionBlock(lambda reward: DQN_REWARD_SCALE * option_bonus(reward), ["reward"], ["bonus_reward"],
                      name="bonus"),
        RewardAccumulator("option_reward", in_key="bonus_reward", reset_keys=LOW_ALARMS, gamma=0.99, mode="option"),
        high,
    ])


def scheduled_dqn(runs: int, *, seed: int = 0, **options):  # noqa: ANN201
    """A TorchRL DQN over 8 options (run-stacked, gamma 0.99) whose exploration rate is set
    per run from outside, as Q(lambda)'s (:class:`EpsilonSchedule` writes ``scheduled_epsilon``).

    :param runs: R.
    :param seed: the agent's stream offset.
    :param options: the TorchRL agent's (hidden, batch_size, learning_starts, buffer_size, ...).
    """
    from hcgl_torch.agents.torchrl_batched import BatchedTorchRLAgent

    class ScheduledDQN(BatchedTorchRLAgent):
        def epsilon(self) -> torch.Tensor:
            return self.scheduled_epsilon.to(torch.float64)

    agent = ScheduledDQN("DQN", runs=runs, gamma=0.99, n_actions=8, seed=seed, **options)
    agent.scheduled_epsilon = torch.full((runs,), 0.1, dtype=torch.float64)
    return agent


def options_graph(env: ShipSteering, runs: int, args, head: list) -> ControlGraph:
    """``head`` (the blocks up to the high level, whose ``option`` picks one of 8 options),
    then §4.4's option machinery: the latched origin, the local frame, the selector over the
    straight and diagonal chains."""
    straight = low_level("straight", (140.0, 75.0), runs, args)
    diagonal = low_level("diagonal", (140.0, 140.0), runs, args)
    return ControlGraph([
        *head,
        SampleHold("origin", [("observation",)], ["origin"], alarm_keys=LOW_ALARMS),
        FunctionBlock(rototranslation, ["observation", "origin", "option"], ["local"], name="rototranslation"),
        FunctionBlock(lambda option: (option[..., 0] >= 4).long(), ["option"], ["chain"], name="which"),
        Selector("mux", "chain", [straight, diagonal], out_key="action"),
    ], env=env)


class EpsilonSchedule:
    """epsilon = 0.1 for the first ``hold_epochs`` learning epochs, then divided by 1.01 every
    50 learning episodes, per run. Derived from each run's epoch number and the episodes it
    finished in its current learning epoch, so a resumed run gets the same schedule, and runs
    may be in different epochs (``--async-epochs``, on the Runner).

    Called after every learning cycle (the Runner's callback); on the masked engine its masked
    form (:meth:`masked_state`, :meth:`masked_step`) computes the same epsilon inside the cycle,
    from the episodes each run ended in the learn call (one learn call per epoch)."""

    def __init__(self, runs: int, episodes_per_epoch: int, hold_epochs: int = 5) -> None:
        self.runs, self.per_epoch, self.hold_epochs = runs, episodes_per_epoch, hold_epochs
        self.base = torch.zeros(runs, dtype=torch.int64)  # learning episodes before the epoch
        self.decaying = torch.zeros(runs, dtype=torch.bool)
        self.any_decaying = False
        self.in_epoch = torch.zeros(runs, dtype=torch.int64)
        self.q = None

    def before_epoch(self, epoch: int, graph: ControlGraph, runs: torch.Tensor | None = None) -> None:
        runs = torch.ones(self.runs, dtype=torch.bool) if runs is None else runs
        self.q = graph.block("high").agent
        self.base = torch.where(runs, max(0, epoch - self.hold_epochs - 1) * self.per_epoch, self.base)
        self.decaying = torch.where(runs, epoch > self.hold_epochs, self.decaying)
        self.any_decaying = bool(self.decaying.any())
        self.in_epoch.masked_fill_(runs, 0)
        self._apply()

    def on_cycle(self, td) -> None:
        if self.any_decaying:  # count the learning elements' ended episodes
            ended = td["done"].reshape(self.runs, -1) & td["hcgl", "live"].reshape(self.runs, -1)
            ended = ended & td["hcgl", "learning"].reshape(self.runs, -1)
            self.in_epoch += ended.sum(-1)
            self._apply()

    __call__ = on_cycle

    def _apply(self) -> None:
        # Q(lambda)'s epsilon is settable; scheduled_dqn's DQN reads scheduled_epsilon
        attribute = "scheduled_epsilon" if hasattr(self.q, "scheduled_epsilon") else "epsilon"
        setattr(self.q, attribute, self._epsilon(self.decaying, self.base, self.in_epoch))

    def _epsilon(self, decaying: torch.Tensor, base: torch.Tensor, in_epoch: torch.Tensor) -> torch.Tensor:
        episodes = torch.where(decaying, base + torch.clamp(in_epoch, max=self.per_epoch), 0)
        return 0.1 / 1.01 ** torch.div(episodes, 50, rounding_mode="floor").double()

    def masked_state(self) -> dict[str, torch.Tensor]:
        """What :meth:`masked_step` reads, for one masked learn call (after :meth:`before_epoch`)."""
        return {"base": self.base.clone(), "decaying": self.decaying.clone()}

    def masked_step(self, hook: dict, run: dict, blocks: dict) -> None:
        """:meth:`on_cycle` inside the masked engine's cycle: ``run["counts"]`` holds the
        episodes each run ended in this learn call, which is this epoch's ``in_epoch``."""
        blocks["high"]["agent"]["epsilon"] = self._epsilon(hook["decaying"], hook["base"], run["counts"])


def main(argv: list[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    folders = run_in_workers(__file__, args, argv, parser)
    if folders:
        print_results(folders)
        return
    torch.set_num_threads(args.threads)

    env = ShipSteering(small=False, batch_size=[args.runs, args.envs], seed=args.seed,
                       dtype=env_dtype(args, GHAVAMZADEH), compile_step=compile_env_step(args))
    schedule = None
    if args.setting in GHAVAMZADEH:
        build = ghavamzadeh_dqn_graph if args.setting == "ghavamzadeh_dqn" else ghavamzadeh_graph
        graph = build(env, args.runs, args)
        schedule = EpsilonSchedule(args.runs, args.episodes)
    else:
        graph = hierarchical_graph(env, args.runs, args)
    accumulator = "option" if args.setting == "ghavamzadeh_dqn" else args.accumulator_mode
    config = config_from_args("ship_big", args, dtype=args.dtype, gpomdp_estimator=args.gpomdp_estimator,
                              accumulator_mode=accumulator, heading=args.heading)
    run_experiment(parser, args, config, env, graph, before_epoch=schedule.before_epoch if schedule else None,
                   learn_callback=schedule, trajectories=draw_trajectories,
                   j_range=J_RANGE)


if __name__ == "__main__":
    main()
