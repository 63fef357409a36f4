"""The control graph: validated blocks in topological order, one control cycle per call."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import Tensor

from hcgl_torch.blocks.base import Block, GraphError, Pass
from hcgl_torch.blocks.learning import LearningBlock
from hcgl_torch.blocks.selector import Selector
from hcgl_torch.compiling import maybe_compile
from hcgl_torch.env_attrs import env_dtype
from hcgl_torch.keys import (
    ACTION,
    DONE_KEYS,
    LAST_ACTION,
    OBSERVATION,
    REWARD,
    STATE,
    Frame,
    NestedKey,
    as_key,
    key_overlaps,
    key_str,
    where,
)

REWARD_KEY = (REWARD,)
LAST_ACTION_KEY = (LAST_ACTION,)


def _all_blocks(blocks: Iterable[Block]) -> list[Block]:
    out: list[Block] = []
    for b in blocks:
        out.append(b)
        if isinstance(b, Selector):
            out.extend(_all_blocks(b.inner_blocks))
    return out


def _env_keys(env) -> list[tuple[str, ...]]:
    if env is None:
        return [as_key(OBSERVATION), as_key(REWARD), *(as_key(k) for k in DONE_KEYS)]
    keys = [as_key(k) for k in env.observation_spec.keys(True, True)]
    keys += [as_key(k) for k in env.reward_keys] + [as_key(k) for k in env.done_keys]
    return keys


class ControlGraph(TensorDictSequential):
    """A hierarchical controller as a graph of blocks wired by tensordict keys.

    Building it validates the graph: unique block names, one writer per key, every read
    key written by a block or provided by the environment (its observation keys,
    ``reward``, done keys and ``last_action``), alarm keys written by some block, some block
    writing ``action``, and no cycle through data/reward edges (alarm edges and
    ``last_action`` read the previous cycle, so they never close a loop). Blocks are then
    run in a topological order.

    Calling the graph on a tensordict runs one pass (see ``docs/semantics.md``); the
    :class:`~hcgl_torch.runner.Runner` drives the control cycle. Used directly as a TorchRL
    policy (``env.rollout(policy=graph)``) the graph only acts: its state is carried in the
    tensordict under ``"hcgl"``, a missing state (or ``is_init``) means episode start.

    Parameters
    ----------
    blocks:
        the blocks, in any order.
    env:
        optional TorchRL env: its specs give the interface keys and the action shape
        checked on the first pass.
    action_key:
        the action interface key (default ``"action"``).
    check_finite:
        raise if the action written to the environment is not finite (one host sync).
    compile_pass:
        run every pass after the first through ``torch.compile`` as one graph (eager fallback
        with a warning where compiling fails; see :func:`~hcgl_torch.compiling.maybe_compile`).
        Only for graphs whose blocks are all ``sync_free`` (function and dynamical blocks, the
        reward accumulator): a learning block or a selector asks the host which elements
        act, so its pass would split into many small graphs, which costs more than it saves.
        A pass costs 1.1-1.7x less (``benchmarks/graph_overhead.py``, ``docs/performance.md``).
    """

    def __init__(
        self,
        blocks: Sequence[Block],
        env=None,
        action_key: NestedKey = ACTION,
        check_finite: bool = True,
        compile_pass: bool = False,
    ) -> None:
        blocks = list(blocks)
        for b in blocks:
            if not isinstance(b, Block):
                raise GraphError(f"{b!r} is not a Block")
        self.action_key = as_key(action_key)
        everything = _all_blocks(blocks)
        self._validate(blocks, everything, _env_keys(env))
        ordered = self._topological_order(blocks)
        super().__init__(*ordered)
        self.blocks = ordered
        self.all_blocks = everything
        self.learning_blocks: list[LearningBlock] = [b for b in everything if isinstance(b, LearningBlock)]
        self.alarm_keys = list(dict.fromkeys(k for b in everything for k in [*b.alarm_keys, *b.reset_keys]))
        self.check_finite = check_finite
        self.learning = False
        dtype = env_dtype(env)
        if dtype is not None:  # every learner in the env's dtype, or a GraphError naming the block now
            for b in self.learning_blocks:
                b.adopt_dtype(dtype)
        self._action_spec = env.full_action_spec if env is not None else None
        self._env_batch_dims = len(env.batch_size) if env is not None else 0
        self._checked_action = False
        if compile_pass:
            syncing = [f"'{b.name}' ({type(b).__name__})" for b in everything if not b.sync_free]
            if syncing:
                raise GraphError(f"compile_pass=True needs blocks without host syncs; {', '.join(syncing)} "
                                 "decide on the host which elements act (use compile_pass=False)")
        self._compiled_body = maybe_compile(self._pass_body, True, reraise=(GraphError,)) if compile_pass else None

    # ------------------------------------------------------------------ validation
    def _validate(self, top: list[Block], everything: list[Block], env_keys: list[tuple[str, ...]]) -> None:
        names: dict[str, Block] = {}
        for b in everything:
            if b.name in names:
                raise GraphError(f"two blocks are named '{b.name}'")
            names[b.name] = b
        writer: dict[tuple[str, ...], Block] = {}
        for b in everything:
            for k in b.outputs:
                for other_key, other in writer.items():
                    if key_overlaps(k, other_key):
                        raise GraphError(
                            f"blocks '{other.name}' and '{b.name}' both write key '{key_str(k)}'"
                            + ("" if k == other_key else f" (overlapping '{key_str(other_key)}')")
                        )
                if any(key_overlaps(k, e) for e in env_keys):
                    raise GraphError(f"block '{b.name}' writes '{key_str(k)}', an environment key")
                writer[k] = b
        provided = [*env_keys, as_key(LAST_ACTION)]
        for b in everything:
            for k in b.read_keys:
                if not any(key_overlaps(k, w) for w in writer) and not any(key_overlaps(k, e) for e in provided):
                    raise GraphError(
                        f"block '{b.name}' reads key '{key_str(k)}', which no block writes and the "
                        f"environment does not provide (env keys: {[key_str(e) for e in provided]})"
                    )
            for k in [*b.alarm_keys, *b.reset_keys]:
                if k not in writer:
                    raise GraphError(f"block '{b.name}' has alarm key '{key_str(k)}', which no block writes")
        if self.action_key not in writer:
            raise GraphError(f"no block writes the action key '{key_str(self.action_key)}'")
        self._writer = writer

    def _topological_order(self, blocks: list[Block]) -> list[Block]:
        writes = {b.name: [k for x in _all_blocks([b]) for k in x.outputs] for b in blocks}  # a selector's chains' too
        deps: dict[str, dict[str, list[str]]] = {b.name: {} for b in blocks}
        for b in blocks:
            reads = b.read_keys
            own = writes[b.name]
            for a in blocks:
                if a is b:
                    continue
                via = [key_str(k) for k in reads if not any(key_overlaps(k, o) for o in own)
                       and any(key_overlaps(k, w) for w in writes[a.name])]
                if via:
                    deps[b.name][a.name] = via
        order: list[Block] = []
        remaining = {b.name: b for b in blocks}
        while remaining:
            ready = [b for n, b in remaining.items() if all(d not in remaining for d in deps[n])]
            if not ready:
                raise GraphError("the graph has an algebraic loop: " + self._describe_cycle(remaining, deps))
            for b in ready:  # keep the user's order among independent blocks
                order.append(b)
                del remaining[b.name]
        return order

    @staticmethod
    def _describe_cycle(remaining: dict[str, Block], deps: dict[str, dict[str, list[str]]]) -> str:
        start = next(iter(remaining))
        path, seen = [start], {start}
        while True:
            nxt = next(d for d in deps[path[-1]] if d in remaining)
            if nxt in seen:
                cyc = path[path.index(nxt):] + [nxt]
                break
            path.append(nxt)
            seen.add(nxt)
        hops = [f"'{cyc[i]}' reads {deps[cyc[i]][cyc[i + 1]]} from '{cyc[i + 1]}'" for i in range(len(cyc) - 1)]
        return "; ".join(hops) + " (break it with an alarm edge or last_action)"

    # ------------------------------------------------------------------ passes
    def set_learning(self, learning: bool | Tensor) -> ControlGraph:
        """Enable (runner's learn) or disable (evaluate, rollout) storing and fitting; a bool
        ``[*batch]`` mask enables it for those elements only (runs in different phases)."""
        self.learning = learning if isinstance(learning, Tensor) else bool(learning)
        return self

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """One acting pass, as a TorchRL policy: episode start where the state is missing or
        ``is_init`` is set; learning only if :meth:`set_learning` enabled it."""
        ones = torch.ones(td.batch_size, dtype=torch.bool, device=td.device)
        if td.get(STATE, None) is None:
            first = ones
        else:
            init = td.get("is_init", None)
            first = init.reshape(td.batch_size) if init is not None else ~ones
        return self.step(td, first=first, last=~ones, live=ones)

    def step(self, td: TensorDictBase, first: Tensor, last: Tensor, live: Tensor) -> TensorDictBase:
        """One pass over all blocks on a tensordict, with explicit masks (bool ``[*batch]``):
        ``first`` = episode start (reset semantics), ``last`` = the env episode ended this
        cycle, ``live`` = the element takes part (elsewhere every block holds). Block outputs
        and the graph state (under ``"hcgl"``) are written into ``td``."""
        frame, state = frame_state_from_td(td)
        self.run_pass(frame, state, first, last, live, any_first=True, all_live=False)
        write_back(td, frame, state, [k for b in self.all_blocks for k in b.outputs])
        return td

    def new_state(self) -> dict:
        """An empty graph state (filled on the first pass, which must be an episode start)."""
        return {"blocks": {}, "prev_alarms": {}, "last_action": None}

    def run_pass(self, frame: Frame, state: dict, first: Tensor, last: Tensor, live: Tensor, *,
                 any_first: bool = True, all_live: bool = False, reset_only: bool = False) -> None:
        """The fast path of :meth:`step`: ``frame`` holds the env interfaces, ``state`` is a
        dict from :meth:`new_state`. ``any_first=False`` promises ``first`` is all False,
        ``all_live=True`` that ``live`` is all True, ``reset_only=True`` that ``first == live``
        (all three let blocks skip work)."""
        # the first pass creates the state (its structure changes), so it always runs eagerly
        compiled = self._compiled_body is not None and state["last_action"] is not None
        body = self._compiled_body if compiled else self._pass_body
        body(frame, state, first, last, live, any_first=any_first, all_live=all_live, reset_only=reset_only)
        self._check_action(frame[self.action_key], frame.batch_size)

    def _pass_body(self, frame: Frame, state: dict, first: Tensor, last: Tensor, live: Tensor, *,
                   any_first: bool, all_live: bool, reset_only: bool, masked: bool = False,
                   learning: Tensor | None = None) -> None:
        """:meth:`run_pass` without the action check (host syncs stay out of a compiled pass);
        ``masked``: the masked engine's pass (:mod:`hcgl_torch.engine`); ``learning``: a bool
        ``[*batch]`` mask that replaces the :meth:`set_learning` flag for this pass."""
        batch = frame.batch_size
        if any_first:
            first = first & live
        prev = state["prev_alarms"]
        if not prev:
            zeros = torch.zeros(batch, dtype=torch.bool, device=frame.device)
            prev.update({k: zeros for k in self.alarm_keys})
        elif any_first:
            for k in self.alarm_keys:
                prev[k] = prev[k] & ~first
        reward = frame.get(REWARD_KEY)
        if reward is None:
            frame[REWARD_KEY] = torch.zeros(*batch, 1, device=frame.device)
        elif any_first:
            frame[REWARD_KEY] = where(first, torch.zeros_like(reward), reward)
        last_action = state["last_action"]
        if last_action is None and self._action_spec is not None:
            last_action = self._action_spec[self.action_key].zero().to(frame.device)
        if last_action is not None:
            frame[LAST_ACTION_KEY] = where(first, torch.zeros_like(last_action), last_action) if any_first \
                else last_action
        # a graph without learning blocks ignores the flag: a compiled pass is not re-traced for it
        if learning is None:
            learning = self.learning
        learning = learning if self.learning_blocks else False
        p = Pass(frame, state["blocks"], prev, learning, reset_only=reset_only, masked=masked)
        for block in self.blocks:
            block.run(p, first, last, live, any_first=any_first, all_live=all_live)
        for k in self.alarm_keys:
            value = frame[k].reshape(batch)
            prev[k] = value if all_live else torch.where(live, value, prev[k])
        action = frame[self.action_key]
        state["last_action"] = action if (last_action is None or all_live) else where(live, action, last_action)

    def _check_action(self, action: Tensor, batch: torch.Size) -> None:
        writer = self._writer[self.action_key].name
        if not self._checked_action and self._action_spec is not None:
            spec = self._action_spec[self.action_key]
            want = tuple(spec.shape[self._env_batch_dims:])
            got = tuple(action.shape[len(batch):])
            if got != want:
                raise GraphError(f"block '{writer}' writes '{key_str(self.action_key)}' with per-element shape "
                                 f"{got}, the environment expects {want}")
            if action.dtype != spec.dtype:
                raise GraphError(f"block '{writer}' writes '{key_str(self.action_key)}' as {action.dtype}, "
                                 f"the environment expects {spec.dtype}")
            self._checked_action = True
        if self.check_finite and not bool(torch.isfinite(action).all()):
            raise GraphError(f"block '{writer}' wrote a non-finite (NaN/inf) action to '{key_str(self.action_key)}'")

    # ------------------------------------------------------------------ state
    @staticmethod
    def get_state(td: TensorDictBase) -> TensorDictBase:
        """A copy of the per-element graph state carried by ``td`` (held outputs, alarms,
        accumulators, learning-block bookkeeping)."""
        return td.get(STATE).clone()

    @staticmethod
    def set_state(td: TensorDictBase, state: TensorDictBase) -> None:
        """Restore a state taken with :meth:`get_state`."""
        td.set(STATE, state.clone())

    def snapshot(self, td: TensorDictBase) -> dict:
        """Everything needed to resume mid-episode: the per-element state in ``td`` plus the
        module state (agent parameters and buffers, fit counters, random streams)."""
        return {"state": self.get_state(td), "modules": copy.deepcopy(self.state_dict())}

    def restore(self, td: TensorDictBase, snapshot: dict) -> None:
        """Undo everything since :meth:`snapshot` (the environment is restored separately)."""
        self.set_state(td, snapshot["state"])
        self.load_state_dict(copy.deepcopy(snapshot["modules"]))

    def seed(self, seed: int) -> None:
        """Seed every learning block (run r of block b uses ``seed + r`` salted by b's name)."""
        for b in self.learning_blocks:
            b.seed(seed)

    def to_dot(self) -> str:
        """The block diagram in Graphviz DOT."""
        from hcgl_torch.diagram import to_dot

        return to_dot(self)

    def render(self, path) -> list:
        """Write the diagram: ``path.dot`` always, SVG/PNG (Graphviz or matplotlib)."""
        from hcgl_torch.diagram import render

        return render(self, path)

    def block(self, name: str) -> Block:
        for b in self.all_blocks:
            if b.name == name:
                return b
        raise KeyError(f"no block named '{name}'")

    def edges(self) -> list[tuple[str, str, str, str]]:
        """(source, target, key, kind) for every edge; kind is data, reward or alarm;
        sources ``env`` and targets ``env`` stand for the environment interfaces."""
        out = []
        for b in self.all_blocks:
            reward_keys = [b.reward_key] if isinstance(b, LearningBlock) else []
            for k in b.read_keys:
                kind = "reward" if k in reward_keys else "data"
                src = next((w.name for wk, w in self._writer.items() if key_overlaps(k, wk)), "env")
                out.append((src, b.name, key_str(k), kind))
            for k in [*b.alarm_keys, *b.reset_keys]:
                out.append((self._writer[k].name, b.name, key_str(k), "alarm"))
        out.append((self._writer[self.action_key].name, "env", key_str(self.action_key), "data"))
        return out


# ---------------------------------------------------------------------- tensordict bridge
def frame_state_from_td(td: TensorDictBase) -> tuple[Frame, dict]:
    """Split a tensordict into a :class:`Frame` (its data) and the graph state it carries
    (:meth:`ControlGraph.new_state`'s layout: block states by name, previous alarms, the last
    action)."""
    frame = Frame.from_tensordict(td)
    state = {"blocks": {}, "prev_alarms": {}, "last_action": None}
    st = td.get(STATE, None)
    if st is not None:
        raw = st.to_dict()
        for name, bstate in raw.get("blocks", {}).items():
            if "held" in bstate:
                bstate["held"] = {tuple(k.split(".")): v for k, v in bstate["held"].items()}
            state["blocks"][name] = bstate
        state["prev_alarms"] = {tuple(k.split(".")): v for k, v in raw.get("prev_alarms", {}).items()}
        state["last_action"] = raw.get("last_action")
    return frame, state


def write_back(td: TensorDictBase, frame: Frame, state: dict, out_keys: list[tuple[str, ...]]) -> None:
    """Write the block outputs of a pass and the graph state into ``td``."""
    batch = td.batch_size
    for k in out_keys:
        v = frame[k]
        td.set(k, TensorDict(v, batch_size=batch, device=td.device) if isinstance(v, dict) else v)
    blocks = {}
    for name, bstate in state["blocks"].items():
        b = dict(bstate)
        held = b.get("held")
        if isinstance(held, dict):
            b["held"] = {key_str(k): v for k, v in held.items()}
        blocks[name] = b
    out = {"blocks": blocks, "prev_alarms": {key_str(k): v for k, v in state["prev_alarms"].items()}}
    if state.get("last_action") is not None:
        out["last_action"] = state["last_action"]
    old = td.get(STATE, None)
    new = TensorDict(out, batch_size=batch, device=td.device)
    if old is not None:  # keep the runner's flags and anything else stored beside the state
        for key in ("first", "last", "live"):
            if key in old.keys():
                new.set(key, old.get(key))
    td.set(STATE, new)
