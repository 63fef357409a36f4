"""The masked path of the :class:`~hcgl_torch.runner.Runner` (``compile`` set): a whole control
cycle as one sync-free function, compiled once.

``compile=None`` is event driven: each cycle asks the host which elements act, fit, end or
reset and runs only those parts. Here every event is a mask: one cycle (env step, graph pass,
the episode bookkeeping of :func:`~hcgl_torch.episodes.advance`, partial reset, reset pass:
:meth:`MaskedEngine._masked_cycle`) touches every element and has no host sync, so it compiles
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
from hcgl_torch.engine.aot import AOTCycle, tensor_leaves
from hcgl_torch.engine.traced_cond import traced_cond
from hcgl_torch.env_attrs import env_attribute
from hcgl_torch.episodes import EpisodeStats, Phase, advance
from hcgl_torch.graph import ControlGraph
from hcgl_torch.keys import Frame, key_str


class MaskedEngine:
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
        # torch.compile guards the inputs' layouts and aliasing, and the cycle returns new dense
        # tensors: its first inputs are made so too (_distinct_dense), or the first call's layouts
        # (a permuted view: an observation concatenated column-wise, latched; the action that is
        # also a block's held output) compile the cycle a second time for every later cycle's
        self._dense_inputs = compile == "dynamo"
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
            key.append((b.name, frozen, bool(b.agent.deterministic), b.episodes_per_fit,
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
            if isinstance(b, LearningBlock) and getattr(b.agent, "fit_partial", False):
                raise NotImplementedError(f"Runner(compile=...): block '{b.name}': the masked engine does not support "
                                          f"{type(b.agent).__name__}(fit_partial=True)")

    # ------------------------------------------------------------------ calls
    def _masked_run_phases(self, phases: list[Phase], callback=None, on_start=None, on_end=None) -> list[EpisodeStats]:  # noqa: ANN001
        """:meth:`Runner._run_phases <hcgl_torch.runner.Runner._run_phases>`, masked. The
        cycle moves the runs whose phase ended on (their sums saved and zeroed, the next
        phase's episodes started, the fit counters and partial batches dropped, before the
        reset pass); on the host, after that cycle, their sums are filed, ``on_end`` called
        (it sees the blocks' counters and the agents' parameters, not their fit statistics:
        :meth:`_lend`) and their logged returns zeroed. ``on_start`` is only called for phase 0
        (the Runner refuses ``before_epoch`` hooks on this path).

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
        env, graph = self.env, self.graph
        plan, td, run, phase, out = self._start_call(phases, on_start)  # the first pass creates the state (eagerly)
        batch = td.batch_size
        self._enter(batch.numel() // self.runs)
        self._batch = batch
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
        if self._dense_inputs:
            S = _distinct_dense(S)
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
            self._exit(S)
        return self._end_call(out)

    def _enter(self, envs: int) -> None:
        """Move into every learning block's graph state its agent's statistics (in the masked
        layout) and parameters, its fit counters and its stream's seeds and counters; its
        masked agent (:func:`~hcgl_torch.engine.agents.masked_agent`) is ``block._masked``
        for the call."""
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
        for s in self._selectors():
            self.state["blocks"][s.name]["bad_index"] = torch.zeros((), dtype=torch.bool)

    def _selectors(self) -> list[Selector]:
        return [b for b in self.graph.all_blocks if isinstance(b, Selector)]

    def _exit(self, S: dict) -> None:
        """Hand the state back to the blocks, agents and env (also after an error)."""
        for b in self.graph.learning_blocks:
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

    # ------------------------------------------------------------------ the traced cycle
    def _masked_cycle(self, S: dict) -> Tensor:
        """One control cycle of every element (updates ``S`` in place): step the env with the
        current action, the graph pass, the episode bookkeeping, the partial reset of the
        elements that start an episode and the reset pass on them. Returns the flags
        ``[all runs done, non-finite action, agent or selector problem, some run's phase ended]``."""
        env, graph, batch = self.env, self.graph, self._batch
        run = S["run"]
        es, out = env.pure_step(S["env"], S["action"])
        frame = Frame(batch)
        for k, v in out.items():
            frame[(k,)] = v
        playing = run["playing"]
        live = playing.reshape(batch)
        done = out["done"].reshape(batch)
        no = torch.zeros(batch, dtype=torch.bool)
        graph._pass_body(frame, S["graph"], no, done, live, any_first=False, all_live=False, reset_only=False,
                         masked=True, learning=run["learning"] if self._multi_phase else None)
        bad = ~torch.isfinite(frame[graph.action_key]).all() if graph.check_finite else no.any()
        hook = self._hook
        reset = advance(run, done, out["reward"].reshape(batch), gamma=self.gamma, rounds=self.rounds,
                        learning=run["learning"], moves=self._multi_phase,
                        drop=lambda runs: self._drop(S["graph"]["blocks"], runs),
                        ended_hook=None if hook is None else lambda: hook(S["hook"], run, S["graph"]["blocks"]))
        reset = reset.reshape(batch)
        # the elements that start an episode: partial reset, then the reset pass on them; on
        # cycles where none does (most of them while episodes are long) both are skipped
        # the agents' fit buffers stay out: the reset pass neither reads nor writes them, and
        # both torch.cond branches would copy them every cycle
        graph_state, buffers = self._without_buffers(S["graph"])
        part = {"graph": graph_state, "env": es, "action": frame[graph.action_key]}
        if not self.skip_idle_resets:
            part = self._reset_part(part, reset)
        elif torch.compiler.is_compiling():
            # torch.export (the AOT path): dense operands and outputs, AOTInductor's cond mixed
            # up a permuted view's layout; dynamo refuses the operands that copy makes alias
            if torch.compiler.is_dynamo_compiling():  # dense outputs: a held view (a latched observation)
                part = torch.cond(reset.any(), self._dense_reset_part, _dense_copy_of, (part, reset))
            else:
                dense = _map(part, Tensor.contiguous)
                part = traced_cond(reset.any(), self._dense_reset_part, _dense_copy_of, (dense, reset))
        elif bool(reset.any()):  # eagerly, a host branch (torch.cond would compile itself)
            part = self._reset_part(part, reset)
        for name, (order, held) in buffers.items():  # in their places: the state's structure is fixed
            st = part["graph"]["blocks"][name]
            st["agent"] = {k: held[k] if k in held else st["agent"][k] for k in order}
        S.update(part)
        broken = no.any()
        for b in graph.learning_blocks:
            st = S["graph"]["blocks"][b.name]
            broken = broken | st["nan"] | st["agent"]["overflow"]
        for s in self._selectors():
            broken = broken | S["graph"]["blocks"][s.name]["bad_index"]
        return torch.stack([~run["playing"].any(), bad, broken, run["moved"].any()])

    def _without_buffers(self, graph_state: dict) -> tuple[dict, dict[str, tuple[list, dict[str, Tensor]]]]:
        """``graph_state`` without the learning blocks' agent buffers
        (:meth:`~hcgl_torch.engine.agents.MaskedAgent.buffers`; new dicts on their path, the
        others shared) and, by block name, the agent state's key order and those buffers."""
        out = dict(graph_state)
        blocks = out["blocks"] = dict(out["blocks"])
        held: dict[str, tuple[list, dict[str, Tensor]]] = {}
        for b in self.graph.learning_blocks:
            st = blocks[b.name] = dict(blocks[b.name])
            agent = st["agent"] = dict(st["agent"])
            held[b.name] = (list(agent), {k: agent.pop(k) for k in b._masked.buffers() if k in agent})
        return out, held

    def _reset_part(self, part: dict, reset: Tensor, branch: bool = False) -> dict:
        """The partial reset of the ``reset`` elements and the reset pass on them, as a pure
        function of ``part`` (graph state, env state, action). ``branch``: a branch of
        ``torch.cond``, whose outputs must be new tensors, distinct from each other, and
        contiguous as the other branch's are."""
        inputs = [v for _, _, v in tensor_leaves(part)] if branch else []
        part = _map(part, lambda v: v)
        es, out0 = self.env.pure_reset(part["env"], reset)
        frame0 = Frame(self._batch)
        for k, v in out0.items():
            frame0[(k,)] = v
        no = torch.zeros_like(reset)
        self.graph._pass_body(frame0, part["graph"], reset, no, reset, any_first=True, all_live=False, reset_only=True,
                              masked=True)
        part["env"], part["action"] = es, frame0[self.graph.action_key]
        if branch:
            seen = list(inputs)
            for d, k, v in tensor_leaves(part):
                v = d[k] = v.contiguous()  # the other branch clones its dense operands
                if any(v is w for w in seen):
                    v = d[k] = v.clone()
                seen.append(v)
        return part

    def _dense_reset_part(self, part: dict, reset: Tensor) -> dict:
        """:meth:`_reset_part` as a branch of ``torch.cond`` (both compiled paths)."""
        return self._reset_part(part, reset, branch=True)


def _map(d: dict, fn: Callable[[Tensor], Tensor]) -> dict:
    """A nested dict of tensors as new dicts, with ``fn`` of each tensor."""
    return {k: _map(v, fn) if isinstance(v, dict) else fn(v) for k, v in d.items()}


def _distinct_dense(d: dict) -> dict:
    """A nested dict of tensors as new dicts of contiguous tensors, none appearing twice (a
    repeat is copied); tensors already so are kept, not copied. Other leaves are kept."""
    seen: set[int] = set()

    def distinct(v: object) -> object:
        if not isinstance(v, Tensor):
            return v
        v = v.clone() if id(v) in seen else v.contiguous()
        seen.add(id(v))
        return v

    return _map(d, distinct)


def _dense_copy_of(d: dict, reset: Tensor) -> dict:
    """The reset pass's other cond branch: new contiguous tensors (a branch may not return its inputs)."""
    return _map(d, lambda v: v.clone(memory_format=torch.contiguous_format))
