"""Masked agents: the store / act / fit of GPOMDP, PGPE, RWR and REPS without host syncs or growth.

The masked engine (:mod:`hcgl_torch.masked.engine`) keeps every tensor an agent updates in
its own state dict ``st`` and calls these functions on the whole ``[R, E]`` batch every
cycle, with masks where the event-driven agents gather rows (``nonzero``) or skip calls
(``mask.any()``). The formulas are the agents' own (:mod:`hcgl_torch.agents.gpomdp`,
:mod:`hcgl_torch.agents.pgpe`); what changes is the layout:

* GPOMDP's per-step sums ``A_t, B_t, C_t`` are ``[R, T, d]`` from the start, with ``T`` the
  longest possible segment (the block's horizon, at most the env's), and the 2018
  estimator's per-segment records are ``[R, N + 1, d]`` slots (``N``: the most segments a
  batch can hold; slot ``N`` takes the writes of elements that did not end a segment).
* The black-box agents' (PGPE's, RWR's, REPS') sample buffer is ``[R, N + 1, ...]`` the
  same way (:mod:`hcgl_torch.masked.black_box`).
* A fit is computed on cycles where some run is due (``torch.cond`` when compiled, a host
  branch eagerly: :func:`run_if`), for every run, and applied where the run is due
  (``torch.where``).

A run's numbers are those of the event-driven agent up to float rounding (sums over more,
zero-padded slots reduce in another order). A buffer that would overflow sets
``st["overflow"]``, which the engine checks.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import BlackBoxAgent, grow_slots
from hcgl_torch.agents.gpomdp import GPOMDP
from hcgl_torch.agents.pgpe import PGPE
from hcgl_torch.agents.reps import REPS
from hcgl_torch.agents.rwr import RWR
from hcgl_torch.rng import RunRNG


def _fit_to(buf: Tensor, slots: int) -> Tensor:
    """``buf [R, C, ...]`` with exactly ``slots`` slots along dim 1 (zero-padded; the
    dropped tail must be unused)."""
    have = buf.shape[1]
    return grow_slots(buf, slots - have) if have < slots else buf[:, :slots].clone()


def run_if(pred: Tensor, then: Callable, otherwise: Callable, operands: tuple) -> object:
    """``then(*operands)`` if ``pred`` (a bool tensor) holds, else ``otherwise(*operands)``:
    ``torch.cond`` when compiled (``torch.export`` and ``torch.compile``; both branches return
    new tensors of the same layout), a host branch eagerly."""
    if torch.compiler.is_compiling():
        return torch.cond(pred, then, otherwise, operands)
    return then(*operands) if bool(pred) else otherwise(*operands)


class MaskedAgent:
    """One agent's masked protocol for an engine call (``envs`` elements per run).

    :param agent: the agent; its attributes are read by :meth:`enter` and written back by
        :meth:`exit`, so between engine calls it is the usual agent.
    :param envs: E.
    :param steps: the longest segment a sub-episode can have (GPOMDP's ``T``).
    :param segments: the most sub-episodes a fit batch can hold (``N``).
    """

    #: the agent's attributes taken as they are, and those padded to a number of slots
    _keys: tuple[str, ...] = ()

    def __init__(self, agent: Agent, envs: int, steps: int, segments: int) -> None:
        self.agent, self.runs, self.envs = agent, agent.runs, int(envs)
        self.steps, self.slots = int(steps), int(segments)
        if getattr(agent, "fit_partial", False):
            raise NotImplementedError(f"the masked engine does not support {type(agent).__name__}(fit_partial=True)")

    def _padded(self) -> dict[str, int]:
        """Attributes with a slot dim (dim 1) and the slots they get in the engine."""
        return {}

    def _params(self) -> dict[str, Tensor]:
        """The learned parameters (``nn.Parameter`` s of the agent), by state key."""
        raise NotImplementedError

    def buffers(self) -> tuple[str, ...]:
        """The state entries that only :meth:`store` and :meth:`fit` read or write (not
        :meth:`start` or :meth:`act`): the engine keeps them out of its reset pass."""
        return ()

    #: the state entries a fit's update writes (small: the learned parameters)
    _fit_writes: tuple[str, ...] = ()

    def fit(self, st: dict, run_mask: Tensor) -> None:
        """Fit the runs in ``run_mask [R]``. The update (:meth:`_update`) is computed only on
        cycles where some run is due; then :meth:`_after_fit` drops the due runs' batches."""
        def unchanged(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return {k: st[k].clone() for k in self._fit_writes}

        def update(st: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return {k: v.contiguous() for k, v in self._update(st, run_mask).items()}

        st.update(run_if(run_mask.any(), update, unchanged, (st, run_mask)))
        self._after_fit(st, run_mask)

    def _update(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """The new values of :attr:`_fit_writes` (the due runs updated, the others unchanged),
        a pure function of ``st``."""
        raise NotImplementedError

    def _after_fit(self, st: dict, run_mask: Tensor) -> None:
        """Drop the batches of the runs that fitted."""
        raise NotImplementedError

    def enter(self) -> dict[str, Tensor]:
        """The agent's statistics and parameters as the engine's state dict."""
        a = self.agent
        st = {k: getattr(a, k) for k in self._keys}
        st.update({k: _fit_to(getattr(a, k), n) for k, n in self._padded().items()})
        st.update({k: p.detach().clone() for k, p in self._params().items()})
        st["overflow"] = torch.zeros((), dtype=torch.bool)
        return st

    def exit(self, st: dict[str, Tensor]) -> None:
        """Write the state back into the agent (the event-driven agent's layout)."""
        for k in (*self._keys, *self._padded()):
            setattr(self.agent, k, st[k])
        for k, p in self._params().items():
            p.data.copy_(st[k])


class MaskedGPOMDP(MaskedAgent):
    """:class:`~hcgl_torch.agents.gpomdp.GPOMDP`, masked (both estimators)."""

    _keys = ("_g", "_t", "_disc", "_s", "_segments", "_used", "_p")
    _fit_writes = ("W", "std")

    def _padded(self) -> dict[str, int]:
        a = self.agent
        out = {k: self.steps for k in ("_a", "_b", "_c") if getattr(a, k) is not None}
        if a.estimator == "2018":
            out.update({k: self.slots + 1 for k in ("_seg_g", "_seg_s", "_seg_t")})
        return out

    def _params(self) -> dict[str, Tensor]:
        return {"W": self.agent.policy.weights, "std": self.agent.policy.std}

    def buffers(self) -> tuple[str, ...]:
        return (*(k for k in ("_a", "_b", "_c") if k in self._padded()), "_p", "_used")

    def exit(self, st: dict[str, Tensor]) -> None:
        super().exit(st)
        if self.agent.estimator == "2018":
            self.agent._cap = self.slots + 1

    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._close(st, mask & (st["_t"] > 0))  # an unfinished segment still counts

    def act(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        a = self.agent
        return a.policy.sample(obs, rng, a.deterministic, mask.any(1), weights=st["W"], std=st["std"])

    def store(self, st: dict, tr: dict, mask: Tensor) -> None:
        a, R, E = self.agent, self.runs, self.envs
        g = a.policy.grad_log_prob(tr["observation"], tr["action"], weights=st["W"], std=st["std"])
        m = mask.unsqueeze(-1)
        G = torch.where(m, st["_g"] + g, st["_g"])
        t, disc = st["_t"], st["_disc"]
        rho = disc * tr["reward"].reshape(R, E).to(a.dtype)
        st["overflow"] = st["overflow"] | (mask & (t >= self.steps)).any()
        idx = t.clamp(max=self.steps - 1).unsqueeze(-1).expand_as(G)
        zero = torch.zeros_like(G)
        G2 = G * G
        st["_a"] = st["_a"].scatter_add(1, idx, torch.where(m, rho.unsqueeze(-1) * G2, zero))
        st["_b"] = st["_b"].scatter_add(1, idx, torch.where(m, G2, zero))
        if "_c" in st:
            st["_c"] = st["_c"].scatter_add(1, idx, torch.where(m, G, zero))
            # added element by element, in the event-driven agent's order (index_add_)
            owner = torch.arange(R).repeat_interleave(E)
            st["_p"] = st["_p"].index_add(0, owner, torch.where(m, G * rho.unsqueeze(-1), zero).reshape(R * E, -1))
        st["_s"] = torch.where(mask, st["_s"] + rho, st["_s"])
        st["_used"] = torch.maximum(st["_used"], torch.where(mask, t + 1, 0).amax(1))
        st["_t"] = t + mask.to(torch.int64)
        st["_disc"] = torch.where(mask, disc * a.gamma, disc)
        st["_g"] = G
        self._close(st, mask & tr["last"].reshape(R, E))

    def _update(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        a = self.agent
        segments = st["_segments"]
        do = run_mask & (segments > 0)
        n = segments.clamp(min=1).to(a.dtype).unsqueeze(-1)
        base = st["_a"] / st["_b"]
        base = torch.where(torch.isfinite(base), base, torch.zeros_like(base))
        if "_c" in st:
            grad = (st["_p"] - (base * st["_c"]).sum(1)) / n
        else:
            seg_g = st["_seg_g"]
            valid = torch.arange(seg_g.shape[1]).unsqueeze(0) < segments.unsqueeze(1)
            cum = base.cumsum(1)  # cum[t] = sum_{k<=t} b_k
            idx = (st["_seg_t"] - 1).clamp(0, self.steps - 1).unsqueeze(-1).expand_as(seg_g)
            inner = st["_seg_s"].unsqueeze(-1) - torch.gather(cum, 1, idx)
            grad = torch.where(valid.unsqueeze(-1), seg_g * inner, torch.zeros_like(seg_g)).sum(1) / n
        grad = torch.where(do.unsqueeze(-1), grad, torch.zeros_like(grad))
        W, std = st["W"], st["std"]
        n_w, due = W[0].numel(), do.unsqueeze(-1)
        # each parameter updated on its own rather than sliced out of one concatenated
        # result: AOTInductor returned such slices as wrong views (the same numbers)
        step = a.step(grad)
        w = W.reshape(self.runs, -1)
        return {"W": torch.where(due, w + step[:, :n_w], w).reshape(W.shape).to(W.dtype),
                "std": torch.where(due, std + step[:, n_w:], std).to(std.dtype)}

    def _after_fit(self, st: dict, run_mask: Tensor) -> None:
        self._reset_runs(st, run_mask)

    def clear(self, st: dict, runs: Tensor) -> None:
        flight = runs.unsqueeze(1)
        st["_g"] = st["_g"].masked_fill(flight.unsqueeze(-1), 0.0)
        st["_t"] = st["_t"].masked_fill(flight, 0)
        st["_s"] = st["_s"].masked_fill(flight, 0.0)
        st["_disc"] = st["_disc"].masked_fill(flight, 1.0)
        self._reset_runs(st, runs)

    def _close(self, st: dict, end: Tensor) -> None:
        """End the segments of the elements in ``end [R, E]`` (as ``GPOMDP._close``)."""
        k = end.sum(1)
        if "_seg_g" in st:  # 2018: keep (G_T, sum rho, T) per segment
            pos = st["_segments"].unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
            st["overflow"] = st["overflow"] | (end & (pos >= self.slots)).any()
            slot = torch.where(end, pos.clamp(max=self.slots - 1), self.slots)  # slot N: discarded
            st["_seg_g"] = st["_seg_g"].scatter(1, slot.unsqueeze(-1).expand_as(st["_g"]), st["_g"])
            st["_seg_s"] = st["_seg_s"].scatter(1, slot, st["_s"])
            st["_seg_t"] = st["_seg_t"].scatter(1, slot, st["_t"])
        st["_segments"] = st["_segments"] + k
        st["_g"] = st["_g"].masked_fill(end.unsqueeze(-1), 0.0)
        st["_t"] = st["_t"].masked_fill(end, 0)
        st["_s"] = st["_s"].masked_fill(end, 0.0)
        st["_disc"] = st["_disc"].masked_fill(end, 1.0)

    def _reset_runs(self, st: dict, runs: Tensor) -> None:
        rows = runs.reshape(-1, 1, 1)
        for k in ("_a", "_b", "_c"):
            if k in st:
                st[k] = st[k].masked_fill(rows, 0.0)
        st["_p"] = st["_p"].masked_fill(runs.unsqueeze(-1), 0.0)
        st["_used"] = st["_used"].masked_fill(runs, 0)
        st["_segments"] = st["_segments"].masked_fill(runs, 0)


def masked_agent(agent: Agent, envs: int, steps: int, segments: int) -> MaskedAgent:
    """The masked protocol of ``agent``, or a ``NotImplementedError`` naming what is missing."""
    from hcgl_torch.masked.black_box import MaskedPGPE, MaskedREPS, MaskedRWR  # they build on MaskedAgent

    if isinstance(agent, GPOMDP):
        return MaskedGPOMDP(agent, envs, steps, segments)
    if isinstance(agent, PGPE):
        return MaskedPGPE(agent, envs, steps, segments)
    if isinstance(agent, RWR):
        return MaskedRWR(agent, envs, steps, segments)
    if isinstance(agent, REPS):
        return MaskedREPS(agent, envs, steps, segments)
    kind = "black-box " if isinstance(agent, BlackBoxAgent) else ""
    raise NotImplementedError(f"the masked engine has no masked version of the {kind}agent "
                              f"{type(agent).__name__} (GPOMDP, PGPE, RWR and REPS only)")
