"""The masked engine: a whole control cycle as one sync-free function, compiled once.

:class:`~hcgl_torch.runner.Runner` with ``compile`` set (:class:`MaskedEngine`, its compiled
path) runs the same control cycle as with ``compile=None`` (``docs/semantics.md``) with another
execution model. ``compile=None`` is event driven: each
cycle asks the host 5-8 times which elements act, fit, end or reset, and runs only those
parts, as ~540 small eager ops. Here every event is a mask: one cycle (env step, graph
pass, episode bookkeeping, masked partial reset, reset pass) touches every element with
``torch.where`` / scatters into fixed-size buffers and has no host sync, so it compiles
into one call (ahead of time with AOTInductor, :mod:`hcgl_torch.engine.aot`, or with
``torch.compile``). The host reads one small flag tensor per cycle (all runs done, a bad
action, a full buffer, a run moved on to its next phase). The branches left are
data-dependent inside the compiled code (:func:`~hcgl_torch.engine.agents.run_if`): fits and
draws run only where some run or element needs them, and with ``skip_idle_resets`` the
partial reset and the reset pass only on cycles where some element starts an episode.
``docs/engine.md`` is the design document.

What is the same as the Runner: the order within a cycle and within each learning block
(store, fit the due runs, start sub-episodes, act), the episode rules (elements take their
run's episodes in turn, lowest index first; every started episode is counted), the random
numbers (per-run counters advance iff the run draws), the results returned and logged. A
run's numbers agree with the Runner's to float rounding per cycle (compiled kernels and
zero-padded sums reduce in another order), so over a long run they drift apart the way two
machines' would; compare runs within one engine.

What it supports (refused with a clear error otherwise): envs with a pure step
(``BatchedEnv._pure_transition``: ShipSteering, Segway); function and dynamical blocks and
reward accumulators; learning blocks whose agent is in the one agent form
(:class:`~hcgl_torch.agents.state.StateAgent`: PGPE, RWR, REPS) or GPOMDP (episode- or step-count fit
triggers, frozen runs); :meth:`learn`, :meth:`evaluate` and :meth:`run_epochs` (runs at their
own pace: a run moves on to its next phase inside the cycle; without ``before_epoch``
hooks). A call with a per-cycle callback (e.g. recording trajectories) runs on the Runner's
event-driven path, with the same semantics, unless the callback has a masked form
(``masked_state`` and ``masked_step``: :meth:`MaskedEngine._masked_run_phases`), which runs
inside the cycle. Learning rounds (``rounds=True``) follow the Runner's rule: a learning
run's next round starts when none of its elements is in an episode. Not (yet): selectors,
the other agents.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.state import StateAgent
from hcgl_torch.blocks.base import GraphError
from hcgl_torch.blocks.learning import LearningBlock
from hcgl_torch.blocks.selector import Selector
from hcgl_torch.compiling import keep_freed_memory, maybe_compile
from hcgl_torch.engine.agents import masked_agent
from hcgl_torch.engine.aot import AOTCycle
from hcgl_torch.engine.cycle import SUMS, MaskedCycle
from hcgl_torch.engine.learning import MaskedLearning
from hcgl_torch.env_attrs import env_attribute
from hcgl_torch.episodes import EpisodeStats, Phase
from hcgl_torch.graph import ControlGraph
from hcgl_torch.keys import key_str


class MaskedEngine(MaskedCycle):
    """The compiled path of :class:`~hcgl_torch.runner.Runner` (``compile`` set): its learn /
    evaluate / run_epochs calls run the masked cycle. A base class of the Runner, so that
    both paths share one object's graph, env, counters and logging.

    The Runner's options of this path (keyword-only):

    compile:
        ``"aot"``: compile the cycle ahead of time with AOTInductor (:mod:`hcgl_torch.engine.aot`;
        one package per variant, kept on disk, ~1-2 min to compile each; block, agent and env
        attributes other than the learning and frozen flags are fixed at a runner's first
        call); ``"dynamo"``: ``torch.compile`` (one graph per variant, guarded; slower per
        cycle); ``"eager"``: the same masked cycle uncompiled (debugging and tests), which is
        slower than ``compile=None`` (it computes every element every cycle).
    slack:
        extra slots per run in the fit buffers beyond ``episodes_per_fit + E`` (a fit batch
        can end up to E sub-episodes past its trigger in one cycle).
    skip_idle_resets:
        run the partial reset and the reset pass only on cycles where some element starts an
        episode (``torch.cond`` when compiled: worth it where most cycles start none, e.g.
        Segway's 1500-step episodes), or on every cycle, masked (``False``: where most
        cycles start some, e.g. ship small's 250-500 elements with ~95-step episodes; then
        the ahead-of-time compiled cycle also computes its state into the input buffers,
        :attr:`AOTCycle.write_in_place <hcgl_torch.engine.aot.AOTCycle.write_in_place>`,
        which behind the cond would add a copy per entry). The same numbers either way.
    """

    #: the ahead-of-time compiled cycle computes its state into the input buffers
    #: (:attr:`AOTCycle.write_in_place <hcgl_torch.engine.aot.AOTCycle.write_in_place>`);
    #: ``None``: where the reset pass is not behind a cond (``skip_idle_resets=False``)
    write_in_place: bool | None = None

    def _init_masked(self, compile: str, slack: int, skip_idle_resets: bool) -> None:
        """Set up the compiled path (called by the Runner's ``__init__``)."""
        host = [b.name for b in self.graph.learning_blocks if not isinstance(b.agent, StateAgent)]
        if host and compile == "aot":
            raise NotImplementedError(f"Runner(compile='aot'): block(s) {', '.join(map(repr, host))} run their agent "
                                      "on the host (not a hcgl_torch.agents.state.StateAgent) and ahead-of-time "
                                      "export takes the cycle as one graph; use compile='dynamo' (compiled around "
                                      "them) or compile=None")
        self.slack = int(slack)
        # a host call may not sit in a torch.cond branch: with host blocks the reset pass runs masked
        self.skip_idle_resets = bool(skip_idle_resets) and not (host and compile == "dynamo")
        self._multi_phase = False  # set per call: runs move on to later phases inside the cycle
        if compile != "eager":
            keep_freed_memory()  # the compiled cycle's outputs are new tensors every cycle
        self._cycle_fn: Callable = maybe_compile(self._masked_cycle, compile != "eager", reraise=(GraphError,),
                                                 fullgraph=not host)
        self._aot: AOTCycle | None = None
        self._call_variant: tuple = ()  # _variant() of the current call (fixed within a call)
        if compile == "aot":
            aot = self._aot = AOTCycle(self._masked_cycle, reraise=(GraphError,), fallback=self._cycle_fn)
            self._cycle_fn = lambda S: aot(S, self._call_variant)

    def _variant(self) -> tuple:
        """The Python-level facts an engine call can change and the cycle is specialised on
        (the ahead-of-time compiled cycle's key)."""
        key: list = [self._multi_phase, self.skip_idle_resets, self.rounds, self.gamma, self.graph.check_finite,
                     self.graph.learning if isinstance(self.graph.learning, bool) else "mask"]
        for b in self.graph.learning_blocks:
            frozen = tuple(b.frozen.tolist()) if isinstance(b.frozen, Tensor) else bool(b.frozen)
            key.append((b.name, frozen, b.check_nan, bool(b.agent.deterministic), b.episodes_per_fit,
                        b.steps_per_fit))
        return tuple(key)

    @staticmethod
    def check_supported(env, graph: ControlGraph) -> None:  # noqa: ANN001
        """Raise ``NotImplementedError`` naming the env, block or agent the engine cannot run."""
        if not env_attribute(env, "has_pure_step", False):
            raise NotImplementedError(f"Runner(compile=...): {type(env).__name__} has no pure step "
                                      "(BatchedEnv._pure_transition)")
        for b in graph.all_blocks:
            if not (b.sync_free or isinstance(b, (LearningBlock, Selector))):
                raise NotImplementedError(f"Runner(compile=...): block '{b.name}' ({type(b).__name__}) has no masked "
                                          "evaluation (function, dynamical, accumulator, selector and learning "
                                          "blocks do)")
            if isinstance(b, LearningBlock):
                try:
                    masked_agent(b.agent, 1, 1, 1)
                except NotImplementedError as e:
                    raise NotImplementedError(f"Runner(compile=...): block '{b.name}': {e}") from None

    # ------------------------------------------------------------------ calls
    def _masked_run_phases(self, phases: list[Phase], callback=None, on_start=None, on_end=None) -> list[EpisodeStats]:  # noqa: ANN001
        """:meth:`Runner._run_phases <hcgl_torch.runner.Runner._run_phases>`, masked. The
        cycle moves the runs whose phase ended on (their sums saved and zeroed, the next
        phase's episodes started, the fit counters and partial batches dropped, before the
        reset pass); on the host, after that cycle, their sums are filed, ``on_end`` called
        (it sees the blocks' counters and the agents' parameters, not their fit statistics:
        :meth:`~hcgl_torch.engine.learning.MaskedLearning.lend`) and their logged returns
        zeroed. ``on_start`` is only called for phase 0 (the Runner refuses ``before_epoch``
        hooks on this path).

        A ``callback`` with a masked form runs inside the cycle: ``callback.masked_state()``
        (a dict of tensors, taken at the call's start) and ``callback.masked_step(hook, run,
        blocks)``, a traced function called every cycle after the episode bookkeeping and
        before the reset pass, where the Runner calls ``callback(td)``: ``hook`` is that dict,
        ``run`` the engine's per-run entries (``counts``: the episodes ended in the current
        phase, ``learning``), ``blocks`` the blocks' states (an agent's under ``"agent"``),
        whose entries it may rebind. Any other callback runs the call on the Runner's path."""
        hook = getattr(callback, "masked_step", None)
        if callback is not None and hook is None:  # it sees every cycle's data: the event-driven path has it
            return self._event_run_phases(phases, callback, on_start, on_end)
        if any(ph.episodes < 1 for ph in phases):
            raise ValueError(f"every learn/evaluate call needs n_episodes >= 1, got {[ph.episodes for ph in phases]}")
        env, graph, R, P = self.env, self.graph, self.runs, len(phases)
        if on_start is not None:
            on_start(0, torch.ones(R, dtype=torch.bool))
        td = self._begin_call(phases[0].learning)  # the first pass creates the state (eagerly)
        batch = td.batch_size
        E = batch.numel() // R
        masked = self._enter(E)
        self._batch = batch
        n_of = torch.tensor([ph.episodes for ph in phases] + [0, 0])  # [P + 2]: 0 = no next phase
        learning_of = torch.tensor([ph.learning for ph in phases] + [False, False])
        phase = torch.zeros(R, dtype=torch.int64)  # host side: each run's current phase
        target = torch.full((R,), phases[0].episodes, dtype=torch.int64)
        playing = torch.arange(E).unsqueeze(0) < target.unsqueeze(1)
        f64, i64 = torch.float64, torch.int64
        run = {"playing": playing, "started": playing.sum(1), "target": target,
               "next_target": n_of[phase + 1], "finished": torch.zeros(R, dtype=torch.bool),
               "moved": torch.zeros(R, dtype=torch.bool),
               "ret": torch.zeros(batch, dtype=f64), "disc": torch.ones(batch, dtype=f64),
               "length": torch.zeros(batch, dtype=i64)}
        for k, dt in SUMS.items():  # distinct tensors: the compiled cycle is specialised on aliasing
            run[k], run["done_" + k] = torch.zeros(R, dtype=dt), torch.zeros(R, dtype=dt)
        # several phases: runs move on inside the cycle and learning is a per-element mask;
        # one phase: neither, and the graph's flag, so that its compiled cycle leaves out the
        # stores and fits it skips. The keys are there either way: the compiled cycles' guards
        # read them.
        self._multi_phase = P > 1
        self._hook = hook
        self._call_variant = (*self._variant(), type(callback).__qualname__ if hook else None)
        if self._aot is not None:
            in_place = self.write_in_place
            self._aot.write_in_place = not self.skip_idle_resets if in_place is None else bool(in_place)
        run["learning"] = torch.full(batch, phases[0].learning)
        run["next_learning"] = learning_of[phase + 1]
        S = {"graph": self.state, "env": env.pure_state(), "action": td.get(graph.action_key), "run": run}
        if hook is not None:
            S["hook"] = callback.masked_state()
        out = {k: torch.zeros(P, R, dtype=dt) for k, dt in SUMS.items()}
        ended_before, total = 0, R * sum(ph.episodes for ph in phases)
        try:
            while True:
                flags = self._cycle_fn(S)
                self.total_cycles += 1
                over, bad, broken, moved = flags.tolist()
                if bad or broken:
                    self._raise(S, masked, bad)
                if moved:
                    phase, ended_before = self._moved_on(S, masked, phase, out, n_of, learning_of, on_end,
                                                         ended_before)
                if self.progress is not None and self.total_cycles % self.progress_every == 0:
                    self.progress(ended_before + int(S["run"]["counts"].sum()), total)
                if over:
                    break
        finally:
            self.state = S["graph"]  # the cycles rebind it
            self._exit(S, masked)
        if self.progress is not None:
            self.progress(total, total)
        self.total_steps += int(out["steps"].sum())
        self.run_cycles = self.run_cycles + out["busy"].sum(0)
        n = out["counts"].clamp(min=1).to(f64)
        return [EpisodeStats(J=out["sum_j"][p] / n[p], L=out["sum_l"][p] / n[p], episodes=out["counts"][p],
                             steps=out["steps"][p], busy_cycles=out["busy"][p]) for p in range(P)]

    def _moved_on(self, S: dict, masked: list[MaskedLearning], phase: Tensor, out: dict, n_of: Tensor,
                  learning_of: Tensor, on_end, ended_before: int) -> tuple[Tensor, int]:  # noqa: ANN001
        """The host's part of the runs that moved on to their next phase in the last cycle
        (``S["run"]["moved"]``): file their sums, call ``on_end`` (with the blocks' counters
        and the agents' parameters lent to them), zero their logged returns,
        set their next phase's episodes and learning flag. Returns the phases and the episodes
        of the finished phases."""
        run = S["run"]
        moved = run["moved"].clone()
        rows = moved.nonzero().squeeze(1)
        done = phase[rows]
        for k in SUMS:
            out[k][done, rows] = run["done_" + k][rows].to(out[k].dtype)
        ended_before += int(run["done_counts"][rows].sum())
        if on_end is not None:  # the blocks' counters and the agents' parameters are theirs meanwhile
            for m in masked:
                m.lend(S["graph"]["blocks"][m.block.name])
            try:
                for p in done.unique().tolist():
                    on_end(p, moved & (phase == p))
            finally:
                for m in masked:
                    m.take_back(S["graph"]["blocks"][m.block.name])
        phase = phase + moved.to(torch.int64)
        moving = moved & (phase < len(out["counts"]))
        for m in masked:  # the rest of LearningBlock.reset_counters (the cycle did the fit counters)
            st = S["graph"]["blocks"][m.block.name]
            st["returns_sum"] = st["returns_sum"].masked_fill(moving, 0)
            st["returns_count"] = st["returns_count"].masked_fill(moving, 0)
        run["next_target"] = torch.where(moving, n_of[phase + 1], run["next_target"])
        run["next_learning"] = torch.where(moving, learning_of[phase + 1], run["next_learning"])
        return phase, ended_before

    def _enter(self, envs: int) -> list[MaskedLearning]:
        """Move every learning block's statistics into the graph state (fixed-size buffers)."""
        out = []
        for b in self.graph.learning_blocks:
            steps = min(b.horizon, int(env_attribute(self.env, "horizon", b.horizon)))
            trigger = b.episodes_per_fit if b.episodes_per_fit is not None else b.steps_per_fit
            m = MaskedLearning(b, masked_agent(b.agent, envs, steps, trigger + envs + self.slack))
            m.enter(self.state["blocks"][b.name])
            out.append(m)
        for s in self._selectors():
            self.state["blocks"][s.name]["bad_index"] = torch.zeros((), dtype=torch.bool)
        return out

    def _selectors(self) -> list[Selector]:
        return [b for b in self.graph.all_blocks if isinstance(b, Selector)]

    def _exit(self, S: dict, masked: list[MaskedLearning]) -> None:
        """Hand the state back to the blocks, agents and env (also after an error)."""
        for m in masked:
            m.exit(S["graph"]["blocks"][m.block.name])
        for s in self._selectors():
            S["graph"]["blocks"][s.name].pop("bad_index", None)
        self.env.load_pure_state(S["env"])

    def _raise(self, S: dict, masked: list[MaskedLearning], bad_action: bool) -> None:
        graph = self.graph
        for m in masked:
            st = S["graph"]["blocks"][m.block.name]
            if bool(st["nan"]):
                raise GraphError(f"block '{m.block.name}' produced a NaN action for key '{key_str(m.block.out_key)}'")
            if bool(st["agent"]["overflow"]):
                raise RuntimeError(f"Runner(compile=...): block '{m.block.name}': a fit batch outgrew its "
                                   f"{m.agent.slots} slots or a segment its {m.agent.steps} steps (raise slack=)")
        for s in self._selectors():
            if bool(S["graph"]["blocks"][s.name]["bad_index"]):
                raise GraphError(f"selector '{s.name}': index key '{key_str(s.index_key)}' has a value outside "
                                 f"[0, {len(s.chains)})")
        if bad_action:
            writer = graph._writer[graph.action_key].name
            raise GraphError(f"block '{writer}' wrote a non-finite (NaN/inf) action to '{key_str(graph.action_key)}'")
