"""What the recipes share besides the command line (``cli``): running the experiment and
printing its results, the worker pool, and the ship-steering error block."""

from __future__ import annotations

import argparse
import atexit
import contextlib
import importlib
import math
import multiprocessing
import multiprocessing.forkserver
import os
import shutil
import signal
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
    when there are several settings or N > 1, or as Ray tasks with ``--backend ray``; returns
    their run folders, or ``None`` for one setting and one worker on the local backend (the
    caller then runs the experiment itself).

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
    passed to those. With ``--backend ray`` the same processes are Ray tasks
    (``recipes/ray_backend.py``), as many at a time as the cluster has CPUs for their threads."""
    ray = getattr(args, "backend", "local") == "ray"
    if getattr(args, "ray_address", None) and not ray:
        parser.error(f"--ray-address {args.ray_address} applies only to --backend ray")
    n, settings = args.workers, args.settings
    if n <= 1 and len(settings) == 1 and not ray:
        return None
    if args.resume:
        raise SystemExit("--workers, several settings or --backend ray with --resume: resume each run or shard "
                         "folder on its own, then merge shards with recipes/merge_runs.py")
    if n > args.runs:
        raise SystemExit(f"--workers {n} is more than --runs {args.runs}")
    with backend_session(args):  # a Ray cluster is reached before any folder is made
        root = Path(args.out) / time.strftime("shards_%Y%m%d-%H%M%S")
        jobs, shards = shard_jobs(args, argv, parser, root, ray)
        print(f"{len(settings)} setting(s) x {n} shard(s) ({', '.join(map(str, shard_sizes(args)))} runs, "
              f"{shard_threads(args)} thread(s) each) on {'Ray' if ray else f'{n} worker(s)'}; logs in "
              f"{root}/{'*/' if len(settings) > 1 else ''}seed*/log.txt", flush=True)
        started = time.perf_counter()
        done = run_jobs(Path(script).stem, jobs, args, [args.epochs + 1] * len(jobs))
    folders = merge_shards(args, shards, done)
    if len(settings) > 1:  # the caller prints each setting's results (print_results)
        print(f"{len(settings)} settings in {time.perf_counter() - started:.0f} s", flush=True)
    return folders


def shard_sizes(args: argparse.Namespace) -> list[int]:
    """The runs of each of the ``--workers`` contiguous seed shards."""
    n = args.workers
    return [args.runs // n + (i < args.runs % n) for i in range(n)]


def shard_threads(args: argparse.Namespace) -> int:
    """Each shard's torch threads: ``--threads`` split between the ``--workers``."""
    return max(1, args.threads // args.workers)


def shard_jobs(args: argparse.Namespace, argv: list[str] | None, parser: RecipeParser, root: Path,
               own_folders: bool = False) -> tuple[list[tuple[list[str], Path, Path]], dict[str, list[Path]]]:
    """The jobs ``(argv, out, log)`` of ``args``'s settings x seed shards, every setting's first
    shard first, logs under ``root``, and each setting's logs. With one shard, its run folder
    goes straight to ``--out``, unless ``own_folders`` (each job its own out, as Ray tasks that
    run side by side need; :func:`merge_shards` moves it there)."""
    n, settings = args.workers, args.settings
    base = list(sys.argv[1:] if argv is None else argv)
    for name in ("--workers", "--setting", "--backend", "--ray-address", "--engine", "--async-epochs"):
        base = _without_option(base, name)
    sizes, threads = shard_sizes(args), shard_threads(args)
    shards: dict[str, list[Path]] = {}
    jobs = []
    for i, size in enumerate(sizes):
        seed = args.seed + sum(sizes[:i])
        for setting in settings:
            own = parser.without_options_not_for(base, args, setting)
            logs = (root / setting if len(settings) > 1 else root) / f"seed{seed}"
            out = logs if n > 1 or own_folders else Path(args.out)
            logs.mkdir(parents=True, exist_ok=True)
            out.mkdir(parents=True, exist_ok=True)
            # the engine is the whole experiment's (auto decides on all its runs, not the shard's)
            engine, async_epochs = parser.resolved(args, setting)
            jobs.append(([*own, "--setting", setting, "--runs", str(size), "--seed", str(seed), "--out", str(out),
                          "--threads", str(threads), "--workers", "1", "--no-progress", "--engine", engine,
                          "--async-epochs", str(async_epochs)], out, logs / "log.txt"))
            shards.setdefault(setting, []).append(logs / "log.txt")
    return jobs, shards


def backend_session(args: argparse.Namespace):
    """A context: Ray connected for ``--backend ray`` (``ray_backend.session``), nothing for local."""
    if getattr(args, "backend", "local") == "ray":
        from ray_backend import session  # a sibling module; imports ray

        return session(args.ray_address)
    return contextlib.nullcontext()


def run_jobs(recipe: str, jobs: list[tuple[list[str], Path, Path]], args: argparse.Namespace,
             totals: list[int]) -> dict[Path, Path]:
    """The jobs on ``args.backend`` (``totals``: each job's epochs, for Ray's progress bar);
    returns, by log, the run folder of each successful job."""
    if getattr(args, "backend", "local") == "ray":
        from ray_backend import run_jobs as run_on_ray  # a sibling module; imports ray

        return run_on_ray(recipe, jobs, totals, address=args.ray_address, progress=not args.no_progress)
    return _run_pool(recipe, jobs, args.workers)


def merge_shards(args: argparse.Namespace, shards: dict[str, list[Path]], done: dict[Path, Path],
                 out: Path | None = None) -> list[Path]:
    """Each setting's merged run folder under ``out`` (default ``--out``), from the shard folders
    in ``done`` (by log); one shard's folder is moved there instead. Exits naming the logs of
    failed shards."""
    from merge_runs import merge  # a sibling script; it imports this module

    out = Path(args.out) if out is None else out
    folders, failed = [], []
    for logs in shards.values():
        if not all(log in done for log in logs):
            failed += [str(log) for log in logs if log not in done]
            continue
        found = [done[log] for log in logs]
        if len(found) > 1:
            folders.append(merge(found, out))
        elif found[0].parent.resolve() != out.resolve():
            folders.append(Path(shutil.move(str(found[0]), str(out / found[0].name))))
        else:
            folders.append(found[0])
        print("wrote", folders[-1], flush=True)
    if failed:
        raise SystemExit("worker(s) failed, see " + ", ".join(failed))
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
    # a SIGTERM (kill, a job scheduler) would end this process and leave its shards running
    # as orphans of the fork server: raise instead, so that the handler below stops them
    previous = signal.signal(signal.SIGTERM, _exit_on_signal)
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
    except BaseException:  # e.g. Ctrl-C or SIGTERM: stop the shards too
        for proc, _, _, _ in running:
            proc.terminate()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return done


def _exit_on_signal(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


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
    except (ValueError, NotImplementedError, GraphError) as e:
        parser.error(str(e))
    experiment.run()
    print_results([experiment.dir])
    return experiment.dir


def compile_env_step(args: argparse.Namespace) -> bool:
    """``--compile`` for the Runner engine only. The masked engine steps the env inside its
    compiled cycle; the env's own step then only records the trajectories (one episode per
    element, on the Runner's path), which compiling it would slow down by ~5 s."""
    return bool(args.compile) and args.engine == "runner"


def env_dtype(args: argparse.Namespace, float64_settings: tuple[str, ...]) -> torch.dtype:
    """The env's (and so every agent's) dtype: ``--dtype``, else float64 for ``float64_settings``
    (the tiled settings: in float32 the small ship's start heading, pi/2 rounded down, is in
    another tile than the original's float64 one; docs/results.md) and float32 for the others.
    A resumed folder saved before ``--dtype`` existed ran in float32. Sets ``args.dtype``, so
    the run's configuration records it."""
    if args.dtype is None:
        args.dtype = "float32" if args.resume or args.setting not in float64_settings else "float64"
    return getattr(torch, args.dtype)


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
