"""REINFORCE with the optimal componentwise baseline (Williams 1992, as MushroomRL defines it).

For segment i of a run's batch (a sub-episode, or the part of one between fits) with its
steps t counted from the segment start::

    S_i  = sum_t grad log pi(a_it | s_it)      the segment's score (d numbers)
    J_i  = sum_t gamma^t r_it                  its discounted return
    b    = sum_i S_i^2 J_i / sum_i S_i^2       componentwise; non-finite -> 0
    grad = (1/N) sum_i S_i (J_i - b)           N segments in the batch

and the step rule moves the policy's ``[W, std]`` by ``step(grad)``. As in GPOMDP, t counts
the agent's stored steps: an action held for several env steps (``duration``) is one step.

Segments follow GPOMDP's rules: a sub-episode still in flight at a fit (E > 1 elements, or
fits on step counts) is by default not cut (``fit_partial=False``): it keeps its score and
return and counts, whole, in the batch in which it ends. ``fit_partial=True`` cuts it: the
head is a segment of this batch and the rest a fresh segment (score, return and discount
restart). With one element and fits on episode counts (the paper's settings) nothing is in
flight at a fit. A sub-episode restarted before it ended (``start_episode`` on an element
with stored steps) still counts as a segment.

Memory: per element the running ``S`` and ``J``; per run its batch's ``(S_i, J_i)``, ``d + 1``
numbers per segment (slots grown by doubling). A fit reads only the fitting runs' slots,
and its reductions run in float64 (``J`` is accumulated in float64 in every dtype).

:class:`EpisodicPolicyGradient` is the bookkeeping shared with eNAC
(:mod:`hcgl_torch.agents.enac`): an estimator of the segment scores and returns is all a
subclass writes.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import as_mask, grow_slots, transition_reward
from hcgl_torch.agents.policies import DiagonalGaussianPolicy
from hcgl_torch.agents.steps import StepRule, as_step
from hcgl_torch.rng import RunRNG

F64 = torch.float64


class EpisodicPolicyGradient(Agent):
    """A likelihood-ratio policy gradient from whole segments ``(S_i, J_i)``: the base of
    :class:`REINFORCE` and :class:`~hcgl_torch.agents.enac.ENAC`.

    Subclasses define :meth:`estimate`; this class keeps the segments and applies the step.

    :param policy: the Gaussian policy whose ``[W, std]`` is learned.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: cut in-flight segments at a fit (see :mod:`hcgl_torch.agents.reinforce`).
    :param dtype: dtype of the parameters and scores (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("observation", "action", "reward", "last")

    def __init__(
        self,
        policy: DiagonalGaussianPolicy,
        step: StepRule | float,
        *,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(runs, gamma)
        self.dtype_given = dtype
        self.dtype = dtype or torch.float32
        policy.build(self.runs, self.dtype)
        self.policy = policy
        self.step = as_step(step)
        self.fit_partial = bool(fit_partial)
        self._cap = 0  # segment slots per run; 0: not set up

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        super().setup(obs_dim, action_dim, envs, rng)
        if action_dim != self.policy.action_dim:
            raise ValueError(f"{type(self).__name__}: action_dim {action_dim} != policy's {self.policy.action_dim}")
        R, E, d, dev = self.runs, envs, self.policy.n_params, self.policy.weights.device
        self._score = torch.zeros(R, E, d, dtype=self.dtype, device=dev)  # S of each element's segment
        self._ret = torch.zeros(R, E, dtype=F64, device=dev)  # J so far
        self._disc = torch.ones(R, E, dtype=F64, device=dev)  # gamma^t of the next step
        self._steps = torch.zeros(R, E, dtype=torch.int64, device=dev)  # steps stored in the segment
        self._cap = max(8, 2 * E)
        self._seg_score = torch.zeros(R, self._cap, d, dtype=self.dtype, device=dev)
        self._seg_j = torch.zeros(R, self._cap, dtype=F64, device=dev)
        self._count = torch.zeros(R, dtype=torch.int64, device=dev)  # segments in each run's batch

    def clear(self, runs: Tensor | None = None) -> None:
        if not self._cap:
            return
        if runs is None:
            runs = torch.ones(self.runs, dtype=torch.bool, device=self._count.device)
        runs = runs.reshape(self.runs).to(torch.bool).to(self._count.device)
        self._count.masked_fill_(runs, 0)
        self._restart(runs.unsqueeze(1).expand_as(self._steps))

    # ------------------------------------------------------------------ protocol
    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        active = None if mask is None else RunRNG.active_from(mask, self.runs)
        return self.policy.sample(obs, self.rng, self.deterministic, active)

    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        mask = as_mask(mask, self.runs, self.envs)
        self._close(mask & (self._steps > 0))

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        R, E = self.runs, self.envs
        mask = as_mask(mask, R, E)
        # grad log pi only for the elements that stored (few of them, under a gating alarm)
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        if rows.numel() == 0:
            return
        pick = lambda key: transition[key].reshape(R * E, 1, -1).index_select(0, rows)  # noqa: E731
        run = torch.div(rows, E, rounding_mode="floor")
        g = self.policy.grad_log_prob(pick("observation"), pick("action"), runs=run)[:, 0]
        self._score.view(R * E, -1).index_add_(0, rows, g.to(self.dtype))
        r = transition_reward(transition, R, E).to(F64)
        self._ret = torch.where(mask, self._ret + self._disc * r, self._ret)
        self._disc = torch.where(mask, self._disc * self.gamma, self._disc)
        self._steps = self._steps + mask.to(torch.int64)
        self._close(mask & as_mask(transition["last"], R, E))

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        """Step the runs in ``run_mask`` that hold a segment, then forget their batches.

        Diagnostics ``[R]``: ``episodes`` (segments in the batch, 0 for runs not in the mask),
        ``grad_norm`` and ``J_mean`` (NaN for runs that did not update)."""
        R = self.runs
        run_mask = run_mask.reshape(R).to(torch.bool).to(self._count.device)
        if self.fit_partial:
            self._close(run_mask.unsqueeze(1) & (self._steps > 0))
        n = self._count.to(F64)
        do = run_mask & (self._count > 0)
        rows = do.nonzero().squeeze(-1)  # one host sync; only these runs' slots are read
        grad = torch.zeros(R, self.policy.n_params, dtype=F64, device=n.device)
        j_mean = torch.full((R,), torch.nan, dtype=F64, device=n.device)
        for group, score, ret in self._batches(rows):
            runs = rows.index_select(0, group)
            grad.index_copy_(0, runs, self.estimate(score, ret))
            j_mean.index_copy_(0, runs, ret.mean(1))
        grad = grad.to(self.dtype)
        self.policy.set_flat(self.policy.get_flat() + self.step(grad), do)
        nan = torch.full_like(j_mean, torch.nan)
        info = {"episodes": torch.where(run_mask, n, torch.zeros_like(n)),
                "grad_norm": torch.where(do, grad.to(F64).norm(dim=-1), nan), "J_mean": j_mean}
        self._count.masked_fill_(run_mask, 0)
        return info

    def gradient(self, runs: Tensor | None = None) -> Tensor:
        """The estimate of the segments ended so far ``[R, d]`` (float64, zero for a run
        without one), without closing in-flight segments or stepping.

        :param runs: optional run indices ``[n]``; the estimate of those runs only, ``[n, d]``.
        """
        if runs is None:
            runs = torch.arange(self.runs, device=self._count.device)
        out = torch.zeros(runs.numel(), self.policy.n_params, dtype=F64, device=runs.device)
        for group, score, ret in self._batches(runs):
            out[group] = self.estimate(score, ret)
        return out

    def estimate(self, score: Tensor, ret: Tensor) -> Tensor:  # pragma: no cover - abstract
        """The update direction ``[k, d]`` (float64) of k runs from the scores ``score [k, N, d]``
        and returns ``ret [k, N]`` (float64) of their N segments each (N >= 1)."""
        raise NotImplementedError

    def parameter_norm(self) -> Tensor:
        return self.policy.get_flat().norm(dim=-1)

    # ------------------------------------------------------------------ helpers
    def _batches(self, rows: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
        """The segments of the runs ``rows`` with at least one, as ``(group, score, ret)`` per
        segment count N: ``group`` the positions in ``rows`` of the runs with N segments,
        ``score [k, N, d]`` and ``ret [k, N]`` in float64. Never padded, so a run's numbers
        are those it would get alone (one count with E = 1 and fits on episode counts)."""
        n = self._count.index_select(0, rows)
        out = []
        for count in n.unique().tolist():
            if count:
                group = (n == count).nonzero().squeeze(-1)
                runs = rows.index_select(0, group)
                out.append((group, self._seg_score.index_select(0, runs)[:, :count].to(F64),
                            self._seg_j.index_select(0, runs)[:, :count]))
        return out

    def _close(self, end: Tensor) -> None:
        """Append the segments of the elements in ``end [R, E]`` to their runs' batches and
        restart them (several elements of a run take consecutive slots, lowest index first)."""
        r_idx, e_idx = end.nonzero(as_tuple=True)
        if r_idx.numel() == 0:
            return
        slot = (self._count.unsqueeze(1) + end.to(torch.int64).cumsum(1) - 1)[r_idx, e_idx]
        need = int(slot.max()) + 1
        if need > self._cap:
            extra = max(need, 2 * self._cap) - self._cap
            self._seg_score, self._seg_j = grow_slots(self._seg_score, extra), grow_slots(self._seg_j, extra)
            self._cap += extra
        self._seg_score[r_idx, slot] = self._score[r_idx, e_idx]
        self._seg_j[r_idx, slot] = self._ret[r_idx, e_idx]
        self._count = self._count + end.sum(1)
        self._restart(end)

    def _restart(self, mask: Tensor) -> None:
        """Start the segments of the elements in ``mask [R, E]`` afresh."""
        self._score.masked_fill_(mask.unsqueeze(-1), 0.0)
        self._ret.masked_fill_(mask, 0.0)
        self._disc.masked_fill_(mask, 1.0)
        self._steps.masked_fill_(mask, 0)


class REINFORCE(EpisodicPolicyGradient):
    """REINFORCE with the optimal componentwise baseline and a step rule on ``[W, std]``.

    ``b = sum_i S_i^2 J_i / sum_i S_i^2``, ``grad = mean_i S_i (J_i - b)``
    (:mod:`hcgl_torch.agents.reinforce` has the segment rules).

    :param policy: the Gaussian policy whose ``[W, std]`` is learned.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: cut in-flight segments at a fit.
    :param dtype: dtype of the parameters and scores (default: the environment's).

    Examples:
        >>> import torch
        >>> from hcgl_torch.agents import REINFORCE, DiagonalGaussianPolicy, Identity
        >>> agent = REINFORCE(DiagonalGaussianPolicy(Identity(1), std_init=0.5), 0.01, runs=2, gamma=0.99)
        >>> agent.policy.get_flat().shape  # [R, d]: one weight and one std per run
        torch.Size([2, 2])
    """

    def estimate(self, score: Tensor, ret: Tensor) -> Tensor:
        s2 = score.square()
        j = ret.unsqueeze(-1)
        baseline = (s2 * j).sum(1) / s2.sum(1)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        return (score * (j - baseline.unsqueeze(1))).mean(1)
