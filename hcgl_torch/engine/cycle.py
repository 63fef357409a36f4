"""The masked engine's control cycle: what :class:`~hcgl_torch.engine.masked_path.MaskedEngine`
traces and compiles, one cycle of every element as a pure function of its state ``S``.

In order: the env steps with the current action; the graph pass (every block on every
element, masked); the episode bookkeeping (returns, lengths, which elements start an
episode, which runs' phase ended and which move on to their next phase); the partial reset
of the starting elements and the reset pass on them (behind ``torch.cond`` when
``skip_idle_resets``, masked on every cycle otherwise). The host loop that calls it, and
reads its flags, is :mod:`hcgl_torch.engine.masked_path`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.blocks.selector import Selector
from hcgl_torch.engine.aot import tensor_leaves
from hcgl_torch.engine.traced_cond import traced_cond
from hcgl_torch.episodes import advance
from hcgl_torch.keys import Frame


class MaskedCycle:
    """:class:`~hcgl_torch.engine.masked_path.MaskedEngine`'s traced cycle (a base class of it:
    it reads the runner's ``env``, ``graph``, ``runs``, ``gamma``, ``rounds``,
    ``skip_idle_resets``, ``_batch``, ``_multi_phase`` and ``_hook``)."""

    def _masked_cycle(self, S: dict) -> Tensor:
        """One control cycle of every element (updates ``S`` in place): step the env with the
        current action, the graph pass, the episode bookkeeping, the partial reset of the
        elements that start an episode and the reset pass on them. Returns the flags
        ``[all runs done, non-finite action, agent problem]``."""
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
                        learning=run["learning"], moves=self._multi_phase, drop=lambda runs: self._drop(S, runs),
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
                part = traced_cond(reset.any(), self._dense_reset_part, _copy_of, (_dense(part), reset))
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
        for b in graph.all_blocks:
            if isinstance(b, Selector):
                broken = broken | S["graph"]["blocks"][b.name]["bad_index"]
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

    def _drop(self, S: dict, runs: Tensor) -> None:
        """The runs in ``runs [R]`` moved on to their next phase: their learning blocks drop
        their partial fit batches (before the reset pass, as on the event-driven path)."""
        for b in self.graph.learning_blocks:
            b.drop_batches(S["graph"]["blocks"][b.name], runs)

    def _reset_part(self, part: dict, reset: Tensor, branch: bool = False) -> dict:
        """The partial reset of the ``reset`` elements and the reset pass on them, as a pure
        function of ``part`` (graph state, env state, action). ``branch``: a branch of
        ``torch.cond``, whose outputs must be new tensors, distinct from each other, and
        contiguous as the other branch's are."""
        inputs = [v for _, _, v in tensor_leaves(part)] if branch else []
        part = _copy_of(part, None, clone=False)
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


def _dense(d: dict) -> dict:
    """A nested dict of tensors with its non-contiguous tensors replaced by contiguous copies."""
    return {k: _dense(v) if isinstance(v, dict) else v.contiguous() for k, v in d.items()}


def _dense_copy_of(d: dict, reset: Tensor | None = None) -> dict:
    """A copy of a nested dict of tensors as new contiguous tensors (the other branch's layout)."""
    return {k: _dense_copy_of(v) if isinstance(v, dict) else v.clone(memory_format=torch.contiguous_format)
            for k, v in d.items()}


def _copy_of(d: dict, reset: Tensor | None = None, clone: bool = True) -> dict:
    """A copy of a nested dict of tensors: new dicts, and new tensors if ``clone`` (a branch of
    ``torch.cond`` may not return its inputs)."""
    return {k: _copy_of(v, None, clone) if isinstance(v, dict) else (v.clone() if clone else v)
            for k, v in d.items()}
