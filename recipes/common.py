"""What the recipes share: the command line and the ship-steering error block."""

from __future__ import annotations

import argparse
import atexit
import importlib
import json
import math
import multiprocessing
import multiprocessing.forkserver
import os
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
    """An ``ArgumentParser`` whose ``--envs`` default may depend on ``--setting``, whose
    setting-specific switches are refused (not silently ignored) where they do not apply, and
    whose ``--setting`` may name several settings (``A,B`` or ``all``; ``args.settings`` lists
    them, :func:`run_in_workers` runs them)."""

    envs_by_setting: dict[str, int] | None = None
    settings: list[str] = []

    def __init__(self, *args, **kwargs) -> None:
        # no abbreviations: run_in_workers rewrites options by their full names
        super().__init__(*args, allow_abbrev=False, **kwargs)
        self.scopes: dict[str, tuple[Callable[[argparse.Namespace], bool], str]] = {}

    def scope(self, dest: str, applies: Callable[[argparse.Namespace], bool], where: str) -> None:
        """Refuse a non-default value of option ``dest`` when ``applies(args)`` is False;
        ``where`` names what it applies to, for the error message. With several settings,
        the value must apply to one of them, and only those get it."""
        self.scopes[dest] = (applies, where)

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        ns = super().parse_args(args, namespace)
        names = self.settings if ns.setting == "all" else [s for s in ns.setting.split(",") if s]
        unknown = [s for s in names if s not in self.settings]
        if unknown or not names or len(set(names)) != len(names):
            self.error(f"--setting {ns.setting}: expected one of {', '.join(self.settings)}, several of them "
                       "separated by commas (each once), or all")
        ns.settings = names
        if len(names) == 1:
            ns.setting = names[0]
            if ns.envs is None:
                ns.envs = self.envs_by_setting[ns.setting]
        for dest, (applies, where) in self.scopes.items():
            value = getattr(ns, dest)
            if value != self.get_default(dest) and not any(applies(self.for_setting(ns, s)) for s in names):
                self.error(f"--{dest.replace('_', '-')} {value} applies only to {where}, "
                           f"so with --setting {ns.setting} it would have no effect")
        return ns

    def for_setting(self, ns: argparse.Namespace, setting: str) -> argparse.Namespace:
        """A copy of the parsed ``ns`` for one of its settings."""
        return argparse.Namespace(**{**vars(ns), "setting": setting, "settings": [setting]})

    def without_options_not_for(self, argv: list[str], ns: argparse.Namespace, setting: str) -> list[str]:
        """``argv`` without the scoped switches set in ``ns`` that do not apply to ``setting``."""
        one = self.for_setting(ns, setting)
        for action in self._actions:
            scoped = self.scopes.get(action.dest)
            if scoped and getattr(ns, action.dest) != self.get_default(action.dest) and not scoped[0](one):
                for name in action.option_strings:
                    argv = _without_option(argv, name, takes_value=action.nargs != 0)
        return argv


def base_parser(description: str, settings: list[str], epochs: int, episodes: int, eval_episodes: int,
                default_setting: str, envs: int | dict[str, int] = 1, rounds: bool = True,
                masked_reset_pass: str = "when-needed") -> RecipeParser:
    """The CLI every recipe shares; defaults reproduce the paper (``envs``/``rounds``: the
    recipe's default E, one for all settings or per setting, and learning rounds; see
    ``docs/results.md`` for why; ``masked_reset_pass``: the masked engine's default, by how
    often the recipe's episodes start)."""
    p = RecipeParser(description=description, formatter_class=_HelpFormatter)
    p.settings = list(settings)
    p.add_argument("--setting", default=default_setting, metavar="SETTING",
                   help=f"which agent/graph to run: {', '.join(settings)}; several separated by commas, or all "
                        "(each its own experiment and run folder, their processes scheduled on --workers)")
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


