"""The recipes' worker pool stops its shards when the parent is killed (``recipes/common.py``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

RECIPES = Path(__file__).resolve().parent.parent / "recipes"

SLEEPY = '''
import os, time
def main(argv):
    open(argv[0], "w").write(str(os.getpid()))
    time.sleep(300)
'''


def _state(pid: int) -> str | None:
    """The process's state letter (``Z`` for a zombie), or None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return next(line.split()[1] for line in status.splitlines() if line.startswith("State:"))


def test_sigterm_to_the_parent_stops_the_shards(tmp_path):
    (tmp_path / "sleepy.py").write_text(SLEEPY)
    pid_file, out = tmp_path / "shard.pid", tmp_path / "out"
    out.mkdir()
    parent = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(RECIPES)!r})
        from pathlib import Path
        import common
        common.POOL_PRELOAD = ()  # the toolkit's imports: seconds this test does not need
        out = Path({str(out)!r})
        common._run_pool("sleepy", [([{str(pid_file)!r}], out, out / "log.txt")], 1)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", parent], env=env)
    try:
        deadline = time.monotonic() + 120
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.1)
        shard = int(pid_file.read_text())
        assert _state(shard) not in (None, "Z")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 30
        while _state(shard) not in (None, "Z") and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _state(shard) in (None, "Z"), "the shard outlived its parent"
    finally:
        proc.kill()
