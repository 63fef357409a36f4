"""Overlay the J and L curves of several run folders (the paper's Figs. 2, 4 and 6).

    python recipes/compare.py runs/ship_small_H_* runs/ship_small_REPS_* -o fig2.png

Writes ``fig_J.png`` and ``fig_L.png`` (mean and 95% t-interval over runs per epoch) and
prints the final J and L of each folder.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common import ROOT  # noqa: F401  (makes the repository importable)

from hcgl_torch.experiment import plot_curves


def label_of(folder: Path) -> str:
    config = json.loads((folder / "config.json").read_text())
    return f"{config['experiment']} {config['setting']}"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", help="run folders (with summary.json)")
    p.add_argument("-o", "--output", default="compare.png", help="output name: writes NAME_J.png, NAME_L.png")
    args = p.parse_args(argv)
    summaries = {}
    for f in map(Path, args.folders):
        label = label_of(f)
        while label in summaries:
            label += "'"
        summaries[label] = json.loads((f / "summary.json").read_text())
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = plot_curves(summaries, out.parent, prefix=out.stem + "_")
    for label, s in summaries.items():
        print(f"{label:40s} final J {s['J_mean'][-1]:9.2f} +- {s['J_ci'][-1]:.2f}   "
              f"L {s['L_mean'][-1]:7.1f}   ({s['runs']} runs, {len(s['epochs']) - 1} epochs)")
    print("wrote", *map(str, paths))


if __name__ == "__main__":
    main()
