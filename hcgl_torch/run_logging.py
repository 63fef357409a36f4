"""TensorBoard scalars of the runner's learn and evaluate phases."""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.graph import ControlGraph


def learn_snapshot(graph: ControlGraph, runs: Tensor | None = None, into: dict | None = None) -> dict:
    """Per learning block: mean sub-episode return and count since the last snapshot,
    parameter norm and fits so far, ``[R]`` each. With ``runs`` (bool ``[R]``) only those
    runs' returns restart, and their values are merged into ``into`` (runs ending a phase
    at different cycles)."""
    out = {}
    for block in graph.learning_blocks:
        mean, count = block.pop_returns(runs)
        values = (mean, count, block.agent.parameter_norm().detach().cpu(), block.n_fits.clone())
        if runs is not None and into is not None:
            values = tuple(torch.where(runs.to(v.device), v, old) for v, old in zip(values, into[block.name]))
        out[block.name] = values
    return out


def log_learn(writer, epoch: int, J: Tensor, L: Tensor, snapshot: dict) -> None:  # noqa: ANN001
    """``<block>/return`` (runs with a finished sub-episode), ``<block>/param_norm``,
    ``<block>/fits`` and ``learn/J``, ``learn/L``: means over runs."""
    for name, (mean, count, norm, fits) in snapshot.items():
        has = count > 0
        if bool(has.any()):
            writer.add_scalar(f"{name}/return", mean[has].mean().item(), epoch)
        writer.add_scalar(f"{name}/param_norm", norm.mean().item(), epoch)
        writer.add_scalar(f"{name}/fits", fits.float().mean().item(), epoch)
    writer.add_scalar("learn/J", J.mean().item(), epoch)
    writer.add_scalar("learn/L", L.mean().item(), epoch)


def log_fits(writer, epoch: int, graph: ControlGraph) -> None:  # noqa: ANN001
    """``<block>/fit/<name>``: the fit diagnostics of each learning block with a deep agent
    (SB3's or TorchRL's losses, entropy coefficient), the mean over runs and fits since the
    last call."""
    for block in graph.learning_blocks:
        for key, value in block.pop_fit_log().items():
            writer.add_scalar(f"{block.name}/fit/{key}", value, epoch)


def log_eval(writer, epoch: int, J: Tensor, L: Tensor, per_run: bool) -> None:  # noqa: ANN001
    """``J/mean``, ``L/mean`` and, with ``per_run``, ``J/run_007`` etc."""
    writer.add_scalar("J/mean", J.mean().item(), epoch)
    writer.add_scalar("L/mean", L.mean().item(), epoch)
    if per_run:
        for r in range(J.numel()):
            writer.add_scalar(f"J/run_{r:03d}", J[r].item(), epoch)
            writer.add_scalar(f"L/run_{r:03d}", L[r].item(), epoch)
    writer.flush()
