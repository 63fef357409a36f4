"""Episodic black-box agents: search a distribution over policy parameters (PGPE, REPS, RWR).

At each sub-episode start an element draws ``theta ~ distribution`` (``theta = mu`` when
``deterministic``) and acts with ``policy.act_with(theta, obs)`` until its sub-episode ends;
its discounted return ``J`` (the agent's ``gamma``, discount restarting at each sub-episode)
is then appended with ``theta`` to the run's buffer. :meth:`BlackBoxAgent.fit` updates the
distribution of each masked run from that run's pairs ``(theta_i, J_i)``.

Buffers are fixed-capacity ``[R, capacity, ...]`` with per-run counts (grown by doubling).
A fit gathers only the fitting runs' rows, up to their largest count, so runs with different
numbers of stored episodes share one batched update (empty slots get zero weight) and its
cost does not grow with R or with another run's backlog.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution
from hcgl_torch.agents.policies import ParametricPolicy
from hcgl_torch.rng import RunRNG


def as_mask(mask: Tensor, runs: int, envs: int) -> Tensor:
    """A bool ``[R, E]`` mask (accepts ``[R, E, 1]``)."""
    return mask.reshape(runs, envs).to(torch.bool)


def transition_reward(transition: TensorDict, runs: int, envs: int) -> Tensor:
    """The reward of a transition as ``[R, E]`` (accepts ``[R, E]`` or ``[R, E, 1]``)."""
    return transition["reward"].reshape(runs, envs)


class BlackBoxAgent(Agent):
    """Shared base of PGPE, REPS and RWR.

    :param policy: a :class:`~hcgl_torch.agents.policies.ParametricPolicy` (``act_with`` binds theta).
    :param distribution: search distribution with ``dim == policy.n_params``.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: at a fit, an in-flight sub-episode with at least one stored step is
        included as a segment ``(theta, J so far)`` and continues as a fresh segment (``J``
        and its discount restart), as the original's ``compute_J`` treats the dataset's trailing
        partial episode (it matters only for fits triggered by step counts). ``False``
        (default): in-flight sub-episodes finish and go to the next batch. With E > 1
        parallel elements and episode-count fits, cutting them would add the truncated
        returns of every other element to each batch as if they were whole episodes.
    :param dtype: dtype of the parameters (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("reward", "last")  # a black-box learner needs only each episode's return
    #: keep, per sample, the distribution parameters it was drawn from (``_buf_origin``), for
    #: updates that need the sampling density (with E > 1 a sample may finish after a fit)
    records_origin = False

    def __init__(
        self,
        policy: ParametricPolicy,
        distribution: GaussianDiagonalDistribution,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(runs, gamma)
        if distribution.dim != policy.n_params:
            raise ValueError(
                f"{type(self).__name__}: distribution dim {distribution.dim} "
                f"!= policy params {policy.n_params}"
            )
        self.dtype_given, dtype = dtype, dtype or torch.float32
        policy.build(self.runs, dtype)
        distribution.build(self.runs, dtype)
        self.policy = policy
        self.distribution = distribution
        self.fit_partial = bool(fit_partial)
        self.dtype = dtype
        self._capacity = 0

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)
        self.distribution.build(self.runs, dtype)

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        super().setup(obs_dim, action_dim, envs, rng)
        if action_dim != self.policy.action_dim:
            raise ValueError(
                f"{type(self).__name__}: action_dim {action_dim} != policy's {self.policy.action_dim}"
            )
        dev = self.distribution.mu.device
        R, E, d = self.runs, envs, self.distribution.dim
        self.theta = self.distribution.mu.detach().unsqueeze(1).expand(R, E, d).clone()
        self._ret = torch.zeros(R, E, dtype=torch.float64, device=dev)
        self._disc = torch.ones(R, E, dtype=torch.float64, device=dev)
        self._steps = torch.zeros(R, E, dtype=torch.int64, device=dev)
        self._capacity = max(8, 2 * E)
        self._buf_theta = torch.zeros(R, self._capacity, d, dtype=self.dtype, device=dev)
        self._buf_j = torch.zeros(R, self._capacity, dtype=torch.float64, device=dev)
        if self.records_origin:
            flat = self.distribution.get_flat().detach()
            self._origin = flat.unsqueeze(1).expand(R, E, flat.shape[-1]).clone()
            self._buf_origin = torch.zeros(R, self._capacity, flat.shape[-1], dtype=flat.dtype, device=dev)
        self._count = torch.zeros(R, dtype=torch.int64, device=dev)

    # ------------------------------------------------------------------ protocol
    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        mask = as_mask(mask, self.runs, self.envs)
        if not bool(mask.any()):
            return  # nobody starts: no run would draw (its counter would not advance)
        if self.deterministic:
            new = self.distribution.mu.detach().unsqueeze(1).expand_as(self.theta)
        else:
            new = self.distribution.sample(self.rng, self.envs, RunRNG.active_from(mask, self.runs))
        self.theta = torch.where(mask.unsqueeze(-1), new.to(self.theta.dtype), self.theta)
        if self.records_origin:
            flat = self.distribution.get_flat().detach().unsqueeze(1)
            self._origin = torch.where(mask.unsqueeze(-1), flat.to(self._origin.dtype), self._origin)
        self._restart(mask)

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        return self.policy.act_with(self.theta, obs)

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        mask = as_mask(mask, self.runs, self.envs)
        r = transition_reward(transition, self.runs, self.envs).to(torch.float64)
        self._ret = torch.where(mask, self._ret + self._disc * r, self._ret)
        if self.gamma != 1.0:  # an undiscounted return keeps disc = 1
            self._disc = torch.where(mask, self._disc * self.gamma, self._disc)
        self._steps = self._steps + mask.to(torch.int64)
        end = mask & as_mask(transition["last"], self.runs, self.envs)
        if bool(end.any()):
            self._append(end)
            self._restart(end)

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        """Update the runs in ``run_mask`` that stored an episode. Diagnostics are ``[R]``: NaN
        for runs that did not update (only ``episodes`` when none did)."""
        run_mask = run_mask.reshape(self.runs).to(torch.bool)
        if self.fit_partial:
            partial = (self._steps > 0) & run_mask.unsqueeze(1)
            self._append(partial)
            self._restart(partial)
        n = self._count
        do = run_mask & (n > 0)
        rows = do.nonzero().squeeze(1)  # one host sync; a fit touches only these runs' used slots
        info = {}
        if rows.numel():
            n_rows = n[rows]
            used = int(n_rows.max())
            valid = torch.arange(used, device=n.device).unsqueeze(0) < n_rows.unsqueeze(1)
            j = self._buf_j[rows, :used]
            j_max = torch.where(valid, j, torch.full_like(j, -torch.inf)).max(1).values
            sub = self._update(rows, self._buf_theta[rows, :used], j, j_max, valid)
            sub["J_mean"] = torch.where(valid, j, torch.zeros_like(j)).sum(1) / n_rows.to(torch.float64)
            for key, value in sub.items():
                info[key] = value.new_full((self.runs,), torch.nan).index_copy(0, rows, value)
        n_f = n.to(torch.float64)
        info["episodes"] = torch.where(run_mask, n_f, torch.zeros_like(n_f))
        self._count = torch.where(run_mask, torch.zeros_like(self._count), self._count)
        return info

    def clear(self, runs: Tensor | None = None) -> None:
        if self._capacity:
            if runs is None:
                self._count.zero_()
                self._restart(torch.ones_like(self._steps, dtype=torch.bool))
                return
            runs = runs.reshape(self.runs).to(self._count.device)
            self._count.masked_fill_(runs, 0)
            self._restart(runs.unsqueeze(1).expand_as(self._steps))

    def parameter_norm(self) -> Tensor:
        return self.distribution.get_flat().norm(dim=-1)

    # ------------------------------------------------------------------ to override
    def _update(self, rows: Tensor, theta: Tensor, j: Tensor, j_max: Tensor, valid: Tensor) -> dict[str, Tensor]:
        """Update the distribution of the runs ``rows [k]`` from their samples ``theta [k, C, d]``
        and returns ``j [k, C]`` (float64; ``j_max [k]`` the max over the ``valid [k, C]``
        slots; every row has at least one). Returns diagnostics ``[k]``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def _restart(self, mask: Tensor) -> None:
        self._ret = self._ret.masked_fill(mask, 0.0)
        self._disc = self._disc.masked_fill(mask, 1.0)
        self._steps = self._steps.masked_fill(mask, 0)

    def _append(self, end: Tensor) -> None:
        """Append ``(theta, J)`` of the elements in ``end [R, E]`` to their runs' buffers."""
        k = end.sum(1)
        need = int((self._count + k).max())
        if need > self._capacity:
            new_cap = self._capacity
            while new_cap < need:
                new_cap *= 2
            pad = new_cap - self._capacity
            self._buf_theta = grow_slots(self._buf_theta, pad)
            self._buf_j = grow_slots(self._buf_j, pad)
            if self.records_origin:
                self._buf_origin = grow_slots(self._buf_origin, pad)
            self._capacity = new_cap
        pos = self._count.unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
        r_idx, e_idx = end.nonzero(as_tuple=True)
        p = pos[r_idx, e_idx]
        self._buf_theta[r_idx, p] = self.theta[r_idx, e_idx].to(self._buf_theta.dtype)
        self._buf_j[r_idx, p] = self._ret[r_idx, e_idx]
        if self.records_origin:
            self._buf_origin[r_idx, p] = self._origin[r_idx, e_idx]
        self._count = self._count + k


def grow_slots(buf: Tensor, extra: int) -> Tensor:
    """``buf [R, C, ...]`` with ``extra`` zero slots appended along dim 1."""
    return torch.cat([buf, buf.new_zeros(buf.shape[0], extra, *buf.shape[2:])], 1)


def masked_mean(x: Tensor, valid: Tensor) -> Tensor:
    """Mean over dim 1 of ``x [R, C, ...]`` restricted to ``valid [R, C]`` slots."""
    v = valid.reshape(*valid.shape, *([1] * (x.dim() - 2)))
    n = valid.sum(1).to(x.dtype).reshape(-1, *([1] * (x.dim() - 2)))
    return torch.where(v, x, torch.zeros_like(x)).sum(1) / n
