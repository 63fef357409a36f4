"""Seed shards as Ray tasks: what ``--backend ray`` runs instead of the local pool.

Each job ``(argv, out, log)`` of :func:`common.run_in_workers` (one setting's seed shard) is a
Ray task that runs ``recipe.main(argv)`` in a fresh worker process (``max_calls=1``: no state
of another shard, as the local pool's forks), with its stdout and stderr in ``log`` and its
run folder in ``out``: the same argv, threads, seeds and folders as a local worker, so the
merged folder is the local backend's (``tests/test_ray_backend.py``).

A task whose worker dies (killed process, lost node) is retried by Ray (``RETRIES`` times);
the retry finds the shard's run folder with its ``checkpoint.pt`` and continues it with
``--resume`` (the shard's argv again, so the same configuration), ending with the numbers of
an uninterrupted shard. The retry lands on a node that sees the folder where ``out`` is on
storage all nodes share; elsewhere it starts the shard again from epoch 0 (the same
numbers, later).

The task hands back its run folder's files (all but the checkpoint) and its log: where the
driver does not see the folder (no shared storage), it writes them under the same path, so
the merge, the shard logs and TensorBoard events are where the local pool puts them.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
from pathlib import Path

from common import ROOT

RETRIES = 3
"""How many times Ray runs a shard again whose worker died."""

KILL_ENV = "HCGL_RAY_KILL_SHARD"
"""Fault injection for tests: ``SEED:EPOCH`` makes the shard with ``--seed SEED`` kill its own
worker process (SIGKILL) on its first attempt, right after its checkpoint before ``EPOCH``."""

LARGE_FILES = {"checkpoint.pt", "checkpoint.pt.tmp"}
"""What a task does not hand back to the driver (hundreds of MB for some settings)."""


def connect(address: str | None, num_cpus: int | None = None) -> bool:
    """Connect to the Ray cluster at ``address`` (or ``RAY_ADDRESS``), or start a local
    instance with ``num_cpus`` (default: the machine's cores) whose node address is 127.0.0.1
    (the addresses it hands out; its gRPC servers listen on every interface), without dashboard;
    returns whether this call started Ray (so the caller shuts it down). A driver where Ray
    is running already (e.g. a test's instance) keeps it."""
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address == "local":
        # Ray's own switch for a single-machine instance (its default on macOS and Windows): the
        # node address 127.0.0.1 instead of the machine's network address. Read when ray is
        # imported (the environment, for the processes it starts), and by the driver at ray.init
        # (the constant: torchrl may have imported ray already)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
        from ray._private import ray_constants
    except ImportError:
        raise SystemExit("--backend ray needs the ray package: pip install -e '.[ray]'") from None
    if address == "local" and not ray.is_initialized():
        ray_constants.ENABLE_RAY_CLUSTER = False
    _check_reachable(address)
    if ray.is_initialized():
        return False
    kwargs = {"num_cpus": num_cpus} if address == "local" else {}
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        _refuse(f"--ray-address {address}: no Ray cluster there ({str(e).strip().splitlines()[0]})")
    return True


def _check_reachable(address: str) -> None:
    """Refuse a ``HOST:PORT`` where nothing listens at once: ``ray.init`` would retry for minutes."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # "local", "auto", a ray:// client address: ray.init's to check
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as e:
        _refuse(f"--ray-address {address}: nothing answers there ({e}); start the cluster's head with ray start --head")


def _refuse(message: str) -> None:
    """A bad --ray-address: one line on stderr, exit code 2 (as the recipes' option errors)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


@contextlib.contextmanager
def session(address: str | None):
    """Ray connected (:func:`connect`) for the ``with`` block, shut down after it if it
    started here: the driver connects before it makes any shard folder."""
    started = connect(address)
    try:
        yield
    finally:
        if started:
            import ray

            ray.shutdown()


def run_jobs(recipe: str, jobs: list[tuple[list[str], Path, Path]], totals: list[int], address: str | None = None,
             progress: bool = True) -> dict[Path, Path]:
    """Run ``recipe.main(argv)`` for the jobs ``(argv, out, log)`` as Ray tasks, each with the
    CPUs of its ``--threads``; returns, by log, the run folder each successful job wrote
    (failures are printed). ``totals``: each job's epochs (with epoch 0), for the one progress
    bar over all of them."""
    import ray

    started = connect(address)
    jobs = [(argv, Path(out).resolve(), Path(log).resolve()) for argv, out, log in jobs]
    kill = _kill_request()
    refs: dict = {}
    try:
        # workers import the recipe and the toolkit from this checkout (at the same path on every node)
        env = {"PYTHONPATH": os.pathsep.join([str(ROOT / "recipes"), str(ROOT),
                                              *filter(None, [os.environ.get("PYTHONPATH")])])}
        tracker = ray.remote(num_cpus=0)(_Progress).options(runtime_env={"env_vars": env}).remote()
        task = ray.remote(max_calls=1, max_retries=RETRIES)(_run_shard)
        for i, (argv, out, log) in enumerate(jobs):
            seed = int(_value(argv, "--seed", "0"))
            cpus = int(_value(argv, "--threads", "1"))
            refs[task.options(num_cpus=cpus, runtime_env={"env_vars": env}).remote(
                recipe, argv, str(out), str(log), kill[1] if kill and kill[0] == seed else None, tracker, i)] = i
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=sum(totals), unit="epoch", desc=f"{recipe}: {len(jobs)} shard(s) on Ray")
        done: dict[Path, Path] = {}
        finished: set[int] = set()
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
            for ref in ready:
                i = refs[ref]
                finished.add(i)
                _, out, log = jobs[i]
                try:
                    done[log] = _received(ray.get(ref), log)
                except ray.exceptions.RayError as e:
                    reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
                    print(f"shard {log.parent} failed: {reason} (its log: {log})", file=sys.stderr, flush=True)
            if bar is not None:
                counts = ray.get(tracker.counts.remote())
                n = sum(totals[i] if i in finished else min(counts.get(i, 0), totals[i]) for i in range(len(jobs)))
                bar.update(n - bar.n)
        if bar is not None:
            bar.close()
        return done
    except BaseException:  # e.g. Ctrl-C: stop the shards too
        for ref in refs:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


class _Progress:
    """A Ray actor holding each task's epochs done, for the driver's progress bar."""

    def __init__(self) -> None:
        self.done: dict[int, int] = {}

    def report(self, key: int, epochs: int) -> None:
        self.done[key] = epochs

    def counts(self) -> dict[int, int]:
        return self.done


def _run_shard(recipe: str, argv: list[str], out: str, log: str, kill_after: int | None, tracker, key: int) -> dict:
    """A Ray task: one shard, resumed from its checkpoint where an earlier attempt left one."""
    out_dir, log_path = Path(out), Path(log)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    folders = [d for d in out_dir.iterdir() if d.is_dir()]
    resumable = [d for d in folders if (d / "checkpoint.pt").exists()]
    for d in folders:  # an attempt that died before its first checkpoint left nothing to continue
        if d not in resumable:
            shutil.rmtree(d)
    if resumable:
        argv = [*argv, "--resume", str(resumable[0])]
    elif kill_after is not None:
        _die_after_checkpoint(kill_after)
    stop = threading.Event()
    reporter = threading.Thread(target=_report_epochs, args=(out_dir, tracker, key, stop), daemon=True)
    reporter.start()
    saved = os.dup(1), os.dup(2)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if resumable else os.O_TRUNC), 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        print(f"Ray task on {_node()} pid {os.getpid()}, {time.strftime('%H:%M:%S')}", flush=True)
        if resumable:
            print(f"worker lost: resuming {resumable[0]} from its checkpoint", flush=True)
        importlib.import_module(recipe).main(argv)
    except SystemExit as e:  # the parser's exit(0): a resumed shard that had finished its epochs
        if e.code not in (0, None):  # an error, in the log: Ray would take the exit for a lost worker and retry
            raise RuntimeError(f"the shard exited with {e.code}") from None
    except BaseException:  # in the shard's log, as a local worker's traceback
        traceback.print_exc()
        raise
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        stop.set()
        reporter.join()
    (folder,) = [d for d in out_dir.iterdir() if d.is_dir()]
    files = {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name not in LARGE_FILES}
    return {"folder": str(folder), "files": files, "log": log_path.read_bytes(), "pid": os.getpid()}


def _received(result: dict, log: Path) -> Path:
    """The task's run folder, written here from its files where this machine does not see it."""
    folder = Path(result["folder"])
    if not (folder / "config.json").exists():
        for name, data in result["files"].items():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(data)
    if not log.exists():
        log.write_bytes(result["log"])
    return folder


def _report_epochs(out: Path, tracker, key: int, stop: threading.Event) -> None:
    """Tell ``tracker`` the epochs in the shard's ``metrics.csv`` whenever they change."""
    seen = -1
    while not stop.wait(1.0):
        found = [d / "metrics.csv" for d in out.iterdir() if (d / "metrics.csv").exists()]
        if not found:
            continue
        try:
            epochs = len({line.split(",", 1)[0] for line in found[0].read_text().splitlines()[1:] if line})
        except OSError:  # rewritten while read
            continue
        if epochs != seen:
            tracker.report.remote(key, epochs)
            seen = epochs


def _die_after_checkpoint(epoch: int) -> None:
    """``KILL_ENV``'s fault: this process kills itself once the checkpoint before ``epoch`` is written."""
    from hcgl_torch.experiment import Experiment

    save = Experiment._save_checkpoint

    def save_then_die(self, next_epoch: int) -> None:
        save(self, next_epoch)
        if next_epoch >= epoch:
            print(f"{KILL_ENV}: killing worker {os.getpid()} after the checkpoint before epoch {next_epoch}",
                  flush=True)
            time.sleep(0.1)
            os.kill(os.getpid(), signal.SIGKILL)

    Experiment._save_checkpoint = save_then_die


def _node() -> str:
    import ray

    return ray.util.get_node_ip_address()


def _kill_request() -> tuple[int, int] | None:
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return None
    seed, epoch = spec.split(":")
    return int(seed), int(epoch)


def _value(argv: list[str], name: str, default: str) -> str:
    """The last value of option ``name`` in ``argv``."""
    value = default
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(name + "="):
            value = a.split("=", 1)[1]
    return value
