"""Every benchmark script imports: a renamed or removed toolkit module breaks the benchmark
that uses it here, not when someone next runs it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

FOLDER = Path(__file__).resolve().parent.parent / "benchmarks"
BENCHMARKS = sorted(FOLDER.glob("*.py"))


@pytest.mark.parametrize("path", BENCHMARKS, ids=[p.stem for p in BENCHMARKS])
def test_benchmark_imports(path, monkeypatch):
    monkeypatch.syspath_prepend(str(FOLDER))  # a script's own folder, as when it runs: its helper modules
    spec = importlib.util.spec_from_file_location(f"benchmark_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # a script runs only under __main__
    if '__name__ == "__main__"' in path.read_text():
        assert callable(getattr(module, "main", None)), f"{path.name} has no main()"
