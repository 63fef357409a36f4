"""The runner: owns the control cycle over a batched TorchRL environment."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from hcgl_torch.graph import ControlGraph
from hcgl_torch.keys import LIVE, Frame

DONE = ("done",)
REWARD_KEY = ("reward",)


Callback = Callable[[TensorDictBase], None]
Progress = Callable[[int, int], None]


@dataclass
class EpisodeStats:
    """Per-run results of a learn/evaluate call (all ``[R]``).

    ``J``: mean discounted return (env gamma) of the counted episodes; ``L``: mean length;
    ``episodes``: episodes counted; ``steps``: env steps taken by live elements;
    ``busy_cycles``: cycles in which the run had a live element (the call's length had the
    run not waited for the others).
    """

    J: Tensor
    L: Tensor
    episodes: Tensor
    steps: Tensor
    busy_cycles: Tensor | None = None


class Runner:
    """Drives ``graph`` on ``env`` with batch ``[R, E]`` (or ``[E]``/``[]``: R = 1).

    Each :meth:`learn` / :meth:`evaluate` call resets every environment, drops partial fit
    batches, and runs until every run has finished ``n_episodes`` episodes. A run's elements
    start its episodes in turn: first elements ``0 .. min(n, E) - 1``, then each element
    that finishes an episode takes the run's next one while any is left (lowest index first
    when several finish together). Every started episode is counted when it ends, so which
    episodes are counted does not depend on their lengths (taking the first n to *finish*
    would over-count short ones, e.g. failures), and a long episode does not hold back the
    rest of its element's share. An element with nothing left idles: it is not reset, its
    graph is frozen, nothing more of it is counted.

    Parameters
    ----------
    env:
        a batched TorchRL ``EnvBase`` with partial resets.
    graph:
        the :class:`~hcgl_torch.graph.ControlGraph`.
    gamma:
        discount of the reported J (default ``env.gamma`` or 1).
    seed:
        run r uses seed ``seed + r`` for the env and every learning block.
    log_dir:
        TensorBoard folder (``None``: no logging).
    log_per_run:
        also log J/L of each run (``J/run_007``) besides the mean.
    rounds:
        learn in synchronous rounds: each element of a run plays one episode per round, and
        an element that finished waits (idles) until every element of its run has, so that
        the episodes of a round all start under the same parameters. With E equal to a
        level's fit batch, each of its batches is E episodes drawn like E consecutive ones of
        a single environment (and nothing is in flight at its fit). Without rounds an element
        starts its next episode at once; fit batches then fill with whichever episodes end
        first (short ones, e.g. falls). Evaluation never waits. No effect for E = 1.

    Attributes
    ----------
    progress:
        optional ``progress(episodes_ended, episodes_total)``, summed over runs, called every
        ``progress_every`` cycles of a learn/evaluate call and at its end (one host sync each).
    """

    progress: Progress | None = None
    progress_every: int = 200

    def __init__(self, env, graph: ControlGraph, gamma: float | None = None, seed: int = 0,
                 log_dir: str | Path | None = None, log_per_run: bool = False, rounds: bool = False) -> None:
        self.env, self.graph = env, graph
        self.rounds = bool(rounds)
        bs = env.batch_size
        self.runs = bs[0] if len(bs) >= 2 else 1
        self.gamma = float(gamma if gamma is not None else getattr(env, "gamma", 1.0))
        self.seed = int(seed)
        env.set_seed(self.seed)
        graph.seed(self.seed)
        self.epoch = 0
        self.log_per_run = log_per_run
        self.writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_dir))
        self.total_steps = 0  # env steps of live elements
        self.total_cycles = 0  # control cycles (each steps the whole batch)
        # per run: cycles in which it had a live element, summed over calls (its own length)
        self.run_cycles = torch.zeros(self.runs, dtype=torch.int64)

    # ------------------------------------------------------------------ public
    def learn(self, n_episodes: int, callback: Callback | None = None) -> EpisodeStats:
        """Run ``n_episodes`` episodes per run with learning on.

        ``callback(td)`` is called after every control cycle with the cycle tensordict
        (observation, reward, done flags and every block output, before the partial reset)
        and ``td["hcgl", "live"]``: the elements that were in an episode this cycle (an idle
        element's flags are stale, e.g. ``done`` stays True).
        """
        stats = self._run(n_episodes, learning=True, callback=callback)
        if self.writer is not None:
            for block in self.graph.learning_blocks:
                mean, count = block.pop_returns()
                has = count > 0
                if bool(has.any()):
                    self.writer.add_scalar(f"{block.name}/return", mean[has].mean().item(), self.epoch)
                self.writer.add_scalar(f"{block.name}/param_norm", block.agent.parameter_norm().mean().item(),
                                       self.epoch)
                self.writer.add_scalar(f"{block.name}/fits", block.n_fits.float().mean().item(), self.epoch)
            self.writer.add_scalar("learn/J", stats.J.mean().item(), self.epoch)
            self.writer.add_scalar("learn/L", stats.L.mean().item(), self.epoch)
        return stats

    def evaluate(self, n_episodes: int, callback: Callback | None = None, log: bool = True) -> EpisodeStats:
        """Run ``n_episodes`` episodes per run with learning off; logs J/L at the current
        epoch, then advances the epoch counter (``log=False``: neither). ``callback`` as in
        :meth:`learn`."""
        stats = self._run(n_episodes, learning=False, callback=callback)
        if not log:
            return stats
        if self.writer is not None:
            self.writer.add_scalar("J/mean", stats.J.mean().item(), self.epoch)
            self.writer.add_scalar("L/mean", stats.L.mean().item(), self.epoch)
            if self.log_per_run:
                for r in range(self.runs):
                    self.writer.add_scalar(f"J/run_{r:03d}", stats.J[r].item(), self.epoch)
                    self.writer.add_scalar(f"L/run_{r:03d}", stats.L[r].item(), self.epoch)
            self.writer.flush()
        self.epoch += 1
        return stats

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    # ------------------------------------------------------------------ loop
    def _run(self, n_episodes: int, learning: bool, callback: Callback | None = None) -> EpisodeStats:
        env, graph, R = self.env, self.graph, self.runs
        graph.set_learning(learning)
        for block in graph.learning_blocks:
            block.reset_counters()
        td = env.reset()
        batch = td.batch_size
        dev = td.device
        ones = torch.ones(batch, dtype=torch.bool, device=dev)
        self.state = graph.new_state()
        frame = Frame.from_tensordict(td)
        graph.run_pass(frame, self.state, first=ones, last=~ones, live=ones)
        td.set(graph.action_key, frame[graph.action_key])
        per_run = (R, -1)
        E = batch.numel() // R
        element = torch.arange(E, device=dev)
        playing = (element < n_episodes).expand(R, E).clone()  # [R, E]: elements in an episode
        started = playing.sum(1)  # [R] episodes started so far (each is counted when it ends)
        counts = torch.zeros(R, dtype=torch.int64, device=dev)
        sum_j = torch.zeros(R, dtype=torch.float64, device=dev)
        sum_l = torch.zeros(R, dtype=torch.float64, device=dev)
        steps = torch.zeros(R, dtype=torch.int64, device=dev)
        busy = torch.zeros(R, dtype=torch.int64, device=dev)
        all_live_cycles = 0
        ret = torch.zeros(batch, dtype=torch.float64, device=dev)
        disc = torch.ones(batch, dtype=torch.float64, device=dev)
        length = torch.zeros(batch, dtype=torch.int64, device=dev)
        rounds = self.rounds and learning
        all_live = bool(playing.all())
        live = ones if all_live else playing.reshape(batch)
        while all_live or bool(playing.any()):
            if all_live:
                all_live_cycles += 1
            else:
                busy += playing.any(1)
            td, frame = self._cycle(td, live, all_live)
            self.total_cycles += 1
            if callback is not None:
                cycle_td = frame_to_tensordict(frame)
                cycle_td.set(LIVE, live)
                callback(cycle_td)
            done = frame[DONE].reshape(batch)
            ret = ret + disc * frame[REWARD_KEY].reshape(batch)
            disc = disc * self.gamma
            length = length + 1
            ended = (done & live).reshape(per_run)
            sum_j += torch.where(ended, ret.reshape(per_run), 0.0).sum(1)
            sum_l += torch.where(ended, length.reshape(per_run), 0).sum(1)
            counts += ended.sum(1)
            steps += live.reshape(per_run).sum(1)
            playing = playing & ~ended
            left = (n_episodes - started).unsqueeze(1)
            if rounds:
                # a run's next round starts when none of its elements is in an episode
                start = ~playing.any(1, keepdim=True) & (element < left)
            else:
                start = ended & (torch.cumsum(ended, 1) <= left)
            started += start.sum(1)
            playing = playing | start
            all_live = bool(playing.all())
            live = ones if all_live else playing.reshape(batch)
            reset = start.reshape(batch)
            fresh = done | reset
            ret = torch.where(fresh, 0.0, ret)
            disc = torch.where(fresh, 1.0, disc)
            length = torch.where(fresh, 0, length)
            if bool(reset.any()):
                td = self._reset_done(td, reset)
            if self.progress is not None and self.total_cycles % self.progress_every == 0:
                self.progress(int(counts.sum()), R * n_episodes)
        if self.progress is not None:
            self.progress(int(counts.sum()), R * n_episodes)
        self.total_steps += int(steps.sum())
        busy += all_live_cycles
        self.run_cycles = self.run_cycles + busy.cpu()
        n = counts.clamp(min=1).to(torch.float64)
        return EpisodeStats(J=sum_j / n, L=sum_l / n, episodes=counts, steps=steps, busy_cycles=busy)

    def _cycle(self, td: TensorDictBase, live: Tensor, all_live: bool) -> tuple[TensorDictBase, Frame]:
        """Step the env with the current action, then run the graph pass on what it returned."""
        nxt = self.env.step(td).get("next")
        frame = Frame.from_tensordict(nxt)
        done = frame[DONE].reshape(nxt.batch_size)
        self.graph.run_pass(frame, self.state, first=self._no, last=done, live=live,
                            any_first=False, all_live=all_live)
        nxt.set(self.graph.action_key, frame[self.graph.action_key])
        return nxt, frame

    def _reset_done(self, td: TensorDictBase, reset: Tensor) -> TensorDictBase:
        """Partial env reset of the ``reset`` elements, then the graph's reset pass on them."""
        td.set("_reset", reset.reshape(*td.batch_size, 1))
        td = self.env.reset(td)
        frame = Frame.from_tensordict(td)
        self.graph.run_pass(frame, self.state, first=reset, last=torch.zeros_like(reset), live=reset,
                            reset_only=True)
        td.set(self.graph.action_key, frame[self.graph.action_key])
        return td

    @property
    def _no(self) -> Tensor:
        no = getattr(self, "_no_cache", None)
        if no is None or no.shape != self.env.batch_size:
            no = torch.zeros(self.env.batch_size, dtype=torch.bool)
            self._no_cache = no
        return no


def frame_to_tensordict(frame: Frame) -> TensorDict:
    """A nested TensorDict view of a pass's data (for callbacks and recording)."""
    td = TensorDict({}, batch_size=frame.batch_size, device=frame.device)
    for key in sorted(frame, key=len):
        value = frame[key]
        if isinstance(value, dict):
            continue
        td.set(key, value)
    return td
