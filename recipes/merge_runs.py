"""Merge run folders that split one experiment's runs by seed into one run folder.

    python recipes/ship_steering_big.py --setting ghavamzadeh --runs 10 --seed 0  --out runs/a &
    python recipes/ship_steering_big.py --setting ghavamzadeh --runs 10 --seed 10 --out runs/b &
    python recipes/merge_runs.py runs/a/ship_big_* runs/b/ship_big_* --out runs

Run r of a recipe depends only on its seed (``seed + r``), never on the other runs of its
batch (``tests/test_runs.py``), so shards with seeds ``s .. s+R1-1``, ``s+R1 .. s+R1+R2-1``,
... give exactly the metrics of one process with ``--seed s --runs R1+R2+...``: that is how
the two cores of a machine run one experiment. The shards must have the same configuration
apart from ``seed``, ``runs`` and ``out``, and tile the seeds without gaps. The merged
folder has ``config.json`` (with the shard folders), ``metrics.csv``, ``summary.json``
(``wall_clock_s``: the longest shard, as they ran side by side; ``core_seconds``: their
sum) and ``J.png``/``L.png``; ``recipes/compare.py`` reads it like any run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

from cli import ROOT, cli_parser, print_results, run_folder_error

EXAMPLES = """\
examples:
  # two shards of one experiment, then their merged folder under runs/
  python recipes/ship_steering_big.py --setting ghavamzadeh --runs 10 --seed 0  --out runs/a
  python recipes/ship_steering_big.py --setting ghavamzadeh --runs 10 --seed 10 --out runs/b
  python recipes/merge_runs.py runs/a/ship_big_* runs/b/ship_big_* --out runs"""

# keys that may differ between shards (or describe one process only)
# (``args``: the shard's command line, its --seed, --runs, --out and --threads; ``resumed``: when)
PER_SHARD = {"seed", "runs", "out", "started", "git_commit", "batch_size", "args", "resumed"}
# options that only schedule the runs (when each moves on to its next phase, when checkpoints
# are written) and change no number (tests/test_async_epochs.py): shards may differ in them,
# or predate them
SCHEDULING_OPTIONS = {"async_epochs"}


def config_differences(a: dict, b: dict) -> list[str]:
    """The configuration keys (``options.<name>`` for recipe options) in which two shards
    differ, apart from the per-shard keys and the scheduling options."""
    differ = [k for k in set(a) | set(b) if k not in PER_SHARD | {"options"} and a.get(k) != b.get(k)]
    opts_a, opts_b = a.get("options") or {}, b.get("options") or {}
    differ += [f"options.{k}" for k in set(opts_a) | set(opts_b)
               if k not in SCHEDULING_OPTIONS and opts_a.get(k) != opts_b.get(k)]
    return sorted(differ)


def read_shard(folder: Path) -> tuple[dict, list[tuple[int, int, float, float]], dict]:
    from hcgl_torch.experiment import read_metrics

    config = json.loads((folder / "config.json").read_text())
    metrics = read_metrics(folder)
    summary = json.loads((folder / "summary.json").read_text())
    return config, metrics, summary


def merge(folders: list[Path], out: Path) -> Path:
    """Write the merged run folder under ``out``; returns it."""
    from hcgl_torch.experiment import new_run_dir, plot_curves, summarize, write_metrics

    shards = sorted((read_shard(f) + (f,) for f in folders), key=lambda s: s[0]["seed"])
    first = shards[0][0]
    for config, _, _, folder in shards[1:]:
        differ = config_differences(first, config)
        if differ:
            raise ValueError(f"{folder}: configuration differs from {shards[0][3]} in {differ}")
    seed = first["seed"]
    for config, _, _, folder in shards:
        if config["seed"] != seed:
            raise ValueError(f"{folder}: seeds must follow on without gaps or overlaps; expected seed {seed}, "
                             f"found {config['seed']}")
        seed += config["runs"]
    epochs = [{m[0] for m in metrics} for _, metrics, _, _ in shards]
    common = set.intersection(*epochs)
    if any(e != common for e in epochs):
        raise ValueError(f"shards finished different epochs: {[max(e) for e in epochs]} (resume the shorter ones)")
    merged = []
    for config, metrics, _, _ in shards:
        offset = config["seed"] - first["seed"]
        merged += [(e, offset + r, j, length) for e, r, j, length in metrics]
    merged.sort()
    runs = seed - first["seed"]
    config = {k: v for k, v in first.items() if k not in ("out", "started", "git_commit", "args", "resumed")}
    config.update(runs=runs, seed=first["seed"], batch_size=[runs, *first["batch_size"][1:]],
                  shards=[{"folder": str(f), "seed": c["seed"], "runs": c["runs"], "git_commit": c.get("git_commit")}
                          for c, _, _, f in shards])
    folder = new_run_dir(out, f"{first['experiment']}_{first['setting']}_merged")
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    write_metrics(folder, merged)
    summary = summarize(merged)
    sums = [s for _, _, s, _ in shards]
    summary["wall_clock_s"] = max(s["wall_clock_s"] for s in sums)
    summary["core_seconds"] = sum(s["wall_clock_s"] for s in sums)
    summary["env_steps"] = sum(s["env_steps"] for s in sums)
    summary["cycles"] = max(s["cycles"] for s in sums)
    element_cycles = sum(s["cycles"] * c["runs"] * c["envs"] for (c, _, _, _), s in zip(shards, sums))
    summary["live_fraction"] = summary["env_steps"] / max(1, element_cycles)
    for key in ("J_range", "L_range"):  # the metrics' possible ranges, which the plots clip to
        if key in sums[0]:
            summary[key] = sums[0][key]
    if all("slowest_run_cycles" in s for s in sums):
        summary["slowest_run_cycles"] = max(s["slowest_run_cycles"] for s in sums)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_curves({first["setting"]: summary}, folder)
    return folder


def main(argv: list[str] | None = None) -> None:
    p = cli_parser(__doc__, EXAMPLES, prog="merge_runs.py")
    p.add_argument("folders", nargs="+", type=Path, help="run folders of the shards")
    p.add_argument("--out", type=Path, default=ROOT / "runs", help="folder receiving the merged run folder")
    args = p.parse_args(argv)
    for folder in args.folders:
        problem = run_folder_error(folder, "metrics.csv")
        if problem:
            p.error(problem)
    if len(set(map(Path.resolve, args.folders))) != len(args.folders):
        p.error("a shard folder is given twice")
    blocking = next((q for q in [args.out, *args.out.parents] if q.exists()), None)
    if blocking is not None and not blocking.is_dir():
        p.error(f"--out {args.out}: {blocking} is a file, not a folder")
    try:
        folder = merge(args.folders, args.out)
    except ValueError as e:  # shards that do not make one experiment
        p.error(str(e))
    print_results([folder])


if __name__ == "__main__":
    main()
