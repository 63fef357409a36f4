"""Overlay the J and L curves of several run folders (the paper's Figs. 2, 4 and 6).

    python recipes/compare.py runs/ship_small_H_* runs/ship_small_REPS_* -o fig2.png

Writes ``fig_J.png`` and ``fig_L.png`` (mean and 95% t-interval over runs per epoch) and
prints the final J and L of each folder (``--markdown``: as a table with the budget and
wall clock, as in ``docs/results.md``). A run's label names the reference-quirk switches it
changed from the paper's values (e.g. ``ship_big H_GPOMDP_PGPE gpomdp_estimator=correct``).
"""

from __future__ import annotations

import json
from pathlib import Path

from cli import cli_parser, run_folder_error

EXAMPLES = """\
examples:
  # the paper's Fig. 2: ship small H against the flat REPS, written as fig2_J.png, fig2_L.png
  python recipes/compare.py runs/ship_small_H_* runs/ship_small_REPS_* -o fig2.png
  # the final results as a markdown table
  python recipes/compare.py runs/segway_* --markdown"""

QUIRKS = ("gpomdp_estimator", "accumulator_mode", "evaluation", "heading")  # the reference-quirk switches


def paper_options() -> dict[str, str]:
    """Each reference-quirk switch's paper value: its default in the recipes' parsers (the
    ship parsers hold every switch; Segway's only one, ``evaluation``, comes from the shared
    ``base_parser``)."""
    import ship_steering_big
    import ship_steering_small

    parsers = [ship_steering_small.make_parser(), ship_steering_big.make_parser()]
    return {q: p.get_default(q) for p in parsers for q in QUIRKS if p.get_default(q) is not None}


def label_of(folder: Path, paper: dict[str, str]) -> str:
    """``experiment setting``, plus ``option=value`` for each reference quirk not at its ``paper`` value."""
    config = json.loads((folder / "config.json").read_text())
    options = config.get("options", {})
    changed = [f"{k}={options[k]}" for k, value in paper.items() if options.get(k, value) != value]
    return " ".join([config["experiment"], config["setting"], *changed])


def main(argv: list[str] | None = None) -> None:
    p = cli_parser(__doc__, EXAMPLES, prog="compare.py")
    p.add_argument("folders", nargs="+", help="run folders (with summary.json)")
    p.add_argument("-o", "--output", default="compare.png", help="output name: writes NAME_J.png, NAME_L.png")
    p.add_argument("--markdown", action="store_true", help="print a markdown table of the final results")
    p.add_argument("--label", action="append", default=None,
                   help="a folder's label, once per folder in their order (default: its experiment, setting and "
                        "changed reference quirks)")
    args = p.parse_args(argv)
    for folder in args.folders:
        problem = run_folder_error(Path(folder), "summary.json")
        if problem:
            p.error(problem)
    if Path(args.output).is_dir():
        p.error(f"-o {args.output}: a folder; give a file name (NAME.png writes NAME_J.png, NAME_L.png)")
    from hcgl_torch.experiment import plot_curves
    if args.label is not None and len(args.label) != len(args.folders):
        p.error(f"--label given {len(args.label)} times for {len(args.folders)} folders")
    summaries, configs = {}, {}
    paper = paper_options()
    for i, f in enumerate(map(Path, args.folders)):
        label = label_of(f, paper) if args.label is None else args.label[i]
        while label in summaries:
            label += "'"
        summaries[label] = json.loads((f / "summary.json").read_text())
        configs[label] = json.loads((f / "config.json").read_text())
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = plot_curves(summaries, out.parent, prefix=out.stem + "_")
    if args.markdown:
        print("| run | R x E | rounds | epochs | final J (95% CI) | final L | wall clock | env steps | live |")
        print("|---|---|---|---|---|---|---|---|---|")
    for label, s in summaries.items():
        if args.markdown:
            c = configs[label]
            rounds = "yes" if c["options"].get("rounds") else "no"
            print(f"| {label} | {c['runs']} x {c['envs']} | {rounds} | {len(s['epochs']) - 1} | "
                  f"{s['J_mean'][-1]:.2f} ± {s['J_ci'][-1]:.2f} | {s['L_mean'][-1]:.1f} | "
                  f"{s['wall_clock_s'] / 60:.1f} min | {s['env_steps'] / 1e6:.0f} M | "
                  f"{s.get('live_fraction', float('nan')):.2f} |")
        else:
            print(f"{label:40s} final J {s['J_mean'][-1]:9.2f} +- {s['J_ci'][-1]:.2f}   "
                  f"L {s['L_mean'][-1]:7.1f}   ({s['runs']} runs, {len(s['epochs']) - 1} epochs)")
    print("wrote", *map(str, paths))


if __name__ == "__main__":
    main()
