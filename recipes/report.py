"""The tables and figures of docs/results.md, regenerated from the stored run summaries.

    python recipes/report.py                       # rewrite the tables and figures
    python recipes/report.py --check               # exit 1 if docs/results.md is out of date
    python recipes/report.py --add runs/ship_small_PGPE_20261224-120000 ship_small_PGPE

``docs/figures/results.json`` lists each experiment and its rows: the stored summary
(``docs/figures/<name>_summary.json``, a run folder's ``summary.json``), the command that
made it, the published result (reference §5) and whether its curve is drawn. ``--add FOLDER
NAME`` stores a run folder's summary as row NAME's (after a rerun) and regenerates. Each
experiment's table replaces the lines between ``<!-- table:ID -->`` and ``<!-- /table:ID -->``
in docs/results.md; its figures are ``docs/figures/ID_J.png`` and ``ID_L.png`` (mean ± 95%
CI per epoch over the runs; the published final value as a bar at the last epoch).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from cli import ROOT, cli_parser, run_folder_error

EXAMPLES = """\
examples:
  # after rerunning flat PGPE: store its summary, then the tables and figures follow
  python recipes/report.py --add runs/ship_small_PGPE_20261224-120000 ship_small_PGPE
  # in CI or before a commit: are the tables those of the stored summaries?
  python recipes/report.py --check"""

FIGURES = ROOT / "docs" / "figures"
RESULTS = ROOT / "docs" / "results.md"
MANIFEST = FIGURES / "results.json"
HEADER = ("| setting | final J (95% CI) | final L | published J (95% CI) | published L | runs × envs | "
          "wall clock | command |")


def load_manifest(path: Path = MANIFEST) -> list[dict]:
    """The experiments of ``results.json``, each with its rows."""
    return json.loads(path.read_text())["experiments"]


def summary_of(name: str, figures: Path = FIGURES) -> dict:
    return json.loads((figures / f"{name}_summary.json").read_text())


def fmt_minutes(seconds: float | None) -> str:
    return "" if seconds is None else f"{seconds / 60:.1f} min"


def _as_written(value: float) -> str:
    """A published number with the digits it was published with (``-66.0``, ``-1039``)."""
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def table(experiment: dict, figures: Path = FIGURES) -> list[str]:
    """The markdown table of one experiment's rows: ours (final epoch) beside the published."""
    lines = [HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    for row in experiment["rows"]:
        s = summary_of(row["name"], figures)
        pub = row.get("published")
        published_j = f"{_as_written(pub['J'])} ± {_as_written(pub['J_ci'])}" if pub else ""
        published_l = _as_written(pub["L"]) if pub else ""
        size = f"{s['runs']} × {row['envs']}" if "envs" in row else str(s["runs"])
        wall = row.get("wall_clock") or fmt_minutes(s.get("wall_clock_s"))
        lines.append(f"| {row['label']} | {s['J_mean'][-1]:.2f} ± {s['J_ci'][-1]:.2f} | {s['L_mean'][-1]:.1f} | "
                     f"{published_j} | {published_l} | {size} | {wall} | `{row['command']}` |")
    return lines


def with_tables(text: str, experiments: list[dict], figures: Path = FIGURES) -> str:
    """``text`` with every experiment's table between its markers replaced."""
    for experiment in experiments:
        start, end = f"<!-- table:{experiment['id']} -->", f"<!-- /table:{experiment['id']} -->"
        pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
        if not pattern.search(text):
            raise SystemExit(f"report.py: error: {RESULTS.name} has no {start} ... {end} block")
        body = "\n".join([start, *table(experiment, figures), end])
        text = pattern.sub(lambda _, body=body: body, text)
    return text


def draw(experiment: dict, figures: Path = FIGURES) -> list[Path]:
    """The experiment's J and L figures, the published final values as bars at the last epoch."""
    from hcgl_torch.experiment import plot_curves

    rows = [r for r in experiment["rows"] if r.get("plot", True)]
    summaries = {r["label"]: summary_of(r["name"], figures) for r in rows}
    published = {r["label"]: r["published"] for r in rows if r.get("published")}
    return plot_curves(summaries, figures, prefix=experiment["id"] + "_", published=published)


def add(folder: Path, name: str, experiments: list[dict], figures: Path = FIGURES) -> None:
    """Store ``folder``'s summary as row ``name``'s."""
    if not any(r["name"] == name for e in experiments for r in e["rows"]):
        known = ", ".join(r["name"] for e in experiments for r in e["rows"])
        raise SystemExit(f"report.py: error: --add: no row {name!r} in {MANIFEST.name} (rows: {known}); "
                         "add the row there first")
    shutil.copyfile(folder / "summary.json", figures / f"{name}_summary.json")


def main(argv: list[str] | None = None) -> None:
    p = cli_parser(__doc__, EXAMPLES, prog="report.py")
    p.add_argument("--check", action="store_true",
                   help="only compare docs/results.md's tables with the stored summaries (exit 1 if they differ)")
    p.add_argument("--add", nargs=2, metavar=("FOLDER", "NAME"),
                   help="store a run folder's summary.json as row NAME's, then regenerate")
    p.add_argument("--no-figures", action="store_true", help="rewrite the tables only")
    args = p.parse_args(argv)
    if args.add:
        problem = run_folder_error(Path(args.add[0]), "summary.json")
        if problem:
            p.error(f"--add {problem}")
        if args.check:
            p.error("--check compares, --add changes: give one of them")
    experiments = load_manifest()
    if args.add:
        add(Path(args.add[0]), args.add[1], experiments)
    text = RESULTS.read_text()
    new = with_tables(text, experiments)
    if args.check:
        if new != text:
            raise SystemExit(f"{RESULTS} is out of date with {MANIFEST.parent}: run python recipes/report.py")
        print(f"{RESULTS.relative_to(ROOT)}: tables up to date")
        return
    RESULTS.write_text(new)
    print("wrote", RESULTS.relative_to(ROOT))
    if not args.no_figures:
        for experiment in experiments:
            print("wrote", *(str(path.relative_to(ROOT)) for path in draw(experiment)))


if __name__ == "__main__":
    main()
