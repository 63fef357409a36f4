"""The README's Python snippets run as written (on a smaller budget), so the front page
cannot drift from the API."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from hcgl_torch.agents import SB3Agent

README = Path(__file__).resolve().parent.parent / "README.md"


def _shrink(code: str, replacements: dict[str, str]) -> str:
    for old, new in replacements.items():
        assert code.count(old) == 1, f"the README quickstart no longer contains {old!r}"
        code = code.replace(old, new)
    return code


def test_quickstart_and_agent_swap_run(tmp_path, monkeypatch):
    quickstart, swap = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[:2]  # the rest: test_docs.py
    quickstart = _shrink(quickstart, {"range(3)": "range(1)", "n_episodes=20": "n_episodes=2",
                                      "n_episodes=5": "n_episodes=2"})
    monkeypatch.chdir(tmp_path)  # the snippet writes under runs/, which need not exist yet
    namespace: dict = {}
    exec(compile(quickstart, "README quickstart", "exec"), namespace)
    exec(compile(swap, "README agent swap", "exec"), namespace)
    stats = namespace["stats"]
    assert stats.J.shape == (8,) and stats.L.shape == (8,)
    assert bool(torch.all(stats.J < 0)) and bool(torch.all(stats.L >= 1))  # the ship's rewards are <= 0
    assert (tmp_path / "runs" / "ship_small_graph.dot").read_text().startswith("digraph")
    assert list((tmp_path / "runs" / "quickstart").glob("events.out.tfevents.*"))
    assert isinstance(namespace["low"].agent, SB3Agent)
