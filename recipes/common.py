"""What the recipes share: the command line and the ship-steering error block."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

import torch

# recipes run as scripts from anywhere: make the repository importable
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hcgl_torch.experiment import ExperimentConfig  # noqa: E402


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angle wrapped to (-pi, pi]."""
    return a - 2 * math.pi * torch.ceil((a - math.pi) / (2 * math.pi))


def heading_and_distance(setpoint: torch.Tensor, observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """f1 of the ship graphs: bearing error and distance from the ship to the setpoint.

    ``dtheta = wrap(atan2(y_ref - y, x_ref - x) - theta)``, ``distance = ||(x, y) - setpoint||``.
    """
    dx = setpoint[..., 0:1] - observation[..., 0:1]
    dy = setpoint[..., 1:2] - observation[..., 1:2]
    dtheta = wrap_angle(torch.atan2(dy, dx) - observation[..., 2:3])
    return {"dtheta": dtheta, "distance": torch.sqrt(dx * dx + dy * dy)}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except ``None`` (an option whose default is spelled out in its help)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        return action.help if action.default is None else super()._get_help_string(action)


class RecipeParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose ``--envs`` default may depend on ``--setting``, and whose
    setting-specific switches are refused (not silently ignored) where they do not apply."""

    envs_by_setting: dict[str, int] | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.scopes: dict[str, tuple[Callable[[argparse.Namespace], bool], str]] = {}

    def scope(self, dest: str, applies: Callable[[argparse.Namespace], bool], where: str) -> None:
        """Refuse a non-default value of option ``dest`` when ``applies(args)`` is False;
        ``where`` names what it applies to, for the error message."""
        self.scopes[dest] = (applies, where)

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        ns = super().parse_args(args, namespace)
        if ns.envs is None:
            ns.envs = self.envs_by_setting[ns.setting]
        for dest, (applies, where) in self.scopes.items():
            value = getattr(ns, dest)
            if value != self.get_default(dest) and not applies(ns):
                self.error(f"--{dest.replace('_', '-')} {value} applies only to {where}, "
                           f"so with --setting {ns.setting} it would have no effect")
        return ns


def base_parser(description: str, settings: list[str], epochs: int, episodes: int, eval_episodes: int,
                default_setting: str, envs: int | dict[str, int] = 1, rounds: bool = True) -> RecipeParser:
    """The CLI every recipe shares; defaults reproduce the paper (``envs``/``rounds``: the
    recipe's default E, one for all settings or per setting, and learning rounds; see
    ``docs/results.md`` for why)."""
    p = RecipeParser(description=description, formatter_class=_HelpFormatter)
    p.add_argument("--setting", choices=settings, default=default_setting, help="which agent/graph to run")
    p.add_argument("--runs", type=int, default=100, help="independent runs R, batched in one process")
    envs_help = "parallel environments E per run (1: the original's sequential protocol)"
    if isinstance(envs, dict):
        p.envs_by_setting = dict(envs)
        envs_help += "; default per setting: " + ", ".join(f"{k} {v}" for k, v in envs.items())
        envs = None
    p.add_argument("--envs", type=int, default=envs, help=envs_help)
    p.add_argument("--rounds", action=argparse.BooleanOptionalAction, default=rounds,
                   help="with E > 1: learn in synchronous rounds of one episode per element (see Runner)")
    p.add_argument("--epochs", type=int, default=epochs)
    p.add_argument("--episodes", type=int, default=episodes, help="learning episodes per epoch and run")
    p.add_argument("--eval-episodes", type=int, default=eval_episodes, help="evaluation episodes per run")
    p.add_argument("--seed", type=int, default=0, help="run r uses seed + r")
    p.add_argument("--out", default=str(ROOT / "runs"), help="folder receiving the run folder")
    p.add_argument("--resume", default=None, metavar="FOLDER", help="continue an interrupted run")
    p.add_argument("--evaluation", choices=["stochastic", "deterministic"], default="stochastic",
                   help="evaluation policy: the paper's (stochastic) or the mean")
    p.add_argument("--async-epochs", type=int, default=0, metavar="K",
                   help="let every run go through K epochs on its own between checkpoints (fewer cycles: "
                        "no run waits for the slowest; checkpoints every K epochs); 0: all runs in step")
    p.add_argument("--engine", choices=["runner", "masked"], default="runner",
                   help="runner: the event-driven Runner; masked: the whole cycle as one compiled, sync-free "
                        "function (hcgl_torch.masked; GPOMDP/PGPE graphs, no rounds)")
    p.add_argument("--masked-compile", choices=["aot", "dynamo"], default="aot",
                   help="--engine masked: compile the cycle ahead of time with AOTInductor (faster per cycle; "
                        "packages cached in ~/.cache/hcgl_torch/aot) or with torch.compile")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="torch.compile the env step (falls back to eager where compiling fails)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def config_from_args(experiment: str, args: argparse.Namespace, **options) -> ExperimentConfig:
    """The ExperimentConfig of parsed arguments (recipe-specific switches in ``options``)."""
    return ExperimentConfig(experiment=experiment, setting=args.setting, runs=args.runs, envs=args.envs,
                            epochs=args.epochs, episodes=args.episodes, eval_episodes=args.eval_episodes,
                            seed=args.seed, out=args.out,
                            options={"evaluation": args.evaluation, "threads": args.threads,
                                     "compile": args.compile, "rounds": args.rounds,
                                     "async_epochs": args.async_epochs, "engine": args.engine,
                                     "masked_compile": args.masked_compile, **options})




def record_first_episodes(runner, select) -> list[torch.Tensor]:
    """Run one evaluation episode per run (not logged) and return, per batch element, the
    ``select(td)`` values of its first episode: a list of ``[T_i, ...]`` tensors."""
    values: list[torch.Tensor] = []
    dones: list[torch.Tensor] = []

    def record(td) -> None:
        values.append(select(td).reshape(td.numel(), -1).clone())
        dones.append(td["done"].reshape(-1).clone())

    runner.evaluate(runner.env.batch_size.numel() // runner.runs, callback=record, log=False)  # one per element
    v = torch.stack(values, 1)  # [N, T, d]
    d = torch.stack(dones, 1)  # [N, T]
    ends = torch.where(d.any(1), d.float().argmax(1), torch.full((d.shape[0],), d.shape[1] - 1))
    return [v[i, : int(ends[i]) + 1] for i in range(v.shape[0])]
