"""The masked engine: a whole control cycle as one sync-free function, compiled once.

:class:`MaskedRunner` runs the same control cycle as :class:`~hcgl_torch.runner.Runner`
(``docs/semantics.md``) with another execution model. The Runner is event driven: each
cycle asks the host 5-8 times which elements act, fit, end or reset, and runs only those
parts, as ~540 small eager ops. Here every event is a mask: one cycle (env step, graph
pass, episode bookkeeping, masked partial reset, reset pass) touches every element with
``torch.where`` / scatters into fixed-size buffers, has no host sync, and is traced by
``torch.compile`` into one call. The host reads one small flag tensor per cycle (all runs
done, a bad action, a full buffer, a run moved on to its next phase). The one branch left is data-dependent inside the
compiled code: the partial reset and the reset pass run only on cycles where some element
starts an episode (``torch.cond``; while episodes are long, most cycles have none).

What is the same as the Runner: the order within a cycle and within each learning block
(store, fit the due runs, start sub-episodes, act), the episode rules (elements take their
run's episodes in turn, lowest index first; every started episode is counted), the random
numbers (per-run counters advance iff the run draws), the results returned and logged. A
run's numbers agree with the Runner's to float rounding per cycle (compiled kernels and
zero-padded sums reduce in another order), so over a long run they drift apart the way two
machines' would; compare runs within one engine.

What it supports (refused with a clear error otherwise): envs with a pure step
(``BatchedEnv._pure_transition``: ShipSteering, Segway); function and dynamical blocks and
reward accumulators; learning blocks with GPOMDP, PGPE, RWR or REPS agents (episode- or step-count fit
triggers, frozen runs); :meth:`learn`, :meth:`evaluate` and :meth:`run_epochs` (runs at their
own pace: a run moves on to its next phase inside the cycle; without ``before_epoch``
hooks). A call with a per-cycle callback (e.g. recording trajectories) runs on the Runner's
event-driven path, with the same semantics. Learning rounds (``rounds=True``) follow the
Runner's rule: a learning run's next round starts when none of its elements is in an
episode. Not (yet): selectors, the other agents.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.blocks.base import GraphError
from hcgl_torch.blocks.learning import LearningBlock
from hcgl_torch.compiling import keep_freed_memory, maybe_compile
from hcgl_torch.graph import ControlGraph
from hcgl_torch.keys import Frame, key_str
from hcgl_torch.masked.agents import masked_agent
from hcgl_torch.masked.aot import AOTCycle, tensor_leaves
from hcgl_torch.masked.learning import MaskedLearning
from hcgl_torch.runner import EpisodeStats, Phase, Runner

#: a run's sums over its current phase, and their dtypes
SUMS = {"counts": torch.int64, "sum_j": torch.float64, "sum_l": torch.float64, "steps": torch.int64,
        "busy": torch.int64}


class MaskedRunner(Runner):
    """A :class:`~hcgl_torch.runner.Runner` whose learn / evaluate calls run masked.

    Parameters are the Runner's, plus:

    compile:
        ``"aot"``: compile the cycle ahead of time with AOTInductor (:mod:`hcgl_torch.masked.aot`;
        one package per variant, kept on disk, ~2 min to compile each; block, agent and env
        attributes other than the learning and frozen flags are fixed at a runner's first
        call); ``True`` / ``"dynamo"``: ``torch.compile`` (one graph per variant, guarded;
        slower per cycle); ``False``: the same masked cycle eagerly, which is slower than the
        Runner (it computes every element every cycle).
    slack:
        extra slots per run in the fit buffers beyond ``episodes_per_fit + E`` (a fit batch
        can end up to E sub-episodes past its trigger in one cycle).
    skip_idle_resets:
        run the partial reset and the reset pass only on cycles where some element starts an
        episode (``torch.cond`` when compiled: worth it where most cycles start none, e.g.
        Segway's 1500-step episodes), or on every cycle, masked (``False``: where most
        cycles start some, e.g. ship small's 250-500 elements with ~95-step episodes; then
        the ahead-of-time compiled cycle also computes its state into the input buffers,
        :attr:`AOTCycle.write_in_place <hcgl_torch.masked.aot.AOTCycle.write_in_place>`,
        which behind the cond would add a copy per entry). The same numbers either way.
    """

    #: the ahead-of-time compiled cycle computes its state into the input buffers
    #: (:attr:`AOTCycle.write_in_place <hcgl_torch.masked.aot.AOTCycle.write_in_place>`);
    #: ``None``: where the reset pass is not behind a cond (``skip_idle_resets=False``)
    write_in_place: bool | None = None

    def __init__(self, env, graph: ControlGraph, gamma: float | None = None, seed: int = 0,
                 log_dir=None, log_per_run: bool = False, rounds: bool = False,  # noqa: ANN001
                 compile: bool | str = "aot", slack: int = 0, skip_idle_resets: bool = True) -> None:
        self.check_supported(env, graph)
        super().__init__(env, graph, gamma, seed, log_dir, log_per_run, rounds)
        self.slack = int(slack)
        self.skip_idle_resets = bool(skip_idle_resets)
        self._multi_phase = False  # set per call: runs move on to later phases inside the cycle
        if compile not in (True, False, "dynamo", "aot"):
            raise ValueError(f"MaskedRunner: compile must be True, False, 'dynamo' or 'aot', got {compile!r}")
        self.compile = compile if isinstance(compile, str) else ("dynamo" if compile else False)
        if self.compile:
            keep_freed_memory()  # the compiled cycle's outputs are new tensors every cycle
        self._cycle_fn: Callable = maybe_compile(self._masked_cycle, bool(self.compile), reraise=(GraphError,))
        self._aot: AOTCycle | None = None
        self._call_variant: tuple = ()  # _variant() of the current call (fixed within a call)
        if self.compile == "aot":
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
        if not getattr(env, "has_pure_step", False):
            raise NotImplementedError(f"MaskedRunner: {type(env).__name__} has no pure step "
                                      "(BatchedEnv._pure_transition)")
        for b in graph.all_blocks:
            if not (b.sync_free or isinstance(b, LearningBlock)):
                raise NotImplementedError(f"MaskedRunner: block '{b.name}' ({type(b).__name__}) has no masked "
                                          "evaluation (function, dynamical, accumulator and learning blocks do)")
            if isinstance(b, LearningBlock):
                masked_agent(b.agent, 1, 1, 1)  # raises for agents without a masked version

    # ------------------------------------------------------------------ calls
    def run_epochs(self, epochs, episodes: int, eval_episodes: int, before_epoch=None,  # noqa: ANN001
                   callback=None) -> list[EpisodeStats]:  # noqa: ANN001
        """:meth:`Runner.run_epochs <hcgl_torch.runner.Runner.run_epochs>`, masked: a run moves
        on to its next phase inside the compiled cycle. Not with ``before_epoch`` (the hook
        would run after the run's first reset pass of the epoch, not before)."""
        if before_epoch is not None:
            raise NotImplementedError("MaskedRunner.run_epochs: before_epoch hooks are not supported "
                                      "(use Runner, or learn / evaluate per epoch)")
        return super().run_epochs(epochs, episodes, eval_episodes, None, callback)

    def _run_phases(self, phases: list[Phase], callback=None, on_start=None, on_end=None) -> list[EpisodeStats]:  # noqa: ANN001
        """:meth:`Runner._run_phases <hcgl_torch.runner.Runner._run_phases>`, masked. The
        cycle moves the runs whose phase ended on (their sums saved and zeroed, the next
        phase's episodes started, the fit counters and partial batches dropped, before the
        reset pass); on the host, after that cycle, their sums are filed, ``on_end`` called
        (it sees the blocks' counters and the agents' parameters, not their fit statistics:
        :meth:`~hcgl_torch.masked.learning.MaskedLearning.lend`) and their logged returns
        zeroed. ``on_start`` is only called for phase 0 (:meth:`run_epochs` refuses hooks)."""
        if callback is not None:  # a callback sees every cycle's data: the event-driven path has it
            return super()._run_phases(phases, callback, on_start, on_end)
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
        self._call_variant = self._variant()
        if self._aot is not None:
            in_place = self.write_in_place
            self._aot.write_in_place = not self.skip_idle_resets if in_place is None else bool(in_place)
        run["learning"] = torch.full(batch, phases[0].learning)
        run["next_learning"] = learning_of[phase + 1]
        S = {"graph": self.state, "env": env.pure_state(), "action": td.get(graph.action_key), "run": run}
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
            steps = min(b.horizon, int(getattr(self.env, "horizon", b.horizon)))
            trigger = b.episodes_per_fit if b.episodes_per_fit is not None else b.steps_per_fit
            m = MaskedLearning(b, masked_agent(b.agent, envs, steps, trigger + envs + self.slack))
            m.enter(self.state["blocks"][b.name])
            out.append(m)
        return out

    def _exit(self, S: dict, masked: list[MaskedLearning]) -> None:
        """Hand the state back to the blocks, agents and env (also after an error)."""
        for m in masked:
            m.exit(S["graph"]["blocks"][m.block.name])
        self.env.load_pure_state(S["env"])

    def _raise(self, S: dict, masked: list[MaskedLearning], bad_action: bool) -> None:
        graph = self.graph
        for m in masked:
            st = S["graph"]["blocks"][m.block.name]
            if bool(st["nan"]):
                raise GraphError(f"block '{m.block.name}' produced a NaN action for key '{key_str(m.block.out_key)}'")
            if bool(st["agent"]["overflow"]):
                raise RuntimeError(f"MaskedRunner: block '{m.block.name}': a fit batch outgrew its {m.agent.slots} "
                                   f"slots or a segment its {m.agent.steps} steps (raise slack=)")
        if bad_action:
            writer = graph._writer[graph.action_key].name
            raise GraphError(f"block '{writer}' wrote a non-finite (NaN/inf) action to '{key_str(graph.action_key)}'")

    # ------------------------------------------------------------------ the cycle
    def _masked_cycle(self, S: dict) -> Tensor:
        """One control cycle of every element (updates ``S`` in place): step the env with the
        current action, the graph pass, the episode bookkeeping, the partial reset of the
        elements that start an episode and the reset pass on them. Returns the flags
        ``[all runs done, non-finite action, agent problem]``."""
        env, graph, batch, R = self.env, self.graph, self._batch, self.runs
        run = S["run"]
        es, out = env.pure_step(S["env"], S["action"])
        frame = Frame(batch)
        for k, v in out.items():
            frame[(k,)] = v
        playing = run["playing"]
        live = playing.reshape(batch)
        done = out["done"].reshape(batch)
        no = torch.zeros(batch, dtype=torch.bool)
        graph._pass_body(frame, S["graph"], no, done, live, False, False, False, masked=True,
                         learning=run["learning"] if self._multi_phase else None)
        bad = ~torch.isfinite(frame[graph.action_key]).all() if graph.check_finite else no.any()
        # episode bookkeeping (the Runner's, as masks)
        ret = run["ret"] + run["disc"] * out["reward"].reshape(batch).to(torch.float64)
        length = run["length"] + 1
        run["busy"] = run["busy"] + playing.any(1)
        run["steps"] = run["steps"] + playing.sum(1)
        ended = done.reshape(R, -1) & playing
        run["sum_j"] = run["sum_j"] + torch.where(ended, ret.reshape(R, -1), 0.0).sum(1)
        run["sum_l"] = run["sum_l"] + torch.where(ended, length.reshape(R, -1), 0).sum(1)
        run["counts"] = run["counts"] + ended.sum(1)
        left = (run["target"] - run["started"]).unsqueeze(1)
        start = ended & (torch.cumsum(ended, 1) <= left)
        if self.rounds:  # a learning run's next round starts when none of its elements is in an episode
            idle = ~(playing & ~ended).any(1, keepdim=True)
            in_rounds = idle & (torch.arange(ended.shape[1]).unsqueeze(0) < left)
            start = torch.where(run["learning"].reshape(ended.shape), in_rounds, start)
        run["started"] = run["started"] + start.sum(1)
        playing = (playing & ~ended) | start
        over = ~playing.any(1) & ~run["finished"]  # runs whose phase just ended
        self._end_phase(run, over)
        if self._multi_phase:  # their next phase starts in this cycle's reset pass
            new = self._move_on(S, over)
            start, playing = start | new, playing | new
        run["playing"] = playing
        reset = start.reshape(batch)
        fresh = done | reset
        run["ret"] = ret.masked_fill(fresh, 0.0)
        run["disc"] = (run["disc"] * self.gamma).masked_fill(fresh, 1.0)
        run["length"] = length.masked_fill(fresh, 0)
        # the elements that start an episode: partial reset, then the reset pass on them; on
        # cycles where none does (most of them while episodes are long) both are skipped
        # the agents' fit buffers stay out: the reset pass neither reads nor writes them, and
        # both torch.cond branches would copy them every cycle
        graph_state, buffers = self._without_buffers(S["graph"])
        part = {"graph": graph_state, "env": es, "action": frame[graph.action_key]}
        if not self.skip_idle_resets:
            part = self._reset_part(part, reset, distinct=False)
        elif torch.compiler.is_compiling():
            # torch.export (the AOT path): dense operands and outputs, AOTInductor's cond mixed
            # up a permuted view's layout; dynamo refuses the operands that copy makes alias
            if torch.compiler.is_dynamo_compiling():
                part = torch.cond(reset.any(), self._reset_part, _copy_of, (part, reset))
            else:
                part = torch.cond(reset.any(), self._dense_reset_part, _copy_of, (_dense(part), reset))
        elif bool(reset.any()):  # eagerly, a host branch (torch.cond would compile itself)
            part = self._reset_part(part, reset, distinct=False)
        for name, (order, held) in buffers.items():  # in their places: the state's structure is fixed
            st = part["graph"]["blocks"][name]
            st["agent"] = {k: held[k] if k in held else st["agent"][k] for k in order}
        S.update(part)
        broken = no.any()
        for b in graph.learning_blocks:
            st = S["graph"]["blocks"][b.name]
            broken = broken | st["nan"] | st["agent"]["overflow"]
        return torch.stack([~playing.any(), bad, broken, over.any()])

    def _without_buffers(self, graph_state: dict) -> tuple[dict, dict[str, tuple[list, dict[str, Tensor]]]]:
        """``graph_state`` without the learning blocks' agent buffers
        (:meth:`~hcgl_torch.masked.agents.MaskedAgent.buffers`; new dicts on their path, the
        others shared) and, by block name, the agent state's key order and those buffers."""
        out = dict(graph_state)
        blocks = out["blocks"] = dict(out["blocks"])
        held: dict[str, tuple[list, dict[str, Tensor]]] = {}
        for b in self.graph.learning_blocks:
            st = blocks[b.name] = dict(blocks[b.name])
            agent = st["agent"] = dict(st["agent"])
            held[b.name] = (list(agent), {k: agent.pop(k) for k in b._masked.agent.buffers() if k in agent})
        return out, held

    @staticmethod
    def _end_phase(run: dict, over: Tensor) -> None:
        """The runs in ``over [R]`` finished their phase: save their sums (``done_*``), zero
        them, flag them (``moved``) and mark those without a next phase ``finished``."""
        for k in SUMS:
            run["done_" + k] = run[k]
            run[k] = run[k].masked_fill(over, 0)
        run["finished"] = run["finished"] | (over & (run["next_target"] == 0))
        run["moved"] = over

    def _move_on(self, S: dict, over: Tensor) -> Tensor:
        """The runs in ``over [R]`` that have a next phase start its episodes (the elements
        returned, ``[R, E]``) and drop their fit counters and partial batches (the Runner's
        ``_next_phase``)."""
        run = S["run"]
        nxt = run["next_target"]
        moving = over & (nxt > 0)
        new = moving.unsqueeze(1) & (torch.arange(run["playing"].shape[1]).unsqueeze(0) < nxt.unsqueeze(1))
        run["target"] = torch.where(moving, nxt, run["target"])
        run["started"] = torch.where(over, new.sum(1), run["started"])
        learning = run["learning"].reshape(new.shape)
        run["learning"] = torch.where(moving.unsqueeze(1), run["next_learning"].unsqueeze(1),
                                      learning).reshape(run["learning"].shape)
        for b in self.graph.learning_blocks:
            st = S["graph"]["blocks"][b.name]
            st["since_fit"] = st["since_fit"].masked_fill(moving, 0)
            b._masked.agent.clear(st["agent"], moving)
        return new

    def _reset_part(self, part: dict, reset: Tensor, distinct: bool = True, dense: bool = False) -> dict:
        """The partial reset of the ``reset`` elements and the reset pass on them, as a pure
        function of ``part`` (graph state, env state, action): a branch of ``torch.cond``,
        whose outputs must be new tensors, distinct from each other (``distinct``), and
        contiguous where the other branch's are (``dense``)."""
        inputs = [v for _, _, v in tensor_leaves(part)] if distinct else []
        part = _copy_of(part, None, clone=False)
        es, out0 = self.env.pure_reset(part["env"], reset)
        frame0 = Frame(self._batch)
        for k, v in out0.items():
            frame0[(k,)] = v
        no = torch.zeros_like(reset)
        self.graph._pass_body(frame0, part["graph"], reset, no, reset, True, False, True, masked=True)
        part["env"], part["action"] = es, frame0[self.graph.action_key]
        if distinct:
            seen = list(inputs)
            for d, k, v in tensor_leaves(part):
                if dense:
                    v = d[k] = v.contiguous()  # the other branch clones its dense operands
                if any(v is w for w in seen):
                    v = d[k] = v.clone()
                seen.append(v)
        return part

    def _dense_reset_part(self, part: dict, reset: Tensor) -> dict:
        """:meth:`_reset_part` with contiguous outputs: the torch.export path's branch."""
        return self._reset_part(part, reset, dense=True)


def _dense(d: dict) -> dict:
    """A nested dict of tensors with its non-contiguous tensors replaced by contiguous copies."""
    return {k: _dense(v) if isinstance(v, dict) else v.contiguous() for k, v in d.items()}


def _copy_of(d: dict, reset: Tensor | None = None, clone: bool = True) -> dict:
    """A copy of a nested dict of tensors: new dicts, and new tensors if ``clone`` (a branch of
    ``torch.cond`` may not return its inputs)."""
    return {k: _copy_of(v, None, clone) if isinstance(v, dict) else (v.clone() if clone else v)
            for k, v in d.items()}
