"""Sweep a recipe's options: a grid (or a list) of overrides x settings x seed shards.

    python recipes/sweep.py ship_steering_small --grid pgpe-step=0.5,1.5,4.5 -- --setting PGPE --runs 100 --workers 4
    python recipes/sweep.py segway --point "--episodes 50" --point "--episodes 100" --backend local -- --setting REPS

Every grid point is the recipe's command line after ``--`` plus the point's options
(``--grid OPT=V1,V2,...``: one value of each gridded option, all combinations; ``--point
"ARGS"``: one point per ``--point``); each of its settings runs as the recipe's seed shards
(``--workers``), all points' shards as one pool of Ray tasks (``--backend ray``, the default)
or local processes. Every point is checked against the recipe's parser before anything
runs. The sweep folder ``<out>/sweep_<recipe>_<time>/`` holds one folder per point (its
shards and merged run folders, as the recipe's ``--workers`` writes them), ``sweep.md`` and
``sweep.csv`` (final J with its 95% t-interval per point and setting) and ``compare_J.png``
/ ``compare_L.png`` (recipes/compare.py: every point's curves overlaid).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import itertools
import json
import shlex
import sys
import time
from pathlib import Path

from cli import ROOT, OneLineErrors
from cli_defaults import cores

RECIPES = ["ship_steering_small", "ship_steering_big", "segway"]  # the run-folder recipes (base_parser)
SWEEP_OWNS = ("--out", "--resume", "--backend", "--ray-address")
"""Recipe options the sweep sets itself (``--no-progress``: the sweep's own bar)."""


class PointError(Exception):
    """A grid point the recipe's parser refuses."""


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The sweep's options and the recipe's command line (after ``--``)."""
    split = argv.index("--") if "--" in argv else len(argv)
    p = OneLineErrors(prog="sweep.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                      allow_abbrev=False)
    p.add_argument("recipe", choices=RECIPES)
    p.add_argument("--grid", action="append", default=[], metavar="OPT=V1,V2",
                   help="a recipe option and its values (repeat for a product grid)")
    p.add_argument("--point", action="append", default=[], metavar="ARGS",
                   help="one grid point's recipe options, e.g. \"--episodes 50 --pgpe-step 3\" (repeatable)")
    p.add_argument("--backend", choices=["ray", "local"], default="ray")
    p.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                   help="--backend ray: the cluster to join (default: RAY_ADDRESS, else a local Ray instance)")
    p.add_argument("--out", default=str(ROOT / "runs"), help="folder receiving the sweep folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = p.parse_args(argv[:split])
    recipe_argv = argv[split + 1:]
    if bool(args.grid) == bool(args.point):
        p.error("give --grid OPT=V1,V2,... (one or more) or --point ARGS (one or more), not both")
    if args.ray_address and args.backend != "ray":
        p.error(f"--ray-address {args.ray_address} applies only to --backend ray")
    owned = [a.split("=")[0] for a in recipe_argv + [x for pt in args.point for x in shlex.split(pt)]
             if a.split("=")[0] in SWEEP_OWNS]
    if owned:
        p.error(f"{owned[0]} is the sweep's to set: give it before --, not to the recipe")
    args.points = points(args, p)
    return args, recipe_argv


def points(args: argparse.Namespace, p: argparse.ArgumentParser) -> list[tuple[str, list[str]]]:
    """The grid points as ``(label, recipe options)``."""
    if args.point:
        return [(" ".join(shlex.split(pt)) or "recipe defaults", shlex.split(pt)) for pt in args.point]
    axes = []
    for spec in args.grid:
        name, _, values = spec.partition("=")
        name = name.removeprefix("--")
        if not name or not values or any(not v for v in values.split(",")):
            p.error(f"--grid {spec}: expected OPTION=VALUE1,VALUE2,...")
        axes.append([(f"{name}={v}", [f"--{name}", v]) for v in values.split(",")])
    return [(" ".join(lab for lab, _ in combo), [a for _, opt in combo for a in opt])
            for combo in itertools.product(*axes)]


def check_point(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed by the recipe's parser, its error raised as :class:`PointError`."""

    def refuse(message: str):
        raise PointError(message)

    parser.error = refuse  # type: ignore[method-assign]
    return parser.parse_args(argv)


def folder_name(label: str) -> str:
    """A grid point's folder: its label, e.g. ``pgpe-step=0.5``, ``episodes_50`` for ``--episodes 50``."""
    name = " ".join(word.lstrip("-") for word in label.split())
    return "".join(c if c.isalnum() or c in "=.,-_" else "_" for c in name) or "point"


def main(argv: list[str] | None = None) -> list[dict]:
    args, recipe_argv = parse(list(sys.argv[1:] if argv is None else argv))
    recipe = importlib.import_module(args.recipe)
    parsed = []
    for label, options in args.points:  # every point checked before anything runs
        point_argv = [*recipe_argv, *options, "--out", args.out, "--no-progress"]
        try:
            check_point(recipe.make_parser(), point_argv)
        except PointError as e:
            print(f"sweep.py: error: grid point {label}: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        parsed.append((label, options))

    import common

    backend = argparse.Namespace(backend=args.backend, ray_address=args.ray_address, no_progress=args.no_progress)
    with common.backend_session(backend):  # a Ray cluster is reached before any folder is made
        rows = run_sweep(args, recipe_argv, recipe, parsed, backend)
    return rows


def run_sweep(args: argparse.Namespace, recipe_argv: list[str], recipe, parsed: list[tuple[str, list[str]]],
              backend: argparse.Namespace) -> list[dict]:
    """The sweep's shards, run and merged; its table and figure."""
    import common

    from hcgl_torch.experiment import new_run_dir

    folder = new_run_dir(args.out, f"sweep_{args.recipe}")
    jobs, plans = [], []
    for label, options in parsed:
        out = folder / folder_name(label)
        point_argv = [*recipe_argv, *options, "--out", str(out), "--no-progress"]
        parser = recipe.make_parser()
        point = parser.parse_args(point_argv)
        point_jobs, shards = common.shard_jobs(point, point_argv, parser, out / "shards", own_folders=True)
        plans.append((label, point, shards, out))
        jobs += [(job, point.epochs + 1) for job in point_jobs]
    (folder / "sweep.json").write_text(json.dumps({"recipe": args.recipe, "recipe_argv": recipe_argv,
                                                   "points": [{"label": lab, "options": opt} for lab, opt in parsed],
                                                   "backend": args.backend}, indent=2))
    print(f"{len(parsed)} grid point(s), {len(jobs)} shard(s) on {args.backend}; sweep folder {folder}", flush=True)
    started = time.perf_counter()
    backend.workers = _local_processes([j for j, _ in jobs])
    done = common.run_jobs(args.recipe, [j for j, _ in jobs], backend, [t for _, t in jobs])
    rows = []
    for label, point, shards, out in plans:
        for setting, run in zip(shards, common.merge_shards(point, shards, done, out=out)):
            summary = json.loads((run / "summary.json").read_text())
            rows.append({"point": label, "setting": setting, "runs": summary["runs"],
                         "epochs": len(summary["epochs"]) - 1, "J": summary["J_mean"][-1], "J_ci": summary["J_ci"][-1],
                         "L": summary["L_mean"][-1], "wall_clock_s": summary["wall_clock_s"], "folder": str(run)})
    write_table(rows, folder)
    compare = importlib.import_module("compare")
    several = len({r["setting"] for r in rows}) > 1
    compare.main([*(r["folder"] for r in rows), "-o", str(folder / "compare.png"),
                  *(a for r in rows for a in ("--label", f"{r['setting']} {r['point']}" if several else r["point"]))])
    print(f"sweep of {len(rows)} run folder(s) in {time.perf_counter() - started:.0f} s: {folder}", flush=True)
    return rows


def _local_processes(jobs: list[tuple[list[str], Path, Path]]) -> int:
    """The local backend's processes at a time: as many as the cores hold at each job's threads."""
    from ray_backend import _value

    threads = max(int(_value(argv, "--threads", "1")) for argv, _, _ in jobs)
    return max(1, cores() // threads)


def write_table(rows: list[dict], folder: Path) -> None:
    """``sweep.md`` (printed) and ``sweep.csv``: final J +- 95% CI per grid point and setting."""
    lines = ["| grid point | setting | runs | epochs | final J (95% CI) | final L | wall clock |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['point']} | {r['setting']} | {r['runs']} | {r['epochs']} | {r['J']:.2f} ± {r['J_ci']:.2f} | "
              f"{r['L']:.1f} | {r['wall_clock_s'] / 60:.1f} min |" for r in rows]
    (folder / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)
    with open(folder / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["point", "setting", "runs", "epochs", "J", "J_ci", "L", "wall_clock_s",
                                          "folder"])
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
