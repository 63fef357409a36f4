"""What the recipes share: the command line and the ship-steering error block."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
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
                default_setting: str, envs: int | dict[str, int] = 1, rounds: bool = True,
                masked_reset_pass: str = "when-needed") -> RecipeParser:
    """The CLI every recipe shares; defaults reproduce the paper (``envs``/``rounds``: the
    recipe's default E, one for all settings or per setting, and learning rounds; see
    ``docs/results.md`` for why; ``masked_reset_pass``: the masked engine's default, by how
    often the recipe's episodes start)."""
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
                        "function (hcgl_torch.masked; GPOMDP/PGPE/RWR/REPS graphs)")
    p.add_argument("--masked-compile", choices=["aot", "dynamo"], default="aot",
                   help="--engine masked: compile the cycle ahead of time with AOTInductor (faster per cycle; "
                        "packages cached in ~/.cache/hcgl_torch/aot) or with torch.compile")
    p.add_argument("--masked-reset-pass", choices=["when-needed", "every-cycle"], default=masked_reset_pass,
                   help="--engine masked: the reset pass only on cycles where an element starts an episode "
                        "(torch.cond: for long episodes) or on every cycle, masked (for episodes that start on "
                        "most cycles: no cond, and the state is computed in place); the same numbers")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="torch.compile the env step with --engine runner, and the masked cycle with --engine "
                        "masked (falls back to eager where compiling fails)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--workers", type=int, default=1,
                   help="processes sharing the runs (contiguous seeds, --threads split between them), merged "
                        "into one run folder as recipes/merge_runs.py does: how one experiment uses several cores")
    return p


def run_in_workers(script: str, args: argparse.Namespace, argv: list[str] | None) -> Path | None:
    """With ``--workers N > 1``: run ``script`` as N processes on contiguous shards of the runs
    and seeds (``--runs``/``--seed``/``--out``/``--threads`` rewritten, each with its own log),
    wait for them and merge their run folders (``recipes/merge_runs.py``). Returns the merged
    folder, or ``None`` with one worker (the caller then runs the experiment itself).

    Run r's numbers depend only on its seed ``seed + r`` (``tests/test_runs.py``), so the
    shards give the experiment of one process; the shard folders stay under ``<out>/shards_*``
    (their TensorBoard logs included)."""
    n = args.workers
    if n <= 1:
        return None
    if args.resume:
        raise SystemExit("--workers with --resume: resume each shard folder on its own, then merge them "
                         "with recipes/merge_runs.py")
    if n > args.runs:
        raise SystemExit(f"--workers {n} is more than --runs {args.runs}")
    base = _without_option(list(sys.argv[1:] if argv is None else argv), "--workers")
    root = Path(args.out) / time.strftime("shards_%Y%m%d-%H%M%S")
    sizes = [args.runs // n + (i < args.runs % n) for i in range(n)]
    threads = max(1, args.threads // n)
    procs, seed = [], args.seed
    for size in sizes:
        out = root / f"seed{seed}"
        out.mkdir(parents=True)
        cmd = [sys.executable, str(script), *base, "--runs", str(size), "--seed", str(seed), "--out", str(out),
               "--threads", str(threads), "--no-progress"]
        log = (out / "log.txt").open("w")
        procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), out, log))
        seed += size
    print(f"{n} workers ({', '.join(map(str, sizes))} runs, {threads} thread(s) each); logs in {root}/seed*/log.txt",
          flush=True)
    try:
        failed = [out for proc, out, _ in procs if proc.wait() != 0]
    except BaseException:  # e.g. Ctrl-C: stop the shards too
        for proc, _, _ in procs:
            proc.terminate()
        raise
    finally:
        for _, _, log in procs:
            log.close()
    if failed:
        raise SystemExit("worker(s) failed, see " + ", ".join(str(f / "log.txt") for f in failed))
    from merge_runs import merge  # a sibling script; it imports this module

    folders = [next(p for p in out.iterdir() if p.is_dir()) for _, out, _ in procs]
    merged = merge(folders, Path(args.out))
    print("wrote", merged, flush=True)
    return merged


def _without_option(argv: list[str], name: str) -> list[str]:
    """``argv`` without ``name VALUE`` / ``name=VALUE``."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == name:
            skip = True
        elif not a.startswith(name + "="):
            out.append(a)
    return out


def config_from_args(experiment: str, args: argparse.Namespace, **options) -> ExperimentConfig:
    """The ExperimentConfig of parsed arguments (recipe-specific switches in ``options``)."""
    return ExperimentConfig(experiment=experiment, setting=args.setting, runs=args.runs, envs=args.envs,
                            epochs=args.epochs, episodes=args.episodes, eval_episodes=args.eval_episodes,
                            seed=args.seed, out=args.out,
                            options={"evaluation": args.evaluation, "threads": args.threads,
                                     "compile": args.compile, "rounds": args.rounds,
                                     "async_epochs": args.async_epochs, "engine": args.engine,
                                     "masked_compile": args.masked_compile,
                                     "masked_reset_pass": args.masked_reset_pass, **options})




def compile_env_step(args: argparse.Namespace) -> bool:
    """``--compile`` for the Runner engine only. The masked engine steps the env inside its
    compiled cycle; the env's own step then only records the trajectories (one episode per
    element, on the Runner's path), which compiling it would slow down by ~5 s."""
    return bool(args.compile) and args.engine == "runner"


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
