"""What the recipes' ``auto`` options resolve to: the fast configuration, from the machine.

A recipe's command line with no engine, worker or thread option runs the configuration that
the timings in ``docs/performance.md`` were measured with:

================= =========================================================================
option            ``auto`` (the default)
================= =========================================================================
``--engine``      ``masked`` where the recipe's graph for the setting runs on the masked
                  engine, compiled, with at least :data:`MASKED_MIN_RUNS` runs; ``runner``
                  otherwise (a short look starts in seconds instead of waiting ~1 min for
                  its package to compile)
``--async-epochs`` the recipe's K with the masked engine and stochastic evaluation (runs
                  do not wait for the slowest; the numbers are those of the in-step
                  protocol); on the Runner the recipe's Runner K (0 unless a setting's
                  cycle costs about the same at any number of live runs); 0 otherwise
``--workers``     one process per core, each with at least :data:`RUNS_PER_WORKER` runs,
                  a divisor of ``--runs`` (one compiled package per setting); 1 with
                  ``--resume``
``--threads``     the machine's cores, split between the workers
================= =========================================================================

``--engine runner --async-epochs 0 --workers 1`` is the strictly sequential protocol: one
process, every run in step, the event-driven Runner.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

#: the masked engine's package compiles in ~1 min: below this many runs the Runner is done sooner
MASKED_MIN_RUNS = 10
#: a worker process costs an import (~5 s) and its share of compiling: fewer runs do not repay it
RUNS_PER_WORKER = 10


def cores() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def auto_engine(ns: argparse.Namespace, refusal: Callable[[argparse.Namespace], str | None] | None,
                slower: Callable[[argparse.Namespace], str | None] | None = None) -> str:
    """``--engine`` for one setting (``ns`` holds it): the given one, else the masked engine
    where ``refusal`` (the recipe's, ``None``: the recipe never runs masked) names nothing it
    cannot run and ``slower`` (the recipe's) nothing that makes it the slower engine, the run
    is compiled and has at least :data:`MASKED_MIN_RUNS` runs."""
    if ns.engine != "auto":
        return ns.engine
    if refusal is None or not ns.compile or ns.runs < MASKED_MIN_RUNS or refusal(ns) or (slower and slower(ns)):
        return "runner"
    return "masked"


def auto_async_epochs(ns: argparse.Namespace, engine: str, recipe_k: int, runner_k: int = 0) -> int:
    """``--async-epochs`` for one setting run on ``engine``: the given K, else with stochastic
    evaluation (deterministic evaluation needs every run in step) ``recipe_k`` on the masked
    engine and ``runner_k`` on the Runner, where they save cycles; else 0."""
    if ns.async_epochs is not None:
        return ns.async_epochs
    if ns.evaluation != "stochastic":
        return 0
    return recipe_k if engine == "masked" else runner_k


def auto_workers(ns: argparse.Namespace) -> int:
    """``--workers``: the given number, else the largest divisor of ``--runs`` that gives each
    of at most :func:`cores` workers :data:`RUNS_PER_WORKER` runs or more (1 with ``--resume``)."""
    if ns.workers is not None:
        return ns.workers
    if ns.resume is not None:
        return 1
    most = max(1, min(cores(), ns.runs // RUNS_PER_WORKER))
    return max(w for w in range(1, most + 1) if ns.runs % w == 0)


def auto_threads(ns: argparse.Namespace) -> int:
    """``--threads``: the given number, else the machine's cores (split between the workers)."""
    return ns.threads if ns.threads is not None else cores()
