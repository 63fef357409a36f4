"""Timing shared by the fit benchmarks (``gpomdp_fit.py``, ``black_box_fit.py``)."""

from __future__ import annotations

import copy
import statistics
import time

import torch

from hcgl_torch.agents.base import Agent


def median_fit_ms(agent: Agent, run_mask: torch.Tensor, repeats: int) -> float:
    """Median wall time in ms of ``agent.fit(run_mask)``, each repeat on a fresh deep copy of
    ``agent`` (a fit consumes what was stored)."""
    times = []
    for _ in range(repeats):
        trial = copy.deepcopy(agent)
        t0 = time.perf_counter()
        trial.fit(run_mask)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)
