"""Block diagrams of control graphs: DOT always, SVG/PNG via Graphviz or matplotlib."""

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
    """Write ``path.dot`` and ``path.svg`` + ``path.png`` (Graphviz if installed, else a
    matplotlib drawing in ``path.png``), creating missing folders. Returns the written files."""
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
        if len(written) > 1:
            return written
    written.append(_render_matplotlib(graph, base.with_suffix(".png")))
    return written


def _render_matplotlib(graph, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["state / reward"] + [b.name for b in graph.all_blocks] + ["action"]
    level = {n: 0 for n in names}
    level["state / reward"] = 0
    edges = graph.edges()
    for _ in range(len(names)):
        for src, dst, _key, kind in edges:
            s = "state / reward" if src == "env" else src
            d = "action" if dst == "env" else dst
            if kind != "alarm" and level[d] < level[s] + 1:
                level[d] = level[s] + 1
    columns: dict[int, list[str]] = {}
    for n in names:
        columns.setdefault(level[n], []).append(n)
    pos = {n: (lv, -i) for lv, col in columns.items() for i, n in enumerate(col)}
    fig, ax = plt.subplots(figsize=(2.6 * (max(columns) + 1), 1.6 * max(len(c) for c in columns.values()) + 1))
    colors = {"data": "black", "reward": "green", "alarm": "red"}
    for src, dst, key, kind in edges:
        s = pos["state / reward" if src == "env" else src]
        d = pos["action" if dst == "env" else dst]
        ax.annotate("", xy=d, xytext=s, arrowprops=dict(arrowstyle="->", color=colors[kind],
                    linestyle=":" if kind == "alarm" else "-", connectionstyle="arc3,rad=0.15"))
        ax.text((s[0] + d[0]) / 2, (s[1] + d[1]) / 2, key, fontsize=6, color=colors[kind])
    for n, (x, y) in pos.items():
        ax.text(x, y, n, ha="center", va="center", fontsize=8, bbox=dict(boxstyle="round", fc="lightyellow"))
    xs = [x for x, _ in pos.values()]
    ys = [y for _, y in pos.values()]
    ax.set_xlim(min(xs) - 0.6, max(xs) + 0.6)
    ax.set_ylim(min(ys) - 0.6, max(ys) + 0.6)
    ax.set_axis_off()
    ax.set_title("control graph (black: data, green: reward, red dotted: alarm)", fontsize=8)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
