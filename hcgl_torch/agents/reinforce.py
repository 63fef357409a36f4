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
numbers per segment, in the segment slots of :class:`~hcgl_torch.agents.episodic.EpisodicAgent`.
A fit reads only the fitting runs' slots on the Runner (grouped by segment count, never
padded: a run's numbers are those it gets alone); in the fixed layout, without a host sync,
the fitting runs' rows where at most :data:`~hcgl_torch.agents.state.FIT_ROWS` fit, every
run's otherwise, the unused slots zero. Its reductions run in float64 (``J`` is accumulated
in float64 in every dtype).

:class:`EpisodicPolicyGradient` is the bookkeeping shared with eNAC
(:mod:`hcgl_torch.agents.enac`): an estimator of the segment scores and returns is all a
subclass writes, and it runs on every engine (``Runner(compile=None | "eager" | "dynamo" |
"aot")``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.episodic import F64, EpisodicAgent
from hcgl_torch.agents.policies import DiagonalGaussianPolicy, LearnsGaussianPolicy
from hcgl_torch.agents.state import fit_rows
from hcgl_torch.agents.step_sums import elements
from hcgl_torch.agents.steps import StepRule, as_step, stepped
from hcgl_torch.rng import RunRNG


class EpisodicPolicyGradient(LearnsGaussianPolicy, EpisodicAgent):
    """A likelihood-ratio policy gradient from whole segments ``(S_i, J_i)``: the base of
    :class:`REINFORCE` and :class:`~hcgl_torch.agents.enac.ENAC`.

    Subclasses define :meth:`estimate`; this class keeps the segments and applies the step.
    Its statistics (``st``): per element the running ``score [R E, d]`` and those of
    :class:`~hcgl_torch.agents.episodic.EpisodicAgent` (``_ret``, ``_disc``, ``_steps``); per run
    ``_count`` and the batch's ``_buf_score`` and ``_buf_j`` (slots of the
    :class:`~hcgl_torch.agents.state.Layout`).

    :param policy: the Gaussian policy whose ``[W, std]`` is learned.
    :param step: step rule, or a float ``eps`` for :class:`~hcgl_torch.agents.steps.AdaptiveStep`.
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: cut in-flight segments at a fit (see :mod:`hcgl_torch.agents.reinforce`;
        the Runner only).
    :param dtype: dtype of the parameters and scores (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("observation", "action", "reward", "last")
    slot_keys = ("_buf_score", "_buf_j")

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
        super().__init__(policy, runs, gamma, fit_partial, dtype)
        self._rebuild(self.dtype)
        self.step = as_step(step)

    # ------------------------------------------------------------------ set-up
    def segment_state(self, envs: int, cap: int) -> dict[str, Tensor]:
        R, d, dev = self.runs, self.policy.n_params, self.policy.weights.device
        return {"score": torch.zeros(R * envs, d, dtype=self.dtype, device=dev),  # S of each element's segment
                "_buf_score": torch.zeros(R, cap, d, dtype=self.dtype, device=dev)}

    def segment_values(self, st: dict) -> dict[str, Tensor]:
        return {"_buf_score": st["score"].reshape(self.runs, self.envs, -1), "_buf_j": st["_ret"]}

    # ------------------------------------------------------------------ the agent, over st
    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._end(st, mask & (st["_steps"] > 0))  # a segment restarted before it ended still counts

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        return self.policy.sample(obs, rng, self.deterministic, mask.any(1), weights=st["W"], std=st["std"])

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        # grad log pi only for the elements that stored on the Runner (few of them, under a gating alarm)
        at = elements(self.layout, mask)
        if at.empty:
            return
        g = self.policy.grad_log_prob(at.take(tr["observation"]), at.take(tr["action"]), runs=at.runs,
                                      weights=st["W"], std=st["std"]).reshape(-1, self.policy.n_params)
        at.put(st, "score", at.get(st["score"]) + g.to(self.dtype))
        super().store_s(st, tr, mask)

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """Step the runs in ``run_mask`` that hold a segment. Diagnostics (the growing layout)
        ``[R]``: ``episodes`` (segments in the batch, 0 for runs not in the mask), ``grad_norm``
        and ``J_mean`` (NaN for runs that did not update)."""
        R, do = self.runs, run_mask & (st["_count"] > 0)
        grad, j_mean = self._gradient_fixed(st, do) if self.layout.fixed else self._gradient_rows(st, do)
        grad = grad.to(self.dtype)
        out = stepped({"W": st["W"], "std": st["std"]}, self.step(grad), do)
        if not self.layout.fixed:
            n, nan = st["_count"].to(F64), torch.full((R,), torch.nan, dtype=F64)
            out.update({"info/episodes": torch.where(run_mask, n, torch.zeros_like(n)),
                        "info/grad_norm": torch.where(do, grad.to(F64).norm(dim=-1), nan), "info/J_mean": j_mean})
        return out

    def gradient(self) -> Tensor:
        """The estimate of the segments ended so far ``[R, d]`` (float64, zero for a run
        without one), without closing in-flight segments or stepping."""
        return self._gradient_rows(self.state, self.state["_count"] > 0)[0]

    def estimate(self, score: Tensor, ret: Tensor, valid: Tensor | None = None) -> Tensor:  # pragma: no cover
        """The update direction ``[k, d]`` (float64) of k runs from the scores ``score [k, N, d]``
        and returns ``ret [k, N]`` (float64) of their segments. ``valid [k, N]``: the slots
        that hold one, the others zero (``None``: every slot; the Runner's batches are never
        padded). Every run given has a segment."""
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def _gradient_rows(self, st: dict, do: Tensor) -> tuple[Tensor, Tensor]:
        """Growing layout: the estimate ``[R, d]`` of the runs in ``do`` (zero elsewhere) and their
        mean return ``[R]`` (NaN elsewhere), on their used slots alone (one host sync), the runs
        with the same segment count N as one batch ``[k, N, ...]``: never padded, so a run's
        numbers are those it would get alone (one count with E = 1 and fits on episode counts)."""
        rows = do.nonzero().squeeze(-1)
        n = st["_count"].index_select(0, rows)
        grad = torch.zeros(self.runs, self.policy.n_params, dtype=F64)
        j_mean = torch.full((self.runs,), torch.nan, dtype=F64)
        for count in n.unique().tolist():
            runs = rows.index_select(0, (n == count).nonzero().squeeze(-1))
            ret = st["_buf_j"].index_select(0, runs)[:, :count]
            grad.index_copy_(0, runs, self.estimate(st["_buf_score"].index_select(0, runs)[:, :count].to(F64), ret))
            j_mean.index_copy_(0, runs, ret.mean(1))
        return grad, j_mean

    def _gradient_fixed(self, st: dict, do: Tensor) -> tuple[Tensor, None]:
        """Fixed layout, no host sync: the estimate on the ``N + 1`` slots (the unused ones zero)
        of the fitting runs' rows alone where few fit (:func:`~hcgl_torch.agents.state.fit_rows`)."""
        layout = self.layout
        reads = {key: layout.slots_of(st[key]) for key in self.slot_keys} | {"_count": st["_count"]}

        def rows_of(sub: dict, do: Tensor) -> dict[str, Tensor]:
            valid = layout.valid(sub["_count"], do)
            score = torch.where(valid.unsqueeze(-1), sub["_buf_score"].to(F64), 0.0)
            grad = self.estimate(score, torch.where(valid, sub["_buf_j"], 0.0), valid)
            return {"grad": torch.where(do.unsqueeze(-1), grad, 0.0)}

        return fit_rows(do, reads, rows_of)["grad"], None

    def _restart(self, st: dict, mask: Tensor) -> None:
        st["score"] = st["score"].masked_fill(mask.reshape(-1, 1), 0.0)
        super()._restart(st, mask)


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

    def estimate(self, score: Tensor, ret: Tensor, valid: Tensor | None = None) -> Tensor:
        s2 = score.square()
        j = ret.unsqueeze(-1)
        baseline = (s2 * j).sum(1) / s2.sum(1)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        terms = score * (j - baseline.unsqueeze(1))  # zero on unused slots
        return terms.mean(1) if valid is None else terms.sum(1) / valid.sum(1, keepdim=True).clamp(min=1)
