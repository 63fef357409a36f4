"""What the recipes share besides the command line (``cli``): running the experiment and
printing its results, the worker pool, and the ship-steering error block."""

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
from pathlib import Path

import torch
from cli import (  # noqa: F401  (the parser part, re-exported for the recipes; it makes the repository importable)
    ROOT,
    RecipeParser,
    base_parser,
    print_results,
    saved_args,
)
from cli import without_option as _without_option

from hcgl_torch.experiment import ExperimentConfig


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


def config_from_args(experiment: str, args: argparse.Namespace, **options) -> ExperimentConfig:
    """The ExperimentConfig of parsed arguments (recipe-specific switches in ``options``)."""
    return ExperimentConfig(experiment=experiment, setting=args.setting, runs=args.runs, envs=args.envs,
                            epochs=args.epochs, episodes=args.episodes, eval_episodes=args.eval_episodes,
                            seed=args.seed, out=args.out, args=saved_args(args),
                            options={"evaluation": args.evaluation, "threads": args.threads,
                                     "compile": args.compile, "rounds": args.rounds,
                                     "async_epochs": args.async_epochs, "engine": args.engine,
                                     "masked_compile": args.masked_compile,
                                     "masked_reset_pass": args.masked_reset_pass, **options})


def run_experiment(parser: RecipeParser, args: argparse.Namespace, config: ExperimentConfig, env, graph,
                   **kwargs) -> Path:
    """Run the recipe's :class:`~hcgl_torch.experiment.Experiment` (``kwargs``: its hooks), then
    print the run folder, the final J and L and the TensorBoard command. What the experiment
    refuses before it makes a folder (an engine that does not support the graph, a resumed
    folder of another configuration) is the parser's one-line error."""
    from hcgl_torch import GraphError
    from hcgl_torch.experiment import Experiment

    try:
        experiment = Experiment(config, env, graph, run_dir=args.resume, progress=not args.no_progress, **kwargs)
    except (ValueError, GraphError) as e:
        parser.error(str(e))
    experiment.run()
    print_results([experiment.dir])
    return experiment.dir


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
