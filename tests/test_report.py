"""recipes/report.py: the results tables come from the stored summaries, and the stored
docs/results.md is what they give."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

import report  # noqa: E402


def _summary(j: list[float], j_ci: list[float], l: list[float], runs: int = 3) -> dict:
    return {"epochs": list(range(len(j))), "J_mean": j, "J_ci": j_ci, "L_mean": l, "L_ci": [1.0] * len(l),
            "runs": runs, "wall_clock_s": 90.0}


def _experiment() -> dict:
    return {"id": "toy", "title": "toy", "rows": [
        {"name": "toy_A", "label": "A", "envs": 2, "published": {"J": -66.0, "J_ci": 2.4, "L": 89},
         "command": "python recipes/x.py --setting A"},
        {"name": "toy_B", "label": "B", "envs": 2, "command": "python recipes/x.py --setting B", "plot": False},
    ]}


def test_table_reads_the_final_epoch_beside_the_published_numbers(tmp_path):
    (tmp_path / "toy_A_summary.json").write_text(json.dumps(_summary([-99.0, -70.125], [0.5, 1.234], [40.0, 91.26])))
    (tmp_path / "toy_B_summary.json").write_text(json.dumps(_summary([-98.0, -80.0], [0.1, 2.0], [30.0, 60.0], 5)))
    lines = report.table(_experiment(), tmp_path)
    assert lines[0] == report.HEADER and lines[1] == "|---|---|---|---|---|---|---|---|"
    assert lines[2] == ("| A | -70.12 ± 1.23 | 91.3 | -66.0 ± 2.4 | 89 | 3 × 2 | 1.5 min | "
                        "`python recipes/x.py --setting A` |")
    assert lines[3] == "| B | -80.00 ± 2.00 | 60.0 |  |  | 5 × 2 | 1.5 min | `python recipes/x.py --setting B` |"


def test_tables_replace_only_their_marked_blocks_and_figures_are_drawn(tmp_path):
    for name in ("toy_A", "toy_B"):
        (tmp_path / f"{name}_summary.json").write_text(json.dumps(_summary([-99.0, -70.0], [0.5, 1.0], [40, 90])))
    text = "intro\n<!-- table:toy -->\nold table\n<!-- /table:toy -->\nafter\n"
    new = report.with_tables(text, [_experiment()], tmp_path)
    assert new.startswith("intro\n<!-- table:toy -->\n| setting |") and new.endswith("<!-- /table:toy -->\nafter\n")
    assert "old table" not in new
    assert report.with_tables(new, [_experiment()], tmp_path) == new  # idempotent
    with pytest.raises(SystemExit, match="table:toy"):
        report.with_tables("no markers\n", [_experiment()], tmp_path)
    paths = report.draw(_experiment(), tmp_path)
    assert [p.name for p in paths] == ["toy_J.png", "toy_L.png"] and all(p.stat().st_size > 0 for p in paths)


def test_docs_results_tables_are_those_of_the_stored_summaries():
    text = report.RESULTS.read_text()
    assert report.with_tables(text, report.load_manifest()) == text, "run python recipes/report.py"


def test_add_refuses_an_unknown_row(tmp_path):
    with pytest.raises(SystemExit, match="no row 'nope'"):
        report.add(tmp_path, "nope", [_experiment()], tmp_path)
