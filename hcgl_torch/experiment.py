"""Experiment harness for recipes: run folders, metrics, plots, checkpoints and resume.

A recipe builds the env and the graph, then hands them to :class:`Experiment`, which runs
the paper's protocol: evaluate before learning (epoch 0), then per epoch learn and
evaluate. Every run writes a new folder with::

    config.json      the full configuration (the recipe's command line included), package
                     versions, git commit
    events.*         TensorBoard (per-run and mean J, L; block returns, norms, fit diagnostics)
    metrics.csv      epoch, run, J, L
    summary.json     per epoch: mean and 95% t-interval of J and L over runs; their ranges
    J.png, L.png     mean with 95% CI bands (clipped to the metric's range)
    graph.dot, .svg, .png   the control-graph diagram
    checkpoint.pt    after every epoch (``--resume FOLDER`` continues from it): tensors,
                     numbers, strings and containers only, loaded with ``weights_only=True``
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import torch

from hcgl_torch.env_attrs import env_attribute
from hcgl_torch.graph import ControlGraph
from hcgl_torch.results import (  # noqa: F401  (also imported from here by the recipes)
    METRIC_LABELS,
    plot_curves,
    read_metrics,
    summarize,
    t_interval,
    write_metrics,
)
from hcgl_torch.runner import Runner


@dataclass
class ExperimentConfig:
    """What a recipe run is: the setting, its budget and its switches."""

    experiment: str
    setting: str
    runs: int = 100
    envs: int = 1
    epochs: int = 25
    episodes: int = 200
    eval_episodes: int = 50
    seed: int = 0
    out: str = "runs"
    options: dict = field(default_factory=dict)
    args: dict = field(default_factory=dict)  # the recipe's parsed command line (what --resume reads back)


# options that cannot change a run's numbers: a resumed run may use other values
NEUTRAL_OPTIONS = {"threads"}
# the masked engine's options do nothing on the Runner engine (compiling the env step is compared:
# it rounds float32 differently)
NEUTRAL_WITH_RUNNER = {"masked_compile", "masked_reset_pass"}


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("torch", "torchrl", "tensordict", "gymnasium", "stable-baselines3", "tensorboard", "hcgl_torch"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def new_run_dir(root: str | Path, name: str) -> Path:
    """A fresh folder ``root/name_YYYYmmdd-HHMMSS[_k]`` (never an existing one)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    path = root / f"{name}_{stamp}"
    k = 1
    while path.exists():
        path = root / f"{name}_{stamp}_{k}"
        k += 1
    path.mkdir()
    return path


