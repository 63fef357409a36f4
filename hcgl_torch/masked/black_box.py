"""The black-box agents (PGPE, RWR, REPS) in the masked engine: one sample buffer, three fits.

See :mod:`hcgl_torch.masked.agents` for the layout rules; the formulas are the agents' own
(:mod:`hcgl_torch.agents.pgpe`, :mod:`hcgl_torch.agents.rwr`, :mod:`hcgl_torch.agents.reps`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.distributions import gaussian_grad_log_prob, guarded_mle
from hcgl_torch.agents.reps import solve_eta
from hcgl_torch.masked.agents import (
    FIT_ROWS,
    START_DRAWS,
    MaskedAgent,
    normal_where,
    pick_rows,
    put_rows,
    put_slots,
    run_if,
)
from hcgl_torch.rng import CounterRNG, RunRNG

__all__ = ["FIT_ROWS", "START_DRAWS", "MaskedPGPE", "MaskedREPS", "MaskedRWR"]


class MaskedBlackBox(MaskedAgent):
    """The black-box agents' sample buffer, masked: one ``theta`` per element drawn at its
    episode start, the discounted return summed per element, ``(theta, J)`` (and PGPE's
    sampling parameters, ``records_origin``) written to slot ``_count`` of the run's buffer
    at the episode's end. Subclasses give the fit.

    The sampling parameters are kept as two entries, ``_origin_mu`` and ``_origin_sigma``
    (and ``_buf_origin_mu`` / ``_buf_origin_sigma``), where the agent keeps their
    concatenation (``_origin``, ``_buf_origin``): AOTInductor computed a ``where`` over a
    concatenation as a scalar loop with a branch per number, every pass."""

    def __init__(self, agent: Agent, envs: int, steps: int, segments: int) -> None:  # noqa: D107
        super().__init__(agent, envs, steps, segments)
        self.records_origin = bool(agent.records_origin)
        self._keys = ("theta", "_ret", "_disc", "_steps", "_count") + (("_origin",) if self.records_origin else ())
        self._split = ("_origin", "_buf_origin") if self.records_origin else ()
        # a constant of the compiled cycle: the draw's index hashes (RunRNG.normal_at)
        self._index_hashes = RunRNG.row_index_hashes((self.runs, envs, agent.distribution.dim))

    _fit_writes = ("mu", "sigma")

    def _padded(self) -> dict[str, int]:
        keys = ("_buf_theta", "_buf_j") + (("_buf_origin",) if self.records_origin else ())
        return {k: self.slots + 1 for k in keys}

    def _params(self) -> dict[str, Tensor]:
        return {"mu": self.agent.distribution.mu, "sigma": self.agent.distribution.sigma}

    def buffers(self) -> tuple[str, ...]:
        return ("_buf_theta", "_buf_j") + (("_buf_origin_mu", "_buf_origin_sigma") if self.records_origin else ())

    def enter(self) -> dict[str, Tensor]:
        st, d = super().enter(), self.agent.distribution.dim
        for k in self._split:
            both = st.pop(k)
            st[k + "_mu"], st[k + "_sigma"] = both[..., :d].contiguous(), both[..., d:].contiguous()
        return st

    def exit(self, st: dict[str, Tensor]) -> None:
        joined = {k: torch.cat([st[k + "_mu"], st[k + "_sigma"]], -1) for k in self._split}
        super().exit({**st, **joined})
        self.agent._capacity = self.slots + 1

    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: CounterRNG) -> None:
        a, m = self.agent, mask.unsqueeze(-1)
        mu, sigma = st["mu"], st["sigma"]
        if a.deterministic:
            st["theta"] = torch.where(m, mu.unsqueeze(1).expand_as(st["theta"]).to(st["theta"].dtype), st["theta"])
        else:
            st["theta"] = normal_where(st["theta"], mu.unsqueeze(1), sigma, mask, rng,
                                       (self.runs, self.envs, self.agent.distribution.dim), self._index_hashes)
        if self.records_origin:
            for k, v in (("_origin_mu", mu), ("_origin_sigma", sigma)):
                st[k] = torch.where(m, v.unsqueeze(1).to(st[k].dtype), st[k])
        self._restart(st, mask)

    def act(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        return self.agent.policy.act_with(st["theta"], obs)

    def store(self, st: dict, tr: dict, mask: Tensor) -> None:
        a, R, E = self.agent, self.runs, self.envs
        r = tr["reward"].reshape(R, E).to(torch.float64)
        st["_ret"] = torch.where(mask, st["_ret"] + st["_disc"] * r, st["_ret"])
        if a.gamma != 1.0:
            st["_disc"] = torch.where(mask, st["_disc"] * a.gamma, st["_disc"])
        st["_steps"] = st["_steps"] + mask.to(torch.int64)
        end = mask & tr["last"].reshape(R, E)
        pos = st["_count"].unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
        st["overflow"] = st["overflow"] | (end & (pos >= self.slots)).any()
        slot = torch.where(end, pos.clamp(max=self.slots - 1), self.slots)  # slot N: discarded
        # in place: only the main pass stores (the reset pass never touches the buffers)
        put_slots(st["_buf_theta"], slot, end, st["theta"], in_place=True)
        put_slots(st["_buf_j"], slot, end, st["_ret"], in_place=True)
        if self.records_origin:
            put_slots(st["_buf_origin_mu"], slot, end, st["_origin_mu"], in_place=True)
            put_slots(st["_buf_origin_sigma"], slot, end, st["_origin_sigma"], in_place=True)
        st["_count"] = st["_count"] + end.sum(1)
        self._restart(st, end)

    def _update(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """:meth:`_update_rows` on the fitting runs' rows alone where at most
        :data:`~hcgl_torch.masked.agents.FIT_ROWS` fit (most fit cycles once runs go at their
        own pace), on all rows otherwise: a fit computes over ``[rows, N + 1, d]`` (PGPE's
        gradient in float64)."""
        R, k = self.runs, min(FIT_ROWS, self.runs)
        slotted = self.buffers()
        reads = {key: st[key] for key in ("mu", "sigma", "_count", *slotted)}

        def every(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return self._update_rows(reads, run_mask)

        def few(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
            pick, rows = pick_rows(run_mask, k, R)
            sub = {key: (self.slots_of(v).index_select(0, rows).reshape(-1, *v.shape[1:]) if key in slotted
                         else v.index_select(0, rows)) for key, v in reads.items()}
            out = self._update_rows(sub, run_mask.index_select(0, rows) & (pick < R))
            return {key: put_rows(reads[key], pick, v) for key, v in out.items()}

        return run_if(run_mask.sum() > k, every, few, (reads, run_mask))

    def _update_rows(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """The new ``mu`` and ``sigma`` of the runs (rows) in ``st``: the fitting ones
        (``run_mask``) updated, the others unchanged."""
        raise NotImplementedError

    def _batch(self, st: dict, run_mask: Tensor) -> tuple[Tensor, Tensor]:
        """The runs that fit (``run_mask`` and a non-empty batch) ``[R]`` and their valid
        slots ``[R, N + 1]``."""
        n = st["_count"]
        do = run_mask & (n > 0)
        return do, torch.arange(self.slots + 1).unsqueeze(0) < n.unsqueeze(1)

    def _returns(self, st: dict, run_mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The fitting runs ``[R]``, their valid slots ``[R, N + 1]``, the returns (float64)
        and each fitting run's best return (0 for the others)."""
        do, valid = self._batch(st, run_mask)
        valid = valid & do.unsqueeze(1)
        j = self.slots_of(st["_buf_j"]).to(torch.float64)
        j_max = torch.where(valid, j, torch.full_like(j, -torch.inf)).amax(1)
        return do, valid, j, torch.where(do, j_max, torch.zeros_like(j_max))

    def _mle(self, st: dict, w: Tensor, do: Tensor) -> dict[str, Tensor]:
        """The weighted MLE of the fitting runs ``do`` with weights ``w [R, N + 1]``
        (:meth:`~hcgl_torch.agents.distributions.GaussianDiagonalDistribution.mle`'s rule)."""
        old_mu, old_sigma = st["mu"], st["sigma"]
        mu, sigma, _, ok = guarded_mle(self.slots_of(st["_buf_theta"]), w, old_mu, old_sigma)
        ok = (ok & do).unsqueeze(-1)
        return {"mu": torch.where(ok, mu.to(old_mu.dtype), old_mu),
                "sigma": torch.where(ok, sigma.to(old_sigma.dtype), old_sigma)}

    def _after_fit(self, st: dict, run_mask: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(run_mask, 0)

    def clear(self, st: dict, runs: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(runs, 0)
        self._restart(st, runs.unsqueeze(1).expand_as(st["_steps"]))

    @staticmethod
    def _restart(st: dict, mask: Tensor) -> None:
        st["_ret"] = st["_ret"].masked_fill(mask, 0.0)
        st["_disc"] = st["_disc"].masked_fill(mask, 1.0)
        st["_steps"] = st["_steps"].masked_fill(mask, 0)


class MaskedPGPE(MaskedBlackBox):
    """:class:`~hcgl_torch.agents.pgpe.PGPE`, masked."""

    def _update_rows(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        a, d = self.agent, self.agent.distribution.dim
        n = st["_count"]
        do, valid = self._batch(st, run_mask)
        mu, sigma = st["mu"].to(torch.float64), st["sigma"].to(torch.float64)
        origin_mu, origin_sigma = (torch.where(valid.unsqueeze(-1), self.slots_of(st[k]).to(torch.float64),
                                               v.unsqueeze(1))
                                   for k, v in (("_buf_origin_mu", mu), ("_buf_origin_sigma", sigma)))
        theta = self.slots_of(st["_buf_theta"]).to(torch.float64)
        g = gaussian_grad_log_prob(theta, origin_mu, origin_sigma)
        count = n.clamp(min=1).to(torch.float64).unsqueeze(-1)
        jj = torch.where(valid, self.slots_of(st["_buf_j"]), 0.0).unsqueeze(-1)
        g2 = torch.where(valid.unsqueeze(-1), g * g, 0.0)
        baseline = ((jj * g2).sum(1) / count) / (g2.sum(1) / count)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        grad = torch.where(valid.unsqueeze(-1), g * (jj - baseline.unsqueeze(1)), 0.0).sum(1) / count
        grad = torch.where(do.unsqueeze(-1), grad, torch.zeros_like(grad))
        step, due = a.step(grad), do.unsqueeze(-1)  # per parameter: see MaskedGPOMDP._update
        return {"mu": torch.where(due, mu + step[:, :d], mu).to(st["mu"].dtype),
                "sigma": torch.where(due, sigma + step[:, d:], sigma).to(st["sigma"].dtype)}


class MaskedRWR(MaskedBlackBox):
    """:class:`~hcgl_torch.agents.rwr.RWR`, masked: weights ``exp(beta (J - max J))`` on the
    valid slots (zero elsewhere), then the weighted MLE with
    :meth:`~hcgl_torch.agents.distributions.GaussianDiagonalDistribution.mle`'s guards."""

    def _update_rows(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        do, valid, j, j_max = self._returns(st, run_mask)
        w = torch.where(valid, torch.exp(self.agent.beta * (j - j_max.unsqueeze(1))), torch.zeros_like(j))
        return self._mle(st, w, do)


class MaskedREPS(MaskedBlackBox):
    """:class:`~hcgl_torch.agents.reps.REPS`, masked: the dual's minimiser ``eta*`` per run
    (:func:`~hcgl_torch.agents.reps.solve_eta` without host syncs), then the weighted MLE
    with weights ``exp((J - max J) / eta*)``."""

    def _update_rows(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        do, valid, j, j_max = self._returns(st, run_mask)
        # [rows, 255, N] exponentials per bracket cut: _update passes the fitting runs' rows alone
        eta = torch.where(do, solve_eta(j, valid, self.agent.eps, sync_free=True), 1.0)
        w = torch.where(valid, torch.exp((j - j_max.unsqueeze(1)) / eta.unsqueeze(1)), torch.zeros_like(j))
        return self._mle(st, w, do)
