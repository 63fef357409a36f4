"""The runner: owns the control cycle over a batched TorchRL environment."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor

from hcgl_torch.engine.masked_path import MaskedEngine
from hcgl_torch.env_attrs import env_attribute
from hcgl_torch.episodes import SUMS, EpisodeStats, Phase, Plan, advance, call_stats, file_ended, start_runs
from hcgl_torch.graph import ControlGraph
from hcgl_torch.keys import LEARNING, LIVE, Frame
from hcgl_torch.run_logging import learn_snapshot, log_eval, log_fits, log_learn

DONE = ("done",)
#: the Runner's execution modes (``compile=``)
COMPILE_MODES = (None, "aot", "dynamo", "eager")
REWARD_KEY = ("reward",)


Callback = Callable[[TensorDictBase], None]
Progress = Callable[[int, int], None]
EpochHook = Callable[[int, ControlGraph, Tensor], None]


class Runner(MaskedEngine):
    """Drives ``graph`` on ``env`` with batch ``[R, E]`` (or ``[E]``/``[]``: R = 1).

    Each :meth:`learn` / :meth:`evaluate` call resets every environment, drops partial fit
    batches, and runs until every run has finished ``n_episodes`` episodes. A run's elements
    start its episodes in turn: first elements ``0 .. min(n, E) - 1``, then each element
    that finishes an episode takes the run's next one while any is left (lowest index first
    when several finish together). Every started episode is counted when it ends, so which
    episodes are counted does not depend on their lengths (taking the first n to *finish*
    would over-count short ones, e.g. failures), and a long episode does not hold back the
    rest of its element's share. An element with nothing left idles: it is not reset, its
    graph is frozen, nothing more of it is counted. :meth:`run_epochs` instead lets every
    run go through several epochs (learn, evaluate, learn, ...) on its own.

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

    compile:
        ``None`` (default): the event-driven cycle above, eager. ``"aot"`` / ``"dynamo"``:
        the whole cycle as one masked, sync-free function compiled ahead of time
        (AOTInductor) or with ``torch.compile``; ``"eager"``: that masked cycle uncompiled
        (debugging). The same semantics and random numbers, results to float rounding; see
        :class:`~hcgl_torch.engine.masked_path.MaskedEngine` for what it runs (and refuses, with a
        clear error, at construction) and for ``slack`` and ``skip_idle_resets``, its options.

    Attributes
    ----------
    progress:
        optional ``progress(episodes_ended, episodes_total)``, summed over runs, called every
        ``progress_every`` cycles of a learn/evaluate call and at its end (one host sync each).
    """

    progress: Progress | None = None
    progress_every: int = 200

    def __init__(self, env, graph: ControlGraph, gamma: float | None = None, seed: int = 0,
                 log_dir: str | Path | None = None, log_per_run: bool = False, rounds: bool = False, *,
                 compile: str | None = None, slack: int = 0, skip_idle_resets: bool = True) -> None:
        if compile not in COMPILE_MODES:
            raise ValueError(f"Runner: compile must be one of {COMPILE_MODES}, got {compile!r}")
        if compile is not None:
            self.check_supported(env, graph)
        self.compile = compile
        self.env, self.graph = env, graph
        self.rounds = bool(rounds)
        # the toolkit's batched envs step and partially reset without TorchRL's generic
        # per-call processing (same outputs, ~0.2-0.8 ms less per call at B = 1000); any
        # other env, or one inside a TransformedEnv, goes through env.step / env.reset
        self.fast_env = callable(getattr(type(env), "fast_step", None)) and \
            callable(getattr(type(env), "fast_reset", None))
        bs = env.batch_size
        self.runs = bs[0] if len(bs) >= 2 else 1
        # read statically: TorchRL's batched envs answer a missing attribute with a RecursionError
        self.gamma = float(gamma if gamma is not None else env_attribute(env, "gamma", 1.0))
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
        if compile is not None:
            self._init_masked(compile, slack, skip_idle_resets)

    # ------------------------------------------------------------------ public
    def learn(self, n_episodes: int, callback: Callback | None = None) -> EpisodeStats:
        """Run ``n_episodes`` episodes per run with learning on.

        ``callback(td)`` is called after every control cycle with the cycle tensordict
        (observation, reward, done flags and every block output, before the partial reset),
        ``td["hcgl", "live"]``: the elements that were in an episode this cycle (an idle
        element's flags are stale, e.g. ``done`` stays True), and ``td["hcgl", "learning"]``:
        the elements whose run is learning.
        """
        stats = self._run_phases([Phase(True, n_episodes)], callback)[0]
        if self.writer is not None:
            log_learn(self.writer, self.epoch, stats.J, stats.L, learn_snapshot(self.graph))
            log_fits(self.writer, self.epoch, self.graph)
        return stats

    def evaluate(self, n_episodes: int, callback: Callback | None = None, log: bool = True) -> EpisodeStats:
        """Run ``n_episodes`` episodes per run with learning off; logs J/L at the current
        epoch, then advances the epoch counter (``log=False``: neither). ``callback`` as in
        :meth:`learn`."""
        stats = self._run_phases([Phase(False, n_episodes)], callback)[0]
        if log:
            self._log_eval(stats)
        return stats

    def run_epochs(self, epochs: Sequence[int], episodes: int, eval_episodes: int,
                   before_epoch: EpochHook | None = None, callback: Callback | None = None) -> list[EpisodeStats]:
        """Each epoch of ``epochs`` in order, *every run on its own*: epoch 0 evaluates,
        a later epoch learns ``episodes`` then evaluates ``eval_episodes`` episodes. A run
        goes on to its next phase on the cycle after its last episode of the current one
        ended, without waiting for the other runs; each run's numbers are those of
        :meth:`learn` / :meth:`evaluate` called in turn (the runs are independent), in fewer
        cycles. Logs like those calls and returns the evaluations' stats, one per epoch.

        ``before_epoch(epoch, graph, runs)`` is called before the runs in the bool ``[R]``
        mask ``runs`` start learning epoch ``epoch`` (per-run schedules, freezing);
        ``callback`` as in :meth:`learn`, every cycle (``td["hcgl", "learning"]`` tells the
        learning elements). Agents must act stochastically in evaluation (the
        ``deterministic`` flag is shared by all runs).
        """
        if self.compile is not None and before_epoch is not None:
            raise NotImplementedError("Runner.run_epochs: before_epoch hooks need compile=None (on the compiled "
                                      "path a run's hook would come after its first reset pass of the epoch)")
        phases, tags = [], []
        for e in epochs:
            if e > 0:
                phases.append(Phase(True, episodes))
                tags.append(e)
            phases.append(Phase(False, eval_episodes))
            tags.append(None)
        snapshots: dict[int, dict] = {}

        def on_start(p: int, runs: Tensor) -> None:
            if tags[p] is not None and before_epoch is not None:
                before_epoch(tags[p], self.graph, runs)

        def on_end(p: int, runs: Tensor) -> None:
            if tags[p] is not None and self.writer is not None:  # what learn() logs, taken per run
                snapshots[p] = learn_snapshot(self.graph, runs, snapshots.get(p))

        stats = self._run_phases(phases, callback, on_start, on_end)
        evals = []
        for p, st in enumerate(stats):
            if tags[p] is not None:
                if self.writer is not None:
                    log_learn(self.writer, self.epoch, st.J, st.L, snapshots[p])
                    log_fits(self.writer, self.epoch, self.graph)  # the first learning epoch gets the fits of all
            else:
                self._log_eval(st)
                evals.append(st)
        return evals

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    # ------------------------------------------------------------------ logging
    def _log_eval(self, stats: EpisodeStats) -> None:
        """Log an evaluation's J/L at the current epoch, then advance the epoch counter."""
        if self.writer is not None:
            log_eval(self.writer, self.epoch, stats.J, stats.L, self.log_per_run)
        self.epoch += 1

    # ------------------------------------------------------------------ loop
    def _run_phases(self, phases: list[Phase], callback: Callback | None = None, on_start=None,  # noqa: ANN001
                    on_end=None) -> list[EpisodeStats]:  # noqa: ANN001
        if self.compile is not None:
            return self._masked_run_phases(phases, callback, on_start, on_end)
        return self._event_run_phases(phases, callback, on_start, on_end)

    def _event_run_phases(self, phases: list[Phase], callback: Callback | None = None,
                          on_start: Callable[[int, Tensor], None] | None = None,
                          on_end: Callable[[int, Tensor], None] | None = None) -> list[EpisodeStats]:
        """Every run goes through ``phases`` in order, each at its own pace (see
        :meth:`run_epochs`); returns each phase's per-run stats. All runs start phase 0
        together (full reset); a run whose phase ended is reset (all its elements), its
        partial fit batches dropped, and starts the next phase in the same cycle.
        ``on_start(p, runs)`` is called before the runs in ``runs`` start phase ``p``,
        ``on_end(p, runs)`` right after their phase ``p`` ended. The bookkeeping is
        :func:`~hcgl_torch.episodes.advance` with its host branches."""
        plan, td, run, phase, out = self._start_call(phases, on_start)
        batch = td.batch_size
        ones = torch.ones(batch, dtype=torch.bool, device=td.device)
        no = ~ones
        all_live = bool(run["playing"].all())
        live = ones if all_live else run["playing"].reshape(batch)

        def drop(runs: Tensor) -> None:
            self._drop(self.state["blocks"], runs)

        while True:
            td, frame = self._cycle(td, live, all_live, no)
            self.total_cycles += 1
            if callback is not None:
                cycle_td = frame.to_tensordict()
                cycle_td.set(LIVE, live)
                cycle_td.set(LEARNING, run["learning"])
                callback(cycle_td)
            start = advance(run, frame[DONE].reshape(batch), frame[REWARD_KEY].reshape(batch), gamma=self.gamma,
                            rounds=self.rounds, learning=self.graph.learning, drop=drop, all_live=all_live,
                            host=True)
            if start is not None:
                if bool(run["moved"].any()):
                    phase = self._moved_on(run, phase, out, plan, on_start, on_end, self.state["blocks"])
                    if bool(run["finished"].all()):
                        break
                    self._set_phase_learning(run)
                all_live = bool(run["playing"].all())
                live = ones if all_live else run["playing"].reshape(batch)
                reset = start.reshape(batch)
                if bool(reset.any()):
                    td = self._reset_done(td, reset)
            self._report(run, out, False)
        return self._end_call(out)

    # ------------------------------------------------------------------ what both paths share
    def _start_call(self, phases: list[Phase], on_start) -> tuple:  # noqa: ANN001
        """The start of a call on both paths: ``on_start`` of phase 0, :meth:`_begin_call`. Returns
        the phases' :class:`~hcgl_torch.episodes.Plan`, the reset tensordict, the bookkeeping state
        (:func:`~hcgl_torch.episodes.start_runs`), each run's phase (all 0) and the call's per-phase
        sums (``[P, R]`` by :data:`~hcgl_torch.episodes.SUMS` key, on the host)."""
        plan = Plan.of(phases)
        if on_start is not None:
            on_start(0, torch.ones(self.runs, dtype=torch.bool))
        td = self._begin_call(phases[0].learning)
        self._total_episodes = self.runs * sum(ph.episodes for ph in phases)
        run = start_runs(plan, self.runs, td.batch_size, td.device)
        return (plan, td, run, torch.zeros(self.runs, dtype=torch.int64),
                {k: torch.zeros(len(phases), self.runs, dtype=dt) for k, dt in SUMS.items()})

    def _moved_on(self, run: dict, phase: Tensor, out: dict, plan: Plan, on_start, on_end,  # noqa: ANN001
                  states: dict, lend: bool = False) -> Tensor:
        """The host's part of a cycle in which some runs' phase ended (``run["moved"]``; the
        cycle's :func:`~hcgl_torch.episodes.advance` did the rest): file their sums, call
        ``on_end`` (with ``lend``, on the masked path, the blocks lent their counters and
        parameters: :meth:`~hcgl_torch.engine.masked_path.MaskedEngine._lend`) and
        ``on_start``, restart their logged returns and set their next phase's episodes and
        learning flag. ``states``: the blocks' graph states. Returns each run's phase."""
        moved, phase = file_ended(run, out, phase)
        if on_end is not None:
            if lend:
                self._lend(states)
            try:
                for p in (phase - 1)[moved].unique().tolist():
                    on_end(p, moved & (phase - 1 == p))
            finally:
                if lend:
                    self._take_back(states)
        moving = moved & (phase < len(out["counts"]))
        for p in phase[moving].unique().tolist():
            if on_start is not None:
                on_start(p, moving & (phase == p))
        device = run["moved"].device
        for b in self.graph.learning_blocks:
            b.drop_returns(states.get(b.name), moving.to(device))
        nxt = phase + 1  # past the last phase: the plan's "none" entries
        moving = moving.to(device)
        run["next_target"] = torch.where(moving, plan.episodes[nxt].to(device), run["next_target"])
        run["next_learning"] = torch.where(moving, plan.learning[nxt].to(device), run["next_learning"])
        return phase

    def _drop(self, states: dict, runs: Tensor) -> None:
        """The runs in ``runs [R]`` moved on to their next phase: their learning blocks drop
        their partial fit batches (before the reset pass). ``states``: the blocks' graph states."""
        for b in self.graph.learning_blocks:
            b.drop_batches(states.get(b.name), runs)

    def _set_phase_learning(self, run: dict) -> None:
        """The graph's learning flag after runs moved on: a bool where every run still going
        learns (or none does), else the per-element mask."""
        flags = run["learning"].reshape(self.runs, -1)[:, 0]
        going = flags[~run["finished"]]
        uniform = bool((going == going[0]).all())
        self.graph.set_learning(bool(going[0]) if uniform else run["learning"])

    def _report(self, run: dict, out: dict, last: bool) -> None:
        """Call :attr:`progress` (every ``progress_every`` cycles, and at the call's end)."""
        if self.progress is not None and (last or self.total_cycles % self.progress_every == 0):
            total = self._total_episodes
            self.progress(total if last else int(out["counts"].sum()) + int(run["counts"].sum()), total)

    def _end_call(self, out: dict) -> list[EpisodeStats]:
        """The call's stats; the runner's step and cycle counters advance."""
        self._report({}, out, True)
        self.total_steps += int(out["steps"].sum())
        self.run_cycles = self.run_cycles + out["busy"].sum(0)
        return call_stats(out)

    def _begin_call(self, learning: bool) -> TensorDictBase:
        """The start of a learn/evaluate call: set the learning flag, drop partial fit batches,
        reset every env and run the episode-start pass, which creates the graph state. Returns
        the reset tensordict with the first action set."""
        graph = self.graph
        graph.set_learning(learning)
        for block in graph.learning_blocks:
            block.reset_counters()
        td = self.env.reset()
        ones = torch.ones(td.batch_size, dtype=torch.bool, device=td.device)
        self.state = graph.new_state()
        frame = Frame.from_tensordict(td)
        graph.run_pass(frame, self.state, first=ones, last=~ones, live=ones)
        td.set(graph.action_key, frame[graph.action_key])
        return td

    def _cycle(self, td: TensorDictBase, live: Tensor, all_live: bool, no: Tensor) -> tuple[TensorDictBase, Frame]:
        """Step the env with the current action, then run the graph pass on what it returned
        (``no``: an all-False batch mask, the pass's ``first``, made once by the caller)."""
        nxt = self.env.fast_step(td) if self.fast_env else self.env.step(td).get("next")
        frame = Frame.from_tensordict(nxt)
        done = frame[DONE].reshape(nxt.batch_size)
        self.graph.run_pass(frame, self.state, first=no, last=done, live=live,
                            any_first=False, all_live=all_live)
        nxt.set(self.graph.action_key, frame[self.graph.action_key])
        return nxt, frame

    def _reset_done(self, td: TensorDictBase, reset: Tensor) -> TensorDictBase:
        """Partial env reset of the ``reset`` elements, then the graph's reset pass on them."""
        if self.fast_env:
            td = self.env.fast_reset(reset)
        else:
            td.set("_reset", reset.reshape(*td.batch_size, 1))
            td = self.env.reset(td)
        frame = Frame.from_tensordict(td)
        self.graph.run_pass(frame, self.state, first=reset, last=torch.zeros_like(reset), live=reset,
                            reset_only=True)
        td.set(self.graph.action_key, frame[self.graph.action_key])
        return td
