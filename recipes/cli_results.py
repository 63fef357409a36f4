"""What a recipe prints at the end: each run folder with its final J ± CI and L, and the
TensorBoard command that opens them (torch-free, as ``cli``)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def tensorboard_dirs(folder: Path) -> list[Path]:
    """The folders holding a run folder's TensorBoard events: itself, or a merged folder's shards."""
    if list(folder.glob("events.out.tfevents.*")):
        return [folder]
    try:
        shards = json.loads((folder / "config.json").read_text()).get("shards") or []
    except (OSError, ValueError):
        shards = []
    return [Path(s["folder"]) for s in shards] or [folder]


def _shown(path: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def results_lines(folders: list[Path]) -> list[str]:
    """The lines :func:`print_results` prints."""
    lines = []
    for folder in folders:
        folder = Path(folder)
        lines.append(f"run folder: {_shown(folder)}")
        try:
            config = json.loads((folder / "config.json").read_text())
            s = json.loads((folder / "summary.json").read_text())
        except (OSError, ValueError):
            lines.append("  (no summary.json yet)")
            continue
        lines.append(f"  {config.get('setting', '?'):24s} final J {s['J_mean'][-1]:10.2f} ± {s['J_ci'][-1]:.2f}   "
                     f"L {s['L_mean'][-1]:7.1f} ± {s['L_ci'][-1]:.1f}   (epoch {s['epochs'][-1]}, mean ± 95% CI, "
                     f"n = {s['runs']} runs)")
    dirs = [d.resolve() for f in folders for d in tensorboard_dirs(Path(f))]
    if dirs:
        common = Path(os.path.commonpath(dirs)) if len(dirs) > 1 else dirs[0]
        tb = Path(sys.executable).parent / "tensorboard"
        exe = _shown(tb) if tb.exists() else "tensorboard"
        lines.append(f"TensorBoard: {exe} --logdir {_shown(common)}")
    return lines


def print_results(folders: list[Path]) -> None:
    """Print each run folder with its final J ± CI and L, then the TensorBoard command."""
    print("\n".join(results_lines(folders)), flush=True)
