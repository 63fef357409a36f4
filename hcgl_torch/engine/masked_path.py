"""The masked path of the :class:`~hcgl_torch.runner.Runner` (``compile`` set): a whole control
cycle as one sync-free function, compiled once.

``compile=None`` is event driven: each cycle asks the host which elements act, fit, end or
reset and runs only those parts. Here every event is a mask: one cycle (env step, graph pass,
the episode bookkeeping of :func:`~hcgl_torch.episodes.advance`, partial reset, reset pass;
:mod:`hcgl_torch.engine.cycle`) touches every element and has no host sync, so it compiles
into one call (ahead of time with AOTInductor, :mod:`hcgl_torch.engine.aot`, or with
``torch.compile``). The host reads one small flag tensor per cycle (all runs done, a bad
action, an agent's problem, a run's phase ended). The same blocks, agents, rules and random
streams as the event-driven path, the numbers to float rounding; what it runs and refuses:
``docs/engine.md``, its design document.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.state import StateAgent
from hcgl_torch.blocks.base import GraphError
from hcgl_torch.blocks.learning import COUNTERS, LearningBlock
from hcgl_torch.blocks.selector import Selector
from hcgl_torch.compiling import keep_freed_memory, maybe_compile
from hcgl_torch.engine.agents import masked_agent
from hcgl_torch.engine.aot import AOTCycle
from hcgl_torch.engine.cycle import MaskedCycle
from hcgl_torch.env_attrs import env_attribute
from hcgl_torch.episodes import EpisodeStats, Phase, Plan, start_runs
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
        :meth:`_lend`) and their logged returns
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
        plan = Plan.of(phases)
        env, graph, R = self.env, self.graph, self.runs
        if on_start is not None:
            on_start(0, torch.ones(R, dtype=torch.bool))
        td = self._begin_call(phases[0].learning)  # the first pass creates the state (eagerly)
        batch = td.batch_size
        entered = self._enter(batch.numel() // R)
        self._batch = batch
        run = start_runs(plan, R, batch)
        phase, out = self._start_sums(phases)
        # several phases: runs move on inside the cycle and learning is a per-element mask;
        # one phase: neither, and the graph's flag, so that its compiled cycle leaves out the
        # stores and fits it skips. The keys are there either way: the compiled cycles' guards
        # read them.
        self._multi_phase = len(phases) > 1
        self._hook = hook
        self._call_variant = (*self._variant(), type(callback).__qualname__ if hook else None)
        if self._aot is not None:
            in_place = self.write_in_place
            self._aot.write_in_place = not self.skip_idle_resets if in_place is None else bool(in_place)
        S = {"graph": self.state, "env": env.pure_state(), "action": td.get(graph.action_key), "run": run}
        if hook is not None:
            S["hook"] = callback.masked_state()
        try:
            while True:
                flags = self._cycle_fn(S)
                self.total_cycles += 1
                over, bad, broken, moved = flags.tolist()
                if bad or broken:
                    self._raise(S, bad)
                if moved:
                    phase = self._moved_on(S["run"], phase, out, plan, on_start, on_end, S["graph"]["blocks"],
                                           lend=True)
                self._report(S["run"], out, False)
                if over:
                    break
        finally:
            self.state = S["graph"]  # the cycles rebind it
            self._exit(S, entered)
        return self._end_call(out)

    def _enter(self, envs: int) -> list[LearningBlock]:
        """Move into every learning block's graph state its agent's statistics (in the masked
        layout) and parameters, its fit counters and its stream's seeds and counters; its
        masked agent (:func:`~hcgl_torch.engine.agents.masked_agent`) is ``block._masked``
        for the call. Returns the blocks entered."""
        entered = []
        for b in self.graph.learning_blocks:
            steps = min(b.horizon, int(env_attribute(self.env, "horizon", b.horizon)))
            trigger = b.episodes_per_fit if b.episodes_per_fit is not None else b.steps_per_fit
            agent = masked_agent(b.agent, envs, steps, trigger + envs + self.slack)
            st = self.state["blocks"][b.name]
            st["agent"] = agent.enter()
            st["rng"] = b._rng.counter.clone()
            st["seeds"] = b._rng.seeds.clone()  # an input of the compiled cycle, not a constant in it
            for k in COUNTERS:
                st[k] = getattr(b, k).clone()
            st["nan"] = torch.zeros((), dtype=torch.bool)
            b.__dict__["_masked"] = agent
            entered.append(b)
        for s in self._selectors():
            self.state["blocks"][s.name]["bad_index"] = torch.zeros((), dtype=torch.bool)
        return entered

    def _selectors(self) -> list[Selector]:
        return [b for b in self.graph.all_blocks if isinstance(b, Selector)]

    def _exit(self, S: dict, entered: list[LearningBlock]) -> None:
        """Hand the state back to the blocks, agents and env (also after an error)."""
        for b in entered:
            st = S["graph"]["blocks"][b.name]
            b.__dict__.pop("_masked").exit(st.pop("agent"))
            b._rng.counter = st.pop("rng")
            b._rng._keys = None  # its key cache belonged to the old counters
            for k in COUNTERS:
                getattr(b, k).copy_(st.pop(k))
            for k in ("seeds", "nan"):
                st.pop(k)
        for s in self._selectors():
            S["graph"]["blocks"][s.name].pop("bad_index", None)
        self.env.load_pure_state(S["env"])

    def _lend(self, states: dict) -> None:
        """Copy the fit counters and the agents' parameters from the blocks' graph ``states``
        into the blocks and agents, for a host hook between cycles (what
        :func:`~hcgl_torch.run_logging.learn_snapshot` reads); the agents' fit statistics stay
        in the state (GPOMDP's per-step table alone is ``[R, horizon, 2 d + 1]``, which
        :meth:`_exit` and :meth:`_enter` would convert)."""
        for b in self.graph.learning_blocks:
            for k in COUNTERS:
                getattr(b, k).copy_(states[b.name][k])
            for k, p in b._masked._params().items():
                p.data.copy_(states[b.name]["agent"][k])

    def _take_back(self, states: dict) -> None:
        """Read what a hook may have changed since :meth:`_lend` (the counters, the parameters)."""
        for b in self.graph.learning_blocks:
            for k in COUNTERS:
                states[b.name][k] = getattr(b, k).clone()
            for k, p in b._masked._params().items():
                states[b.name]["agent"][k] = p.detach().clone()

    def _raise(self, S: dict, bad_action: bool) -> None:
        graph = self.graph
        for b in graph.learning_blocks:
            st = S["graph"]["blocks"][b.name]
            if bool(st["nan"]):
                raise GraphError(f"block '{b.name}' produced a NaN action for key '{key_str(b.out_key)}'")
            if bool(st["agent"]["overflow"]):
                raise RuntimeError(f"Runner(compile=...): block '{b.name}': a fit batch outgrew its "
                                   f"{b._masked.slots} slots or a segment its {b._masked.steps} steps (raise slack=)")
        for s in self._selectors():
            if bool(S["graph"]["blocks"][s.name]["bad_index"]):
                raise GraphError(f"selector '{s.name}': index key '{key_str(s.index_key)}' has a value outside "
                                 f"[0, {len(s.chains)})")
        if bad_action:
            writer = graph._writer[graph.action_key].name
            raise GraphError(f"block '{writer}' wrote a non-finite (NaN/inf) action to '{key_str(graph.action_key)}'")
