"""Block diagrams of control graphs: DOT always; SVG and PNG via Graphviz, or matplotlib without it."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

_STYLE = {"data": 'color="black"', "reward": 'color="darkgreen", style="dashed"',
          "alarm": 'color="red", style="dotted"'}


def to_dot(graph) -> str:
    """DOT source: env interfaces (state, reward, action), one node per block (selector
    chains as clusters), data edges solid, reward edges dashed green, alarm edges dotted red."""
    from hcgl_torch.blocks.selector import Selector

    lines = ["digraph control_graph {", "  rankdir=LR;", '  node [shape=box, fontname="Helvetica"];',
             '  env_state [label="state", shape=ellipse]; env_reward [label="reward", shape=ellipse];',
             '  env_action [label="action", shape=ellipse];']
    inner = set()
    for b in graph.all_blocks:
        if isinstance(b, Selector):
            lines.append(f'  subgraph "cluster_{b.name}" {{ label="{b.name}: {b.describe()}";')
            for c, chain in enumerate(b.chains):
                for blk in chain:
                    inner.add(blk.name)
                    lines.append(f'    "{blk.name}" [label="{blk.name}\\n{blk.describe()} (chain {c})"];')
            lines.append(f'    "{b.name}" [shape=trapezium, label="{b.name}"];')
            lines.append("  }")
    for b in graph.all_blocks:
        if b.name not in inner and not isinstance(b, Selector):
            shape = "box3d" if hasattr(b, "agent") else "box"
            lines.append(f'  "{b.name}" [shape={shape}, label="{b.name}\\n{b.describe()}"];')
    for src, dst, key, kind in graph.edges():
        if src == "env":
            src = "env_reward" if key == "reward" else "env_state"
        if dst == "env":
            dst = "env_action"
        lines.append(f'  "{src}" -> "{dst}" [label="{key}", {_STYLE[kind]}];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def render(graph, path: str | Path) -> list[Path]:
    """Write ``path.dot``, ``path.svg`` and ``path.png``, creating missing folders: with
    Graphviz's ``dot`` where it is installed, else a matplotlib drawing of the same diagram
    (columns by data flow, one labelled arrow per block pair and edge kind). Returns the
    written files."""
    base = Path(path)
    base = base.with_suffix("") if base.suffix in (".dot", ".svg", ".png") else base
    dot_src = to_dot(graph)
    base.parent.mkdir(parents=True, exist_ok=True)
    dot_path = base.with_suffix(".dot")
    dot_path.write_text(dot_src)
    written = [dot_path]
    exe = shutil.which("dot")
    if exe is not None:
        for fmt in ("svg", "png"):
            out = base.with_suffix(f".{fmt}")
            res = subprocess.run([exe, f"-T{fmt}", str(dot_path), "-o", str(out)], capture_output=True, timeout=60)
            if res.returncode == 0:
                written.append(out)
        if len(written) == 3:
            return written
        written = [dot_path]
    return written + _render_matplotlib(graph, base)


_COLORS = {"data": "black", "reward": "forestgreen", "alarm": "red"}
# arc3 bends (the sign picks the side): rewards arc above their line, alarms (drawn backwards,
# to the block they wake) below it, data edges skipping columns alternately above and below
_BEND = {"data": 0.0, "reward": -0.3, "alarm": -0.3}


def _layout(graph) -> tuple[dict[str, tuple[float, float]], dict[tuple[str, str, str], list[str]]]:
    """Node positions (column = longest data/reward path from the env, rows centred) and the
    edges grouped by ``(src, dst, kind)`` with their keys."""
    env_in, env_out = "env: state, reward", "env: action"
    names = [env_in] + [b.name for b in graph.all_blocks] + [env_out]
    grouped: dict[tuple[str, str, str], list[str]] = {}
    for src, dst, key, kind in graph.edges():
        s = env_in if src == "env" else src
        d = env_out if dst == "env" else dst
        grouped.setdefault((s, d, kind), []).append(key)
    level = dict.fromkeys(names, 0)
    for _ in range(len(names)):
        for (s, d, kind) in grouped:
            if kind != "alarm" and level[d] < level[s] + 1:
                level[d] = level[s] + 1
    level[env_out] = max(level.values()) + (0 if level[env_out] == max(level.values()) else 1)
    columns: dict[int, list[str]] = {}
    for n in names:
        columns.setdefault(level[n], []).append(n)
    pos = {}
    for lv, col in columns.items():
        for i, n in enumerate(col):
            pos[n] = (lv * 3.0, (len(col) - 1) / 2 - i * 1.4)
    return pos, grouped


def _bezier(p0: tuple[float, float], p1: tuple[float, float], rad: float, t: float) -> tuple[float, float]:
    """The point at ``t`` of matplotlib's ``arc3`` curve from ``p0`` to ``p1`` (equal axes: its
    control point is the midpoint moved ``rad`` times the length sideways)."""
    (x0, y0), (x1, y1) = p0, p1
    cx, cy = (x0 + x1) / 2 + rad * (y1 - y0), (y0 + y1) / 2 - rad * (x1 - x0)
    return ((1 - t) ** 2 * x0 + 2 * t * (1 - t) * cx + t**2 * x1,
            (1 - t) ** 2 * y0 + 2 * t * (1 - t) * cy + t**2 * y1)


def _render_matplotlib(graph, base: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    pos, grouped = _layout(graph)
    edges = []
    skips = 0
    for (s, d, kind), keys in grouped.items():
        p0, p1 = pos[s], pos[d]
        rad = _BEND[kind]
        if kind == "data" and abs(p1[0] - p0[0]) > 3.5:  # past the blocks between: alternately above, below
            rad = 0.12 * (1 if skips % 2 else -1)
            skips += 1
        edges.append((p0, p1, rad, kind, keys))
    points = list(pos.values()) + [_bezier(p0, p1, rad, t / 10) for p0, p1, rad, _, _ in edges for t in range(11)]
    x_lo, x_hi = min(x for x, _ in points) - 1.6, max(x for x, _ in points) + 1.6
    y_lo, y_hi = min(y for _, y in points) - 0.9, max(y for _, y in points) + 0.9
    fig, ax = plt.subplots(figsize=(0.8 * (x_hi - x_lo), 0.8 * (y_hi - y_lo) + 0.6))
    kinds = {b.name: type(b).__name__ for b in graph.all_blocks}
    for n, (x, y) in pos.items():
        label = n if n not in kinds else f"{n}\n({kinds[n]})"
        ax.text(x, y, label, ha="center", va="center", fontsize=9, zorder=3,
                bbox=dict(boxstyle="round,pad=0.4", fc="lightyellow" if n in kinds else "lightblue", ec="gray"))
    placed: list[tuple[float, float]] = []
    for p0, p1, rad, kind, keys in edges:
        ax.annotate("", xy=p1, xytext=p0, zorder=2,
                    arrowprops=dict(arrowstyle="-|>", color=_COLORS[kind], lw=1.2, shrinkA=42, shrinkB=42,
                                    linestyle=":" if kind == "alarm" else ("--" if kind == "reward" else "-"),
                                    connectionstyle=f"arc3,rad={rad}"))
        for t in (0.5, 0.35, 0.65, 0.25, 0.75):  # along the arc, away from labels placed already
            lx, ly = _bezier(p0, p1, rad, t)
            if all(abs(lx - px) > 1.3 or abs(ly - py) > 0.3 for px, py in placed):
                break
        placed.append((lx, ly))
        ax.text(lx, ly, ", ".join(keys), ha="center", va="center", fontsize=7, color=_COLORS[kind], zorder=4,
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.9))
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal")
    ax.set_axis_off()
    handles = [Line2D([], [], color=_COLORS[k], linestyle=st, label=f"{k} edge")
               for k, st in (("data", "-"), ("reward", "--"), ("alarm", ":"))]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    out = []
    for fmt in ("svg", "png"):
        path = base.with_suffix(f".{fmt}")
        fig.savefig(path, dpi=110)
        out.append(path)
    plt.close(fig)
    return out
