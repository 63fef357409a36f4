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
numbers per segment, in the slots of the :class:`~hcgl_torch.agents.state.Layout` (grown by
doubling on the Runner, ``N + 1`` fixed ones in the masked engine). A fit reads only the
fitting runs' slots on the Runner (grouped by segment count, never padded: a run's numbers
are those it gets alone); in the fixed layout, without a host sync, the fitting runs' rows
where at most :data:`~hcgl_torch.agents.state.FIT_ROWS` fit, every run's otherwise, the
unused slots zero. Its reductions run in float64 (``J`` is accumulated in float64 in every dtype).

:class:`EpisodicPolicyGradient` is the bookkeeping shared with eNAC
(:mod:`hcgl_torch.agents.enac`), written once as a
:class:`~hcgl_torch.agents.state.StateAgent`: an estimator of the segment scores and returns
is all a subclass writes, and it runs on every engine (``Runner(compile=None | "eager" |
"dynamo" | "aot")``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.agents.policies import DiagonalGaussianPolicy
from hcgl_torch.agents.state import FIT_ROWS, StateAgent, grow_slots, pick_rows, put_rows, put_slots, run_if
from hcgl_torch.agents.step_sums import elements
from hcgl_torch.agents.steps import StepRule, as_step
from hcgl_torch.rng import RunRNG

F64 = torch.float64


class EpisodicPolicyGradient(StateAgent):
    """A likelihood-ratio policy gradient from whole segments ``(S_i, J_i)``: the base of
    :class:`REINFORCE` and :class:`~hcgl_torch.agents.enac.ENAC`.

    Subclasses define :meth:`estimate`; this class keeps the segments and applies the step.
    Its statistics (``st``): per element the running ``score [R E, d]``, ``ret`` and ``disc``
    ``[R, E]`` (float64) and ``steps``; per run ``count`` and the batch's ``seg_score`` and
    ``seg_j`` (slots of the :class:`~hcgl_torch.agents.state.Layout`).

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
    slot_keys = ("seg_score", "seg_j")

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

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)

    def param_keys(self) -> dict[str, nn.Parameter]:
        return {"W": self.policy.weights, "std": self.policy.std}

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        if action_dim != self.policy.action_dim:
            raise ValueError(f"{type(self).__name__}: action_dim {action_dim} != policy's {self.policy.action_dim}")
        super().setup(obs_dim, action_dim, envs, rng)

    def init_state(self, envs: int) -> dict[str, Tensor]:
        R, E, d, dev, cap = self.runs, envs, self.policy.n_params, self.policy.weights.device, max(8, 2 * envs)
        return {"score": torch.zeros(R * E, d, dtype=self.dtype, device=dev),  # S of each element's segment
                "ret": torch.zeros(R, E, dtype=F64, device=dev),  # J so far
                "disc": torch.ones(R, E, dtype=F64, device=dev),  # gamma^t of the next step
                "steps": torch.zeros(R, E, dtype=torch.int64, device=dev),  # steps stored in the segment
                "count": torch.zeros(R, dtype=torch.int64, device=dev),  # segments in each run's batch
                "seg_score": torch.zeros(R, cap, d, dtype=self.dtype, device=dev),
                "seg_j": torch.zeros(R, cap, dtype=F64, device=dev)}

    # ------------------------------------------------------------------ the agent, over st
    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        self._end(st, mask & (st["steps"] > 0))  # a segment restarted before it ended still counts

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
        r = tr["reward"].reshape(mask.shape).to(F64)
        st["ret"] = torch.where(mask, st["ret"] + st["disc"] * r, st["ret"])
        st["disc"] = torch.where(mask, st["disc"] * self.gamma, st["disc"])
        st["steps"] = st["steps"] + mask.to(torch.int64)
        self._end(st, mask & tr["last"].reshape(mask.shape).to(torch.bool))

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """Step the runs in ``run_mask`` that hold a segment. Diagnostics (the growing layout)
        ``[R]``: ``episodes`` (segments in the batch, 0 for runs not in the mask), ``grad_norm``
        and ``J_mean`` (NaN for runs that did not update)."""
        R, do = self.runs, run_mask & (st["count"] > 0)
        grad, j_mean = self._gradient_fixed(st, do) if self.layout.fixed else self._gradient_rows(st, do)
        grad = grad.to(self.dtype)
        W, std, step = st["W"], st["std"], self.step(grad)
        n_w, due, w = W[0].numel(), do.unsqueeze(-1), W.reshape(R, -1)
        # each parameter on its own, not sliced out of one result (AOTInductor: wrong views; see GPOMDP)
        out = {"W": torch.where(due, w + step[:, :n_w], w).reshape(W.shape).to(W.dtype),
               "std": torch.where(due, std + step[:, n_w:], std).to(std.dtype)}
        if not self.layout.fixed:
            n, nan = st["count"].to(F64), torch.full((R,), torch.nan, dtype=F64)
            out.update({"info/episodes": torch.where(run_mask, n, torch.zeros_like(n)),
                        "info/grad_norm": torch.where(do, grad.to(F64).norm(dim=-1), nan), "info/J_mean": j_mean})
        return out

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        st["count"] = st["count"].masked_fill(run_mask, 0)

    def clear_s(self, st: dict, runs: Tensor) -> None:
        st["count"] = st["count"].masked_fill(runs, 0)
        self._restart(st, runs.unsqueeze(1).expand_as(st["steps"]))

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        if self.fit_partial:  # cut segments: the head goes to this batch
            st = self._open()
            self._end(st, run_mask.reshape(self.runs, 1).to(torch.bool) & (st["steps"] > 0))
            self._close(st)
        return super().fit(run_mask)

    def gradient(self, runs: Tensor | None = None) -> Tensor:
        """The estimate of the segments ended so far ``[R, d]`` (float64, zero for a run
        without one), without closing in-flight segments or stepping.

        :param runs: optional run indices ``[n]``; the estimate of those runs only, ``[n, d]``.
        """
        runs = torch.arange(self.runs) if runs is None else runs
        out = torch.zeros(runs.numel(), self.policy.n_params, dtype=F64)
        for group, score, ret in self._batches(self.state, runs):
            out[group] = self.estimate(score, ret)
        return out

    def estimate(self, score: Tensor, ret: Tensor, valid: Tensor | None = None) -> Tensor:  # pragma: no cover
        """The update direction ``[k, d]`` (float64) of k runs from the scores ``score [k, N, d]``
        and returns ``ret [k, N]`` (float64) of their segments. ``valid [k, N]``: the slots
        that hold one, the others zero (``None``: every slot; the Runner's batches are never
        padded). Every run given has a segment."""
        raise NotImplementedError

    def parameter_norm(self) -> Tensor:
        return self.policy.get_flat().norm(dim=-1)

    # ------------------------------------------------------------------ helpers
    def _batches(self, st: dict, rows: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Growing layout: the segments of the runs ``rows`` with at least one, as ``(group,
        score, ret)`` per segment count N: ``group`` the positions in ``rows`` of the runs with N
        segments, ``score [k, N, d]`` and ``ret [k, N]`` in float64. Never padded, so a run's
        numbers are those it would get alone (one count with E = 1 and fits on episode counts)."""
        n = st["count"].index_select(0, rows)
        out = []
        for count in n.unique().tolist():
            if count:
                group = (n == count).nonzero().squeeze(-1)
                runs = rows.index_select(0, group)
                out.append((group, st["seg_score"].index_select(0, runs)[:, :count].to(F64),
                            st["seg_j"].index_select(0, runs)[:, :count]))
        return out

    def _gradient_rows(self, st: dict, do: Tensor) -> tuple[Tensor, Tensor]:
        """Growing layout: the estimate ``[R, d]`` of the runs in ``do`` (zero elsewhere) and their
        mean return ``[R]`` (NaN elsewhere), on their used slots alone (one host sync)."""
        rows = do.nonzero().squeeze(-1)
        grad = torch.zeros(self.runs, self.policy.n_params, dtype=F64)
        j_mean = torch.full((self.runs,), torch.nan, dtype=F64)
        for group, score, ret in self._batches(st, rows):
            runs = rows.index_select(0, group)
            grad.index_copy_(0, runs, self.estimate(score, ret))
            j_mean.index_copy_(0, runs, ret.mean(1))
        return grad, j_mean

    def _gradient_fixed(self, st: dict, do: Tensor) -> tuple[Tensor, None]:
        """Fixed layout, no host sync: the estimate on the ``N + 1`` slots (the unused ones zero)
        of the fitting runs' rows alone where at most :data:`~hcgl_torch.agents.state.FIT_ROWS`
        fit, of every run otherwise."""
        R, k, layout = self.runs, min(FIT_ROWS, self.runs), self.layout
        reads = {key: layout.slots_of(st[key]) for key in self.slot_keys} | {"count": st["count"]}

        def rows_of(sub: dict, do: Tensor) -> Tensor:
            valid = (torch.arange(layout.slots + 1).unsqueeze(0) < sub["count"].unsqueeze(1)) & do.unsqueeze(1)
            score = torch.where(valid.unsqueeze(-1), sub["seg_score"].to(F64), 0.0)
            grad = self.estimate(score, torch.where(valid, sub["seg_j"], 0.0), valid)
            return torch.where(do.unsqueeze(-1), grad, 0.0)

        def few(reads: dict, do: Tensor) -> Tensor:
            pick, rows = pick_rows(do, k, R)
            sub = {key: v.index_select(0, rows) for key, v in reads.items()}
            grad = rows_of(sub, do.index_select(0, rows) & (pick < R))
            return put_rows(torch.zeros(R, self.policy.n_params, dtype=F64), pick, grad)

        return run_if(do.sum() > k, rows_of, few, (reads, do)), None  # rows_of: every run's rows

    def _end(self, st: dict, end: Tensor) -> None:
        """Append the segments of the elements in ``end [R, E]`` to their runs' batches and
        restart them (several elements of a run take consecutive slots, lowest index first):
        growing the slots on the host in the growing layout; in the fixed one, a write past
        slot ``N - 1`` sets ``st["overflow"]``."""
        R, E = end.shape
        pos = st["count"].unsqueeze(1) + end.to(torch.int64).cumsum(1) - 1
        values = {"seg_score": st["score"].reshape(R, E, -1), "seg_j": st["ret"]}
        if self.layout.fixed:
            slots = self.layout.slots
            st["overflow"] = st["overflow"] | (end & (pos >= slots)).any()
            slot = torch.where(end, pos.clamp(max=slots - 1), slots)  # slot N: discarded
            # not in place: the reset pass (a cond branch, which may not write its inputs) ends segments too
            for key, v in values.items():
                st[key] = put_slots(st[key], slot, end, v)
        else:
            r_idx, e_idx = end.nonzero(as_tuple=True)
            if r_idx.numel() == 0:
                return
            slot = pos[r_idx, e_idx]
            need, cap = int(slot.max()) + 1, st["seg_j"].shape[1]
            if need > cap:
                for key in self.slot_keys:
                    st[key] = grow_slots(st[key], max(need, 2 * cap) - cap)
            for key, v in values.items():
                st[key][r_idx, slot] = v[r_idx, e_idx]
        st["count"] = st["count"] + end.sum(1)
        self._restart(st, end)

    @staticmethod
    def _restart(st: dict, mask: Tensor) -> None:
        """Start the segments of the elements in ``mask [R, E]`` afresh."""
        st["score"] = st["score"].masked_fill(mask.reshape(-1, 1), 0.0)
        st["ret"] = st["ret"].masked_fill(mask, 0.0)
        st["disc"] = st["disc"].masked_fill(mask, 1.0)
        st["steps"] = st["steps"].masked_fill(mask, 0)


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