def run_in_workers(script: str, args: argparse.Namespace, argv: list[str] | None,
                   parser: RecipeParser) -> list[Path] | None:
    """Run the experiment(s) of ``args`` as processes of ``script``, ``--workers`` N at a time,
    when there are several settings or N > 1; returns their run folders, or ``None`` for one
    setting and one worker (the caller then runs the experiment itself).

    Each setting's runs and seeds are split into N contiguous shards, each a process of its
    own (``--setting``/``--runs``/``--seed``/``--out``/``--threads`` rewritten, each with its
    own log), and merged into one run folder once they are done (``recipes/merge_runs.py``).
    Run r's numbers depend only on its seed ``seed + r`` (``tests/test_runs.py``), so the
    shards give the experiment of one process. The shard folders stay under
    ``<out>/shards_*`` (their TensorBoard logs included).

    The processes start in the order "every setting's first shard, then every setting's
    second shard, ...": with the masked engine's packages not yet compiled, a setting's first
    shard compiles its package while the other workers run other settings instead of waiting
    for it (``docs/performance.md``). A switch that applies to some of the settings only is
    passed to those."""
    n, settings = args.workers, args.settings
    if n <= 1 and len(settings) == 1:
        return None
    if args.resume:
        raise SystemExit("--workers or several settings with --resume: resume each run or shard folder on its own, "
                         "then merge shards with recipes/merge_runs.py")
    if n > args.runs:
        raise SystemExit(f"--workers {n} is more than --runs {args.runs}")
    base = list(sys.argv[1:] if argv is None else argv)
    for name in ("--workers", "--setting"):
        base = _without_option(base, name)
    root = Path(args.out) / time.strftime("shards_%Y%m%d-%H%M%S")
    sizes = [args.runs // n + (i < args.runs % n) for i in range(n)]
    threads = max(1, args.threads // n)
    shards: dict[str, list[Path]] = {}
    jobs = []  # (argv, out, log), every setting's first shard first
    for i, size in enumerate(sizes):
        seed = args.seed + sum(sizes[:i])
        for setting in settings:
            own = parser.without_options_not_for(base, args, setting)
            # one worker: each setting's run folder goes straight to --out
            logs = (root / setting if len(settings) > 1 else root) / f"seed{seed}"
            out = logs if n > 1 else Path(args.out)
            logs.mkdir(parents=True, exist_ok=True)
            out.mkdir(parents=True, exist_ok=True)
            jobs.append(([*own, "--setting", setting, "--runs", str(size), "--seed", str(seed), "--out", str(out),
                          "--threads", str(threads), "--no-progress"], out, logs / "log.txt"))
            shards.setdefault(setting, []).append(logs / "log.txt")
    print(f"{len(settings)} setting(s) x {n} shard(s) ({', '.join(map(str, sizes))} runs, {threads} thread(s) each) "
          f"on {n} worker(s); logs in {root}/{'*/' if len(settings) > 1 else ''}seed*/log.txt", flush=True)
    started = time.perf_counter()
    done = _run_pool(Path(script).stem, jobs, n)
    from merge_runs import merge  # a sibling script; it imports this module

    folders, failed = [], []
    for setting in settings:
        if not all(log in done for log in shards[setting]):
            failed += [str(log) for log in shards[setting] if log not in done]
            continue
        found = [done[log] for log in shards[setting]]
        folders.append(merge(found, Path(args.out)) if n > 1 else found[0])
        print("wrote", folders[-1], flush=True)
    if failed:
        raise SystemExit("worker(s) failed, see " + ", ".join(failed))
    if len(settings) > 1:
        print(f"{len(settings)} settings in {time.perf_counter() - started:.0f} s", flush=True)
        for setting, folder in zip(settings, folders):
            summary = json.loads((folder / "summary.json").read_text())
            print(f"  {setting:16s} final J {summary['J_mean'][-1]:9.2f} +- {summary['J_ci'][-1]:.2f}   "
                  f"L {summary['L_mean'][-1]:7.1f}", flush=True)
    return folders


def _run_pool(recipe: str, jobs: list[tuple[list[str], Path, Path]], workers: int) -> dict[Path, Path]:
    """Run ``recipe.main(argv)`` for the jobs ``(argv, out, log)`` in order, each in a process
    of its own, at most ``workers`` at a time; returns, by log, the run folder each successful
    job wrote (the one new folder in its out).

    The processes are forks of a ``multiprocessing`` fork server (``pool_context``): a new
    Python process spends ~4-7 s importing torch, tensordict and the toolkit, 10 times for 5
    settings x 2 shards (``docs/performance.md``)."""
    ctx = pool_context(recipe)
    pending, running, done = list(jobs), [], {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                argv, out, log = pending.pop(0)
                before = {p for p in out.iterdir() if p.is_dir()}
                proc = ctx.Process(target=_run_recipe, args=(recipe, argv, str(log), os.environ.get("PYTHONPATH")),
                                   name=f"{recipe} {log.parent}")
                proc.start()
                running.append((proc, out, log, before))
            time.sleep(0.1)
            for job in [j for j in running if not j[0].is_alive()]:
                proc, out, log, before = job
                running.remove(job)
                proc.join()
                new = [p for p in out.iterdir() if p.is_dir() and p not in before]
                if proc.exitcode == 0 and len(new) == 1:
                    done[log] = new[0]
    except BaseException:  # e.g. Ctrl-C: stop the shards too
        for proc, _, _, _ in running:
            proc.terminate()
        raise
    return done


POOL_PRELOAD = ("hcgl_torch", "envs", "envs.render", "scipy.stats", "torch.utils.tensorboard",
                "torch._inductor.compile_fx")
"""What the pool's fork server imports once for all its forks, besides the recipe: the toolkit
and what a recipe run imports later (plots, confidence intervals, event files, the masked
engine's compiler)."""


def pool_context(recipe: str) -> multiprocessing.context.ForkServerContext:
    """The ``multiprocessing`` context of recipe pools: forks of a fork server that imported
    ``recipe`` and ``POOL_PRELOAD`` from this checkout. The server starts fresh (it has run no
    torch op, so no thread pool is copied into the forks); where it is running already, it
    keeps what it imported.

    The server gets the recipes folder and the repository on ``PYTHONPATH``: Python 3.11's
    server leaves its parent's ``sys.path`` unused, and skips a module it cannot import
    without a word, so the forks would import the recipe themselves (~4 s each), or the
    toolkit of another checkout than the parent's."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([recipe, *POOL_PRELOAD])
    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "recipes"), str(ROOT), *filter(None, [before])])
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        if before is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = before
    return ctx


def _run_recipe(recipe: str, argv: list[str], log: str, pythonpath: str | None) -> None:
    """A pool process: ``recipe.main(argv)`` with stdout and stderr in ``log``, then the exit
    handlers a finished Python process runs (a fork leaves through ``os._exit``). Its
    ``PYTHONPATH`` is the parent's ``pythonpath`` again (the server's had the recipes folder),
    for the processes it starts, e.g. inductor's compile workers."""
    if pythonpath is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = pythonpath
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        importlib.import_module(recipe).main(argv)
    finally:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()


def _without_option(argv: list[str], name: str, takes_value: bool = True) -> list[str]:
    """``argv`` without ``name VALUE`` / ``name=VALUE`` (``name`` alone if not ``takes_value``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == name:
            skip = takes_value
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