class Experiment:
    """Runs a recipe's protocol with logging, checkpoints and resume.

    Parameters
    ----------
    config:
        the :class:`ExperimentConfig`.
    env, graph:
        the batched env (batch ``[runs, envs]``) and the control graph.
    before_epoch:
        optional ``fn(epoch, graph, runs)`` called before each learning epoch (e.g. freezing
        a level for the first epochs, an epsilon schedule); ``runs`` is the bool ``[R]`` mask
        of the runs starting it (all runs unless ``options["async_epochs"]`` is set).
    trajectories:
        optional ``fn(runner, folder)`` called once at the end to draw a few evaluation
        trajectories.
    learn_callback:
        optional ``fn(td)`` called after every learning cycle (e.g. an exploration schedule).
    run_dir:
        resume into this folder (its ``checkpoint.pt``) instead of making a new one.
    progress:
        show a progress bar.
    j_range:
        the possible range ``(low, high)`` of J (``None``: unbounded), which the plots' CI
        bands are clipped to; L's is ``[0, env.horizon]``.

    With ``config.options["async_epochs"] = K > 0`` each run goes through K epochs on its
    own (:meth:`~hcgl_torch.runner.Runner.run_epochs`) between checkpoints, which are then
    written every K epochs (and each epoch's wall clock is the K epochs' share).
    ``config.options["engine"] = "masked"`` runs the learn / evaluate calls on the masked
    engine (:class:`~hcgl_torch.runner.Runner` with ``compile`` set; not with async epochs and a ``before_epoch``
    hook).
    """

    def __init__(self, config: ExperimentConfig, env, graph: ControlGraph,
                 before_epoch: Callable[[int, ControlGraph], None] | None = None,
                 trajectories: Callable[[Runner, Path], None] | None = None,
                 learn_callback: Callable | None = None, run_dir: str | Path | None = None,
                 progress: bool = True, j_range: tuple[float | None, float | None] = (None, None)) -> None:
        self.config, self.env, self.graph = config, env, graph
        self.j_range = list(j_range)
        self.before_epoch, self.trajectories, self.progress = before_epoch, trajectories, progress
        self.learn_callback = learn_callback
        # options are checked before a run folder is made, so a rejected config leaves none behind
        self.async_epochs = int(config.options.get("async_epochs", 0) or 0)
        if self.async_epochs < 0:
            raise ValueError(f"async_epochs must be >= 0, got {self.async_epochs}")
        if self.async_epochs and config.options.get("evaluation") == "deterministic":
            raise ValueError("async_epochs needs stochastic evaluation: the agents' deterministic flag is shared "
                             "by all runs, and with async epochs runs evaluate while others learn")
        engine = config.options.get("engine", "runner")
        if engine not in ("runner", "masked"):
            raise ValueError(f"engine must be 'runner' or 'masked', got {engine!r}")
        runner_kw = {"rounds": bool(config.options.get("rounds", False))}
        if engine == "masked":
            Runner.check_supported(env, graph)
            if self.async_epochs and before_epoch is not None:
                raise ValueError("the masked engine runs async epochs without before_epoch hooks (use the runner "
                                 "engine, or no async_epochs)")
            runner_kw["compile"] = config.options.get("masked_compile", "aot") if config.options.get("compile", True) \
                else "eager"
            reset_pass = config.options.get("masked_reset_pass", "when-needed")
            if reset_pass not in ("when-needed", "every-cycle"):
                raise ValueError(f"masked_reset_pass must be 'when-needed' or 'every-cycle', got {reset_pass!r}")
            runner_kw["skip_idle_resets"] = reset_pass == "when-needed"
        if run_dir is None:
            self.dir = new_run_dir(config.out, f"{config.experiment}_{config.setting}")
            self.resumed = False
        else:
            self.dir = Path(run_dir)
            self.resumed = (self.dir / "checkpoint.pt").exists()
        self._checkpoint = None
        if self.resumed:  # before the runner opens a TensorBoard file in the folder
            self._check_same_config()
            self._checkpoint = load_checkpoint(self.dir / "checkpoint.pt")
        self.runner = Runner(env, graph, seed=config.seed, log_dir=self.dir, log_per_run=True, **runner_kw)
        self.metrics: list[tuple[int, int, float, float]] = []
        self.epoch_seconds: list[float] = []

    # ------------------------------------------------------------------ protocol
    def run(self) -> dict:
        """Run (or continue) all epochs; returns the summary."""
        cfg = self.config
        start = 0
        if self.resumed:
            start = self._load_checkpoint()
        else:
            self.graph.render(self.dir / "graph")
        self._write_config()  # on resume too: the folder's config.json then says how many epochs it has
        bar = None
        summary = None
        if self.progress:  # counts the learning epochs (epoch 0, the evaluation before learning, is not one)
            from tqdm import tqdm

            bar = tqdm(total=cfg.epochs, initial=max(0, start - 1), desc=f"{cfg.experiment}/{cfg.setting}",
                       unit="epoch")
        epoch = start
        while epoch <= cfg.epochs:
            t0 = time.perf_counter()
            steps0 = self.runner.total_steps
            epochs = list(range(epoch, min(epoch + max(1, self.async_epochs), cfg.epochs + 1)))
            if self.async_epochs:
                with self._episode_bar(f"epochs {epochs[0]}-{epochs[-1]}"):
                    evals = self.runner.run_epochs(epochs, cfg.episodes, cfg.eval_episodes, self.before_epoch,
                                                   self.learn_callback)
            else:
                if epoch > 0:
                    if self.before_epoch is not None:
                        self.before_epoch(epoch, self.graph, torch.ones(cfg.runs, dtype=torch.bool))
                    with self._episode_bar(f"epoch {epoch} learn"):
                        self.runner.learn(cfg.episodes, callback=self.learn_callback)
                with self._episode_bar(f"epoch {epoch} eval"):
                    evals = [self._evaluate(cfg.eval_episodes)]
            dt = time.perf_counter() - t0
            for e, stats in zip(epochs, evals):
                for r in range(stats.J.numel()):
                    self.metrics.append((e, r, float(stats.J[r]), float(stats.L[r])))
                self.epoch_seconds.append(dt / len(epochs))
            epoch = epochs[-1] + 1
            self._save_checkpoint(epoch)
            summary = self._write_results()  # after every checkpoint, so an interrupted run is readable
            if bar is not None:
                rate = (self.runner.total_steps - steps0) / max(dt, 1e-9)
                bar.set_postfix(J=f"{stats.J.mean():.2f}", L=f"{stats.L.mean():.0f}", steps_s=f"{rate:,.0f}")
                bar.update(len([e for e in epochs if e > 0]))
        if bar is not None:
            bar.close()
        if summary is None:  # resumed after the last epoch: nothing ran, write once
            summary = self._write_results()
        (self.dir / "DONE").write_text(f"{cfg.epochs} epochs\n")
        if self.trajectories is not None:
            self.trajectories(self.runner, self.dir)
        self.runner.close()
        return summary

    @contextmanager
    def _episode_bar(self, desc: str):
        """A second progress bar over the episodes (all runs) of one learn/evaluate call."""
        if not self.progress:
            yield
            return
        from tqdm import tqdm

        bar = tqdm(desc=desc, unit="ep", position=1, leave=False, dynamic_ncols=True)

        def update(ended: int, total: int) -> None:
            bar.total = total
            bar.update(ended - bar.n)

        self.runner.progress = update
        try:
            yield
        finally:
            self.runner.progress = None
            bar.close()

    def _evaluate(self, n_episodes: int):
        deterministic = self.config.options.get("evaluation") == "deterministic"
        agents = [b.agent for b in self.graph.learning_blocks]
        for a in agents:
            a.deterministic = deterministic
        try:
            return self.runner.evaluate(n_episodes)
        finally:
            for a in agents:
                a.deterministic = False

    # ------------------------------------------------------------------ outputs
    def _write_config(self) -> None:
        """``config.json``; a resumed run keeps the saved one, with its epochs (and command line's)
        brought up to this run's and the resume recorded."""
        path = self.dir / "config.json"
        if self.resumed and path.exists():
            data = json.loads(path.read_text())
            data["epochs"] = self.config.epochs
            if "args" in data:
                data["args"]["epochs"] = self.config.epochs
            data.setdefault("resumed", []).append({"at": datetime.now().isoformat(), "git_commit": git_commit(),
                                                   "epochs": self.config.epochs})
        else:
            data = asdict(self.config)
            data.update(versions=package_versions(), git_commit=git_commit(), started=datetime.now().isoformat(),
                        batch_size=list(self.env.batch_size),
                        blocks=[f"{b.name}: {b.describe()}" for b in self.graph.all_blocks])
        path.write_text(json.dumps(data, indent=2, default=str))

    def _write_results(self) -> dict:
        write_metrics(self.dir, self.metrics)
        summary = summarize(self.metrics)
        summary["wall_clock_s"] = sum(self.epoch_seconds)
        summary["env_steps"] = self.runner.total_steps
        summary["cycles"] = self.runner.total_cycles
        # share of element-cycles spent in an episode (the rest idle, waiting for the slowest)
        element_cycles = self.runner.total_cycles * self.env.batch_size.numel()
        summary["live_fraction"] = self.runner.total_steps / max(1, element_cycles)
        # the cycles of the slowest run counting only those in which it had a live element:
        # what a runner letting every run go through its phases on its own would need
        summary["slowest_run_cycles"] = int(self.runner.run_cycles.max())
        summary["J_range"], summary["L_range"] = self.j_range, [0, env_attribute(self.env, "horizon")]
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
        plot_curves({self.config.setting: summary}, self.dir)
        return summary

    # ------------------------------------------------------------------ checkpoints
    def _save_checkpoint(self, next_epoch: int) -> None:
        ckpt = {
            "next_epoch": next_epoch,
            "graph": self.graph.state_dict(),
            "env_rng": env_rng_state(self.env),
            "runner": {"epoch": self.runner.epoch, "total_steps": self.runner.total_steps,
                       "total_cycles": self.runner.total_cycles, "run_cycles": self.runner.run_cycles},
            "metrics": self.metrics,
            "epoch_seconds": self.epoch_seconds,
        }
        tmp = self.dir / "checkpoint.pt.tmp"
        torch.save(ckpt, tmp)
        tmp.replace(self.dir / "checkpoint.pt")

    def _check_same_config(self) -> None:
        """A resumed run must continue the same experiment: only ``epochs``, ``out``, the
        command line as typed and the options that change no number
        (:data:`NEUTRAL_OPTIONS`) may differ; the error names the keys that do."""
        path = self.dir / "config.json"
        if not path.exists():
            return
        saved = json.loads(path.read_text())
        current = json.loads(json.dumps(asdict(self.config), default=str))
        for config in (saved, current):  # folders from before these switches: in step, on the Runner
            config.get("options", {}).setdefault("async_epochs", 0)
            config.get("options", {}).setdefault("engine", "runner")
        differ = [(k, saved[k], v) for k, v in current.items()
                  if k not in ("epochs", "out", "args", "options") and k in saved and saved[k] != v]
        old, new = saved.get("options", {}), current["options"]
        neutral = NEUTRAL_OPTIONS | (NEUTRAL_WITH_RUNNER if new.get("engine") == "runner" else set())
        differ += [(f"options.{k}", old.get(k), new.get(k)) for k in sorted(set(old) | set(new))
                   if k not in neutral and old.get(k) != new.get(k)]
        if differ:
            detail = ", ".join(f"{k}: saved {a!r}, now {b!r}" for k, a, b in differ)
            raise ValueError(f"--resume {self.dir}: the configuration differs from the saved one ({detail})")

    def _load_checkpoint(self) -> int:
        ckpt, self._checkpoint = self._checkpoint, None
        self.graph.load_state_dict(ckpt["graph"])
        set_env_rng_state(self.env, ckpt["env_rng"])
        self.runner.epoch = ckpt["runner"]["epoch"]
        self.runner.total_steps = ckpt["runner"]["total_steps"]
        self.runner.total_cycles = ckpt["runner"].get("total_cycles", 0)
        if "run_cycles" in ckpt["runner"]:
            self.runner.run_cycles = ckpt["runner"]["run_cycles"].clone()
        self.metrics = [tuple(m) for m in ckpt["metrics"]]
        self.epoch_seconds = list(ckpt["epoch_seconds"])
        return int(ckpt["next_epoch"])


class UnsafeCheckpointError(ValueError):
    """A checkpoint that holds more than tensors, numbers, strings and containers."""


def load_checkpoint(path: str | Path) -> dict:
    """``torch.load`` of a run folder's checkpoint with ``weights_only=True``: tensors, numbers,
    strings and containers only, so a folder received from someone else cannot run code on
    resume. A checkpoint carrying any other pickled object is refused."""
    import pickle

    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UnsafeCheckpointError(f"{path}: refused, it holds objects other than tensors, numbers, strings and "
                                    f"containers, which loading would have to execute ({first})") from None


def env_rng_state(env) -> dict | None:
    """The env's per-run random stream state (``env.rng``), if it has one."""
    rng = env_attribute(env, "rng")
    return rng.state_dict() if rng is not None else None


def set_env_rng_state(env, state: dict | None) -> None:
    rng = env_attribute(env, "rng")
    if state is not None and rng is not None:
        rng.load_state_dict(state)
