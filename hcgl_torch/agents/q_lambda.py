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
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import as_mask, transition_reward
from hcgl_torch.agents.policies import EpsilonGreedy
from hcgl_torch.rng import RunRNG

TRACE_RULES = ("reference", "watkins")


def _index(x: Tensor) -> Tensor:
    """Integer index ``[R, E]`` from ``[R, E, 1]`` (int, or float holding an integer)."""
    x = x[..., 0]
    return x.long() if not torch.is_floating_point(x) else torch.round(x).long()


class QLambda(Agent):
    """Tabular Q(lambda).

    :param n_states: number of states S.
    :param n_actions: number of actions A.
    :param alpha: learning rate (constant).
    :param lambda_: trace decay.
    :param runs: R, number of independent runs.
    :param gamma: discount.
    :param epsilon: exploration probability (float or ``[R]``); settable via ``agent.epsilon``.
    :param trace_rule: ``"reference"`` (default, the original) or ``"watkins"``.
    :param q_init: initial value of every Q entry.
    :param dtype: dtype of Q, traces and returned actions (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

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
        q_init: float = 0.0,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(runs, gamma)
        if trace_rule not in TRACE_RULES:
            raise ValueError(f"QLambda: trace_rule must be one of {TRACE_RULES}, got {trace_rule!r}")
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.alpha, self.lambda_ = float(alpha), float(lambda_)
        self.trace_rule = trace_rule
        self.dtype_given, self.dtype = dtype, dtype or torch.float32
        self.policy = EpsilonGreedy(epsilon)
        self.q_init = float(q_init)
        self._rebuild(self.dtype)

    @property
    def epsilon(self) -> float | Tensor:
        """Exploration probability of the epsilon-greedy policy (float or ``[R]``)."""
        return self.policy.epsilon

    @epsilon.setter
    def epsilon(self, value: float | Tensor) -> None:
        self.policy.epsilon = value

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        q = torch.full((self.runs, self.n_states, self.n_actions), self.q_init, dtype=dtype)
        self.q = nn.Parameter(q, requires_grad=False)

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        super().setup(obs_dim, action_dim, envs, rng)
        if obs_dim != 1 or action_dim != 1:
            raise ValueError("QLambda: observations and actions are single indices ([R, E, 1])")
        R, E, dev = self.runs, envs, self.q.device
        self.traces = torch.zeros(R, E, self.n_states, self.n_actions, dtype=self.dtype, device=dev)
        self._decay_pending = torch.zeros(R, E, dtype=torch.bool, device=dev)
        self._decay = torch.tensor(self.gamma * self.lambda_, dtype=self.dtype, device=dev)
        self.clear()

    def clear(self, runs: Tensor | None = None) -> None:
        if self.envs is None:
            return
        if runs is not None:  # those runs' pending transitions and traces only
            el = runs.reshape(self.runs, 1).to(self._has.device).expand_as(self._has)
            for buf in (self._has, self._s, self._a, self._r, self._s_next, self._absorbing, self._decay_pending):
                buf.masked_fill_(el, 0)
            self.traces.masked_fill_(el.reshape(*el.shape, 1, 1), 0.0)
            return
        R, E, dev = self.runs, self.envs, self.q.device
        self._has = torch.zeros(R, E, dtype=torch.bool, device=dev)
        self._s = torch.zeros(R, E, dtype=torch.int64, device=dev)
        self._a = torch.zeros(R, E, dtype=torch.int64, device=dev)
        self._r = torch.zeros(R, E, dtype=self.dtype, device=dev)
        self._s_next = torch.zeros(R, E, dtype=torch.int64, device=dev)
        self._absorbing = torch.zeros(R, E, dtype=torch.bool, device=dev)
        self.traces.zero_()
        self._decay_pending.zero_()

    # ------------------------------------------------------------------ protocol
    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        mask = as_mask(mask, self.runs, self.envs)
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        if rows.numel():
            self._trace_rows().index_fill_(0, rows, 0.0)
        self._decay_pending = self._decay_pending & ~mask

    def _trace_rows(self) -> Tensor:
        """The traces as ``[R * E, S * A]`` (a view): per-cycle updates touch only the rows
        of the few elements whose option ended, never the whole ``[R, E, S, A]`` array."""
        return self.traces.view(self.runs * self.envs, self.n_states * self.n_actions)

    def _values(self, s: Tensor) -> Tensor:
        """``Q[r, s[r, e], :]`` ``[R, E, A]``."""
        return torch.gather(self.q.detach(), 1, s.unsqueeze(-1).expand(*s.shape, self.n_actions))

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        s = _index(obs).to(self.q.device)
        q = self._values(s)
        eps = 0.0 if self.deterministic else None
        active = None if mask is None else RunRNG.active_from(mask, self.runs)
        a = self.policy.sample(q, self.rng, eps, active).to(self.q.device)
        rows = self._decay_pending.reshape(-1).nonzero().squeeze(-1)
        if rows.numel():  # Watkins: the next action decides the decay
            greedy = torch.gather(q, -1, a.unsqueeze(-1))[..., 0] == q.max(-1).values
            factor = torch.where(greedy, self._decay, torch.zeros_like(self._decay)).reshape(-1)[rows]
            traces = self._trace_rows()
            traces.index_copy_(0, rows, traces.index_select(0, rows) * factor.unsqueeze(-1))
            self._decay_pending = torch.zeros_like(self._decay_pending)
        return a.to(self.dtype).unsqueeze(-1)

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        R, E = self.runs, self.envs
        mask = as_mask(mask, R, E).to(self.q.device)
        self._s = torch.where(mask, _index(transition["observation"]).to(self.q.device), self._s)
        self._a = torch.where(mask, _index(transition["action"]).to(self.q.device), self._a)
        self._r = torch.where(mask, transition_reward(transition, R, E).to(self.dtype), self._r)
        self._s_next = torch.where(
            mask, _index(transition["next_observation"]).to(self.q.device), self._s_next
        )
        self._absorbing = torch.where(mask, as_mask(transition["absorbing"], R, E), self._absorbing)
        self._has = self._has | mask

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        R, E, A = self.runs, self.envs, self.n_actions
        m = self._has & run_mask.reshape(R, 1).to(torch.bool).to(self.q.device)
        n = m.sum(1)
        td = torch.zeros(R, dtype=self.dtype, device=self.q.device)
        rows = m.reshape(-1).nonzero().squeeze(-1)  # elements holding a transition
        if rows.numel():
            run = torch.div(rows, E, rounding_mode="floor")
            s, a = self._s.reshape(-1)[rows], self._a.reshape(-1)[rows]
            s_next, absorbing = self._s_next.reshape(-1)[rows], self._absorbing.reshape(-1)[rows]
            q = self.q.data.view(R, -1)  # [R, S * A]
            sa = s * A + a
            q_cur = q[run, sa]
            q_next_all = self.q.data[run, s_next]  # [n, A]
            a_star = q_next_all.argmax(-1)
            q_next = torch.where(absorbing, 0.0, q_next_all.gather(-1, a_star.unsqueeze(-1))[..., 0])
            delta = self._r.reshape(-1)[rows] + self.gamma * q_next - q_cur
            traces = self._trace_rows()
            e = traces.index_select(0, rows)
            e[torch.arange(rows.numel(), device=rows.device), sa] = 1.0  # replacing trace
            q.index_add_(0, run, self.alpha * delta.unsqueeze(-1) * e)  # deltas all from the old Q
            cont = ~absorbing
            if self.trace_rule == "reference":
                factor = torch.where(a == a_star, self._decay, torch.zeros_like(self._decay))
                e = e * torch.where(cont, factor, torch.ones_like(factor)).unsqueeze(-1)
            else:
                self._decay_pending.view(-1)[rows] = self._decay_pending.view(-1)[rows] | cont
            traces.index_copy_(0, rows, e)
            td.index_add_(0, run, delta.abs())
        self._has = self._has & ~m
        td = td / n.clamp_min(1).to(self.dtype)
        return {"td_error": td, "transitions": n.to(self.dtype)}
