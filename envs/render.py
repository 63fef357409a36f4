"""Static trajectory plots (PNG) of the HCGL environments.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend change), so it
works headless and inside tests.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tensordict import TensorDictBase

TrajInput = Any  # Tensor | np.ndarray | TensorDictBase | Sequence of arrays


def _as_trajectories(trajs: TrajInput) -> list[np.ndarray]:
    """Normalises trajectories to a list of ``[T, D]`` float arrays.

    Accepts a tensor/array ``[..., T, D]`` (all leading dims are trajectories), a sequence of
    ``[T_i, D]`` arrays, or a rollout tensordict ``[..., T]`` (its ``"observation"`` followed
    by the last ``("next", "observation")``).
    """
    if isinstance(trajs, TensorDictBase):
        obs = trajs.get("observation")
        nxt = trajs.get(("next", "observation"), None)
        if nxt is not None:
            obs = torch.cat((obs, nxt[..., -1:, :]), -2)
        trajs = obs
    if isinstance(trajs, torch.Tensor | np.ndarray):
        arr = trajs.detach().cpu().numpy() if isinstance(trajs, torch.Tensor) else np.asarray(trajs)
        if arr.ndim == 1:
            raise ValueError("a trajectory needs shape [T, D]")
        return list(arr.reshape(-1, *arr.shape[-2:]).astype(np.float64))
    out = []
    for t in trajs:
        a = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
        out.append(a.astype(np.float64))
    return out


def _save(fig: Figure, path: str | os.PathLike) -> str:
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)
    return path


def render_ship_trajectories(
    trajs: TrajInput,
    path: str | os.PathLike,
    env: Any | None = None,
    field_size: float | None = None,
    gate: tuple[Sequence[float], Sequence[float]] | None = None,
    title: str | None = None,
    max_trajectories: int = 50,
) -> str:
    """Draws the field, the gate and ship paths (x, y) to a PNG.

    Parameters
    ----------
    trajs:
        ship states ``[..., T, >=2]`` (tensor/array), a list of ``[T_i, >=2]``, or a rollout
        tensordict; columns 0, 1 are x, y.
    path:
        output PNG path (parent folders are created).
    env:
        a :class:`~envs.ship_steering.ShipSteering` (or its gymnasium version) giving
        ``field_size``, ``gate_start`` and ``gate_end``; or pass ``field_size`` and ``gate``.
    field_size, gate:
        explicit field size and gate ``((x0, y0), (x1, y1))`` (override ``env``).
    title:
        optional figure title.
    max_trajectories:
        at most this many paths are drawn (the first ones).

    Returns the path written.
    """
    if env is not None:
        field_size = env.field_size if field_size is None else field_size
        gate = (env.gate_start, env.gate_end) if gate is None else gate
    if field_size is None:
        raise ValueError("pass env or field_size")
    f = float(field_size)
    fig = Figure(figsize=(6, 6))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0, f, f, 0, 0], [0, 0, f, f, 0], color="black", lw=1.5)
    if gate is not None:
        (gx0, gy0), (gx1, gy1) = gate
        ax.plot([gx0, gx1], [gy0, gy1], color="tab:green", lw=4, solid_capstyle="round", label="gate")
    for i, tr in enumerate(_as_trajectories(trajs)[:max_trajectories]):
        ax.plot(tr[:, 0], tr[:, 1], lw=1, alpha=0.8, label="trajectory" if i == 0 else None)
        ax.plot(tr[:1, 0], tr[:1, 1], "o", color="tab:blue", ms=3)
        ax.plot(tr[-1:, 0], tr[-1:, 1], "x", color="tab:red", ms=5)
    pad = 0.03 * f
    ax.set_xlim(-pad, f + pad)
    ax.set_ylim(-pad, f + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(loc="upper left", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def render_segway_trajectories(
    trajs: TrajInput,
    path: str | os.PathLike,
    dt: float = 0.01,
    title: str | None = None,
    max_trajectories: int = 50,
) -> str:
    """Plots the pendulum angle alpha and the position x of Segway trajectories over time.

    Parameters
    ----------
    trajs:
        Segway states ``[..., T, 4]`` (``[x, alpha, alpha_dot, beta_dot]``), a list of
        ``[T_i, 4]``, or a rollout tensordict.
    path:
        output PNG path (parent folders are created).
    dt:
        time per step (for the time axis).
    title:
        optional figure title.
    max_trajectories:
        at most this many trajectories are drawn.

    Returns the path written.
    """
    fig = Figure(figsize=(8, 6))
    ax_a = fig.add_subplot(2, 1, 1)
    ax_x = fig.add_subplot(2, 1, 2, sharex=ax_a)
    for tr in _as_trajectories(trajs)[:max_trajectories]:
        t = np.arange(tr.shape[0]) * dt
        ax_a.plot(t, tr[:, 1], lw=1)
        ax_x.plot(t, tr[:, 0], lw=1)
    for ax, lim in ((ax_a, np.pi / 2), (ax_x, 2.0)):
        ax.axhline(lim, color="tab:red", ls="--", lw=0.8)
        ax.axhline(-lim, color="tab:red", ls="--", lw=0.8)
        ax.axhline(0.0, color="gray", lw=0.5)
    ax_a.set_ylabel("alpha [rad]")
    ax_x.set_ylabel("x [m]")
    ax_x.set_xlabel("time [s]")
    if title:
        ax_a.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
