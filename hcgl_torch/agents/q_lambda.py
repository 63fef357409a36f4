"""Tabular Q(lambda) with replacing traces, epsilon-greedy with random tie-breaks.

Q is shared per run ``[R, S, A]``; traces are per element ``[R, E, S, A]``. Observations are
integer state indices ``[R, E, 1]`` (int or float holding an integer); actions are returned as
``[R, E, 1]`` float (integer values) so they can be concatenated with other signals.

One transition per fit (the block fits every step): :meth:`QLambda.store` keeps the latest
transition of each element (overwriting; a frozen or evaluating block stores without fitting)
and :meth:`QLambda.fit` applies, for each element of a masked run holding one::

    a* = argmax_a Q(s', a)                     (first maximum, as np.argmax)
    delta = r + gamma * (0 if absorbing else Q(s', a*)) - Q(s, a)
    e(s, a) = 1                                (replacing trace)
    Q += alpha * delta * e                     (elements of a run add their updates)
    if not absorbing: trace rule

Trace rules:

- ``"reference"`` (the original's, **quirk**): ``e *= gamma * lambda`` if the *current* action
  ``a == a*``, else ``e = 0``.
- ``"watkins"``: ``e *= gamma * lambda`` if the *next* action ``a'`` is greedy
  (``Q(s', a') == max Q(s', .)``, ties count as greedy as in Sutton & Barto), else ``e = 0``.
  ``a'`` is the action :meth:`QLambda.act` returns next for the element (in the same control
  cycle, after the fit), so the decay is applied lazily there, with the updated Q.

Traces reset at :meth:`QLambda.start_episode`.

Written once over the state dict ``st`` (:class:`~hcgl_torch.agents.state.StateAgent`), so the
Runner and the masked engine run the same formulas. Q only changes at its run's fits, so
``a*`` is taken when a transition is stored (``st["a_star"]``) and the trace update after the
fit (:meth:`QLambda.after_fit_s`) reads it there. The layouts differ in the traces only:

* growing (the Runner): ``st["traces"] [R, E, S, A]``, rows gathered and written back for the
  elements that act (``nonzero``), as always;
* fixed (the masked engine): a trace row is ``c * T`` where its entries' ``tag`` equal the
  element's generation ``gen`` and 0 elsewhere. A decay scales ``c`` (``[R E]``), a reset
  advances ``gen``, a replacing trace writes one entry of ``T`` and ``tag`` in place (row
  ``R E`` takes the writes of the elements that write nothing). So no cycle touches the
  ``[R E, S A]`` tables but for the few rows a fit reads (:func:`_fit_rows`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.agents.policies import EpsilonGreedy
from hcgl_torch.agents.state import Layout, StateAgent, pick_rows, run_if
from hcgl_torch.rng import RunRNG

TRACE_RULES = ("reference", "watkins")
#: fixed layout: a fit reads only the rows of the fitting elements when at most this many
#: fit in a cycle (then at most :data:`MORE_ROWS`, then all)
FEW_ROWS = 32
MORE_ROWS = 256
#: the per-element entries besides the traces and their dtypes (``None``: the agent's)
ELEMENT_KEYS = {"decay_pending": torch.bool, "has": torch.bool, "s": torch.int64, "a": torch.int64, "r": None,
                "s_next": torch.int64, "absorbing": torch.bool, "a_star": torch.int64}
#: fixed layout: a trace scale below this (after ~6,700 decays by 0.9) would overflow ``1 / c``
TINY_SCALE = 1e-280


def _index(x: Tensor) -> Tensor:
    """Integer index ``[R, E]`` from ``[R, E, 1]`` (int, or float holding an integer)."""
    x = x[..., 0]
    return x.long() if not torch.is_floating_point(x) else torch.round(x).long()


class QLambda(StateAgent):
    """Tabular Q(lambda).

    :param n_states: number of states S.
    :param n_actions: number of actions A.
    :param alpha: learning rate (constant).
    :param lambda_: trace decay.
    :param runs: R, number of independent runs.
    :param gamma: discount.
    :param epsilon: exploration probability (float or ``[R]``); settable via ``agent.epsilon``.
    :param trace_rule: ``"reference"`` (default, the original) or ``"watkins"``.
    :param dtype: dtype of Q, traces and returned actions (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("observation", "action", "reward", "next_observation", "absorbing")
    buffer_keys = ("has", "s", "a", "r", "s_next", "absorbing", "a_star", "T", "tag")

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        alpha: float,
        lambda_: float,
        runs: int = 1,
        gamma: float = 1.0,
        epsilon: float | Tensor = 0.1,
        trace_rule: str = "reference",
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(runs, gamma, dtype)
        if trace_rule not in TRACE_RULES:
            raise ValueError(f"QLambda: trace_rule must be one of {TRACE_RULES}, got {trace_rule!r}")
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.alpha, self.lambda_ = float(alpha), float(lambda_)
        self.trace_rule = trace_rule
        self.policy = EpsilonGreedy(epsilon)
        self._rebuild(self.dtype)

    @property
    def epsilon(self) -> float | Tensor:
        """Exploration probability of the epsilon-greedy policy (float or ``[R]``; once set up,
        the ``[R]`` float64 values it acts with, which a masked engine call may have moved)."""
        return self.state["epsilon"] if self.state else self.policy.epsilon

    @epsilon.setter
    def epsilon(self, value: float | Tensor) -> None:
        self.policy.epsilon = value
        if self.state:
            self.state["epsilon"] = self._epsilon_of(value)

    def _epsilon_of(self, value: float | Tensor) -> Tensor:
        """``[R]`` float64: the values the policy compares its uniform draws with."""
        return torch.as_tensor(value, dtype=torch.float64).expand(self.runs).clone()

    @property
    def traces(self) -> Tensor:
        """The eligibility traces ``[R, E, S, A]`` (between engine calls)."""
        return self.state["traces"]

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        q = torch.zeros(self.runs, self.n_states, self.n_actions, dtype=dtype)
        self.q = nn.Parameter(q, requires_grad=False)

    def param_keys(self) -> dict[str, nn.Parameter]:
        return {"q": self.q}

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        if obs_dim != 1 or action_dim != 1:
            raise ValueError("QLambda: observations and actions are single indices ([R, E, 1])")
        super().setup(obs_dim, action_dim, envs, rng)

    def init_state(self, envs: int) -> dict[str, Tensor]:
        R, E, dev = self.runs, envs, self.q.device
        self._decay = torch.tensor(self.gamma * self.lambda_, dtype=self.dtype, device=dev)
        st = {"traces": torch.zeros(R, E, self.n_states, self.n_actions, dtype=self.dtype, device=dev)}
        st.update({k: torch.zeros(R, E, dtype=dt or self.dtype, device=dev) for k, dt in ELEMENT_KEYS.items()})
        return {**st, "epsilon": self._epsilon_of(self.policy.epsilon)}

    def relayout(self, st: dict, layout: Layout) -> dict[str, Tensor]:
        """The traces as ``c * T`` with generation tags (fixed) or dense (growing)."""
        out = dict(st)
        n, sa = self.runs * self.envs, self.n_states * self.n_actions
        if layout.fixed and not self.layout.fixed:
            dense = out.pop("traces").reshape(n, sa).to(torch.float64)
            out["T"] = torch.cat([dense, dense.new_zeros(1, sa)])
            out["tag"] = torch.zeros(n + 1, sa, dtype=torch.int32)
            out["gen"] = torch.zeros(n, dtype=torch.int32)
            out["c"] = torch.ones(n, dtype=torch.float64)
        elif self.layout.fixed and not layout.fixed:
            T, tag, gen, c = out.pop("T"), out.pop("tag"), out.pop("gen"), out.pop("c")
            dense = torch.where(tag[:n] == gen.unsqueeze(1), c.unsqueeze(1) * T[:n], 0.0)
            out["traces"] = dense.to(self.dtype).reshape(self.runs, self.envs, self.n_states, self.n_actions)
        return out

    # ------------------------------------------------------------------ traces (the layout's part)
    def _trace_rows(self, st: dict) -> Tensor:
        """The traces as ``[R * E, S * A]`` (a view): per-cycle updates touch only the rows
        of the few elements whose option ended, never the whole ``[R, E, S, A]`` array."""
        return st["traces"].view(self.runs * self.envs, self.n_states * self.n_actions)

    def _rows_of(self, st: dict, rows: Tensor) -> Tensor:
        """The trace rows ``[k, S * A]`` of elements ``rows`` (fixed layout: ``c * T`` where tagged)."""
        if not self.layout.fixed:
            return self._trace_rows(st).index_select(0, rows)
        live = st["tag"][rows] == st["gen"][rows].unsqueeze(1)
        return torch.where(live, st["c"][rows].unsqueeze(1) * st["T"][rows], 0.0).to(self.dtype)

    def _reset_traces(self, st: dict, mask: Tensor) -> None:
        """Zero the traces of the elements in ``mask [R, E]``."""
        if self.layout.fixed:
            flat = mask.reshape(-1)
            st["gen"] = st["gen"] + flat.to(torch.int32)
            st["c"] = st["c"].masked_fill(flat, 1.0)
            return
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        if rows.numel():
            self._trace_rows(st).index_fill_(0, rows, 0.0)

    def _scale_fixed(self, st: dict, mask: Tensor, factor: Tensor) -> None:
        """Fixed layout: the traces of the elements in ``mask [n]`` times ``factor [n]`` (0: reset)."""
        zero = mask & (factor == 0)
        st["c"] = torch.where(mask, st["c"] * factor.to(torch.float64), st["c"]).masked_fill(zero, 1.0)
        st["gen"] = st["gen"] + zero.to(torch.int32)
        st["overflow"] = st["overflow"] | (st["c"] < TINY_SCALE).any()

    # ------------------------------------------------------------------ protocol
    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._reset_traces(st, mask)
        st["decay_pending"] = st["decay_pending"] & ~mask

    def _values(self, q: Tensor, s: Tensor) -> Tensor:
        """``Q[r, s[r, e], :]`` ``[R, E, A]``."""
        return torch.gather(q, 1, s.unsqueeze(-1).expand(*s.shape, self.n_actions))

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        s = _index(obs).to(self.q.device)
        q = self._values(st["q"], s)
        eps = 0.0 if self.deterministic else st["epsilon"]
        a = self.policy.sample(q, rng, eps, RunRNG.active_from(mask, self.runs)).to(self.q.device)
        if self.trace_rule == "watkins":  # the next action decides the decay
            self._decay_on_greedy(st, q, a, mask)
        return a.to(self.dtype).unsqueeze(-1)

    def _decay_on_greedy(self, st: dict, q: Tensor, a: Tensor, mask: Tensor) -> None:
        pending = st["decay_pending"]
        greedy = torch.gather(q, -1, a.unsqueeze(-1))[..., 0] == q.max(-1).values
        factor = torch.where(greedy, self._decay, torch.zeros_like(self._decay)).reshape(-1)
        if self.layout.fixed:
            # the Runner acts only on passes where some element of the batch emits (and then
            # decays every pending trace); the masked engine calls act on every pass
            due = mask.any()
            self._scale_fixed(st, pending.reshape(-1) & due, factor)
            st["decay_pending"] = pending & ~due
        else:
            rows = pending.reshape(-1).nonzero().squeeze(-1)
            if not rows.numel():
                return
            traces = self._trace_rows(st)
            traces.index_copy_(0, rows, traces.index_select(0, rows) * factor[rows].unsqueeze(-1))
            st["decay_pending"] = torch.zeros_like(pending)

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        s_next = _index(tr["next_observation"]).to(self.q.device)
        st["s"] = torch.where(mask, _index(tr["observation"]).to(self.q.device), st["s"])
        st["a"] = torch.where(mask, _index(tr["action"]).to(self.q.device), st["a"])
        st["r"] = torch.where(mask, tr["reward"].reshape(mask.shape).to(self.dtype), st["r"])
        st["s_next"] = torch.where(mask, s_next, st["s_next"])
        st["absorbing"] = torch.where(mask, tr["absorbing"].reshape(mask.shape).to(torch.bool), st["absorbing"])
        # Q[r] changes only at run r's fits, so a* now is a* at the fit that uses this transition
        # (clamped: the other elements' observations may be anything)
        a_star = self._values(st["q"], s_next.clamp(0, self.n_states - 1)).argmax(-1)
        st["a_star"] = torch.where(mask, a_star, st["a_star"])
        st["has"] = st["has"] | mask

    def _fitting(self, st: dict, run_mask: Tensor) -> Tensor:
        """``[R, E]``: the elements of the runs in ``run_mask`` holding a transition."""
        return st["has"] & run_mask.reshape(self.runs, 1).to(torch.bool).to(self.q.device)

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        m = self._fitting(st, run_mask)
        n = m.sum(1)
        if self.layout.fixed:
            q, td = _fit_rows(lambda rows, valid: self._update_rows(st, rows, valid), m.reshape(-1))
        else:
            rows = m.reshape(-1).nonzero().squeeze(-1)  # elements holding a transition
            q, td = self._update_rows(st, rows, None)
        td = td / n.clamp_min(1).to(self.dtype)
        return {"q": q, "info/td_error": td, "info/transitions": n.to(self.dtype)}

    def _update_rows(self, st: dict, rows: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor]:
        """The new Q and each run's summed ``|delta|`` from the transitions of elements ``rows``
        (``valid``: which of them count; ``None``: all)."""
        R, E, A = self.runs, self.envs, self.n_actions
        q0 = st["q"]
        run = torch.div(rows, E, rounding_mode="floor")
        s, a = st["s"].reshape(-1)[rows], st["a"].reshape(-1)[rows]
        s_next, absorbing = st["s_next"].reshape(-1)[rows], st["absorbing"].reshape(-1)[rows]
        q = q0.reshape(R, -1)  # [R, S * A]
        sa = s * A + a
        q_cur = q[run, sa]
        q_next_all = q0[run, s_next]  # [n, A]
        a_star = st["a_star"].reshape(-1)[rows]
        q_next = torch.where(absorbing, 0.0, q_next_all.gather(-1, a_star.unsqueeze(-1))[..., 0])
        delta = st["r"].reshape(-1)[rows] + self.gamma * q_next - q_cur
        if valid is not None:
            delta = torch.where(valid, delta, 0.0)
        e = self._rows_of(st, rows)
        e[torch.arange(rows.numel(), device=rows.device), sa] = 1.0  # replacing trace
        new_q = q.index_add(0, run, self.alpha * delta.unsqueeze(-1) * e)  # deltas all from the old Q
        td = torch.zeros(R, dtype=self.dtype, device=q.device).index_add(0, run, delta.abs())
        return new_q.view_as(q0), td

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        """The fitted elements' traces: the replacing trace, then the trace rule's decay."""
        m = self._fitting(st, run_mask)
        sa, cont = st["s"] * self.n_actions + st["a"], ~st["absorbing"]
        if self.trace_rule == "reference":
            factor = torch.where(st["a"] == st["a_star"], self._decay, torch.zeros_like(self._decay))
            factor = torch.where(cont, factor, torch.ones_like(factor))
        else:
            factor = torch.ones(m.shape, dtype=self.dtype, device=m.device)
        if self.layout.fixed:
            self._replace_fixed(st, m.reshape(-1), sa.reshape(-1))
            self._scale_fixed(st, m.reshape(-1), factor.reshape(-1))
        else:
            rows = m.reshape(-1).nonzero().squeeze(-1)
            if rows.numel():
                traces = self._trace_rows(st)
                e = traces.index_select(0, rows)
                e[torch.arange(rows.numel(), device=rows.device), sa.reshape(-1)[rows]] = 1.0
                traces.index_copy_(0, rows, e * factor.reshape(-1)[rows].unsqueeze(-1))
        if self.trace_rule == "watkins":
            st["decay_pending"] = st["decay_pending"] | (m & cont)
        st["has"] = st["has"] & ~m

    def _replace_fixed(self, st: dict, write: Tensor, sa: Tensor) -> None:
        """Fixed layout: the trace entry ``sa [n]`` of the elements in ``write [n]`` becomes 1
        (in place; the others write zeros into the spare row)."""
        n = write.numel()
        row = torch.where(write, torch.arange(n), n)
        col = torch.where(write, sa, 0)
        st["T"].index_put_((row, col), torch.where(write, 1.0 / st["c"], 0.0))
        st["tag"].index_put_((row, col), torch.where(write, st["gen"], 0))

    def clear_s(self, st: dict, runs: Tensor) -> None:
        el = runs.reshape(self.runs, 1).to(st["has"].device).expand_as(st["has"])
        for k in ELEMENT_KEYS:
            st[k] = st[k].masked_fill(el, 0)
        self._reset_traces(st, el)


def _fit_rows(update, m: Tensor) -> tuple[Tensor, Tensor]:  # noqa: ANN001
    """``update(rows, valid)`` on the fitting elements ``m [n]`` only: at most :data:`FEW_ROWS`,
    at most :data:`MORE_ROWS` or all of them (a fixed-size gather each; the filler rows do not
    count). Eagerly a host branch, compiled a cond."""
    n = m.numel()

    def gather(k: int):  # noqa: ANN202
        def branch(m: Tensor) -> tuple[Tensor, Tensor]:
            pick, rows = pick_rows(m, k, n)
            new_q, td = update(rows, pick < n)
            return new_q.contiguous(), td.contiguous()
        return branch

    def every(m: Tensor) -> tuple[Tensor, Tensor]:
        new_q, td = update(torch.arange(n), m)
        return new_q.contiguous(), td.contiguous()

    few, more = (gather(min(k, n)) for k in (FEW_ROWS, MORE_ROWS))
    count = m.sum()

    def many(m: Tensor) -> tuple[Tensor, Tensor]:
        return run_if(count > MORE_ROWS, every, more, (m,))

    return run_if(count > FEW_ROWS, many, few, (m,))
