"""Episodic black-box agents: search a distribution over policy parameters (PGPE, REPS, RWR).

At each sub-episode start an element draws ``theta ~ distribution`` (``theta = mu`` when
``deterministic``) and acts with ``policy.act_with(theta, obs)`` until its sub-episode ends;
its discounted return ``J`` (the agent's ``gamma``, discount restarting at each sub-episode)
is then appended with ``theta`` to the run's buffer. A fit updates the distribution of each
due run from that run's pairs ``(theta_i, J_i)``: :meth:`BlackBoxAgent._fit_rows`, the one
method a subclass writes.

The buffers are ``[R, C, ...]`` slots with per-run counts (:class:`~hcgl_torch.agents.state.Layout`):
growing by doubling on the Runner, where a fit gathers only the fitting runs' rows up to their
largest count (its cost does not grow with R or with another run's backlog); ``N + 1`` fixed
slots in the masked engine, where a fit computes the fitting runs' rows when at most
:data:`~hcgl_torch.agents.state.FIT_ROWS` fit, every run's otherwise. Empty slots get zero weight.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.agents.distributions import GaussianDiagonalDistribution, guarded_mle
from hcgl_torch.agents.policies import ParametricPolicy
from hcgl_torch.agents.state import (
    FIT_ROWS,
    StateAgent,
    grow_slots,
    normal_where,
    pick_rows,
    put_rows,
    put_slots,
    run_if,
)
from hcgl_torch.rng import RunRNG

__all__ = ["BlackBoxAgent", "as_mask", "grow_slots", "masked_mean", "transition_reward"]


def as_mask(mask: Tensor, runs: int, envs: int) -> Tensor:
    """A bool ``[R, E]`` mask (accepts ``[R, E, 1]``)."""
    return mask.reshape(runs, envs).to(torch.bool)


def transition_reward(transition, runs: int, envs: int) -> Tensor:  # noqa: ANN001
    """The reward of a transition as ``[R, E]`` (accepts ``[R, E]`` or ``[R, E, 1]``)."""
    return transition["reward"].reshape(runs, envs)


class BlackBoxAgent(StateAgent):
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
        The Runner only (the masked engine refuses it).
    :param dtype: dtype of the parameters (default: the environment's, float32 until
        the control graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    transition_keys = ("reward", "last")  # a black-box learner needs only each episode's return
    #: keep, per sample, the distribution parameters it was drawn from (``_buf_origin_mu`` and
    #: ``_buf_origin_sigma``), for updates that need the sampling density (with E > 1 a sample
    #: may finish after a fit). Two entries, not their concatenation: AOTInductor computed a
    #: ``where`` over a concatenation as a scalar loop with a branch per number, every pass.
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
        origin = ("_buf_origin_mu", "_buf_origin_sigma") if self.records_origin else ()
        self.slot_keys = ("_buf_theta", "_buf_j", *origin)
        self.buffer_keys = self.slot_keys

    @property
    def theta(self) -> Tensor:
        """Each element's current policy parameters ``[R, E, d]``."""
        return self.state["theta"]

    # ------------------------------------------------------------------ set-up
    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)
        self.distribution.build(self.runs, dtype)

    def param_keys(self) -> dict[str, nn.Parameter]:
        return {"mu": self.distribution.mu, "sigma": self.distribution.sigma}

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        if action_dim != self.policy.action_dim:
            raise ValueError(
                f"{type(self).__name__}: action_dim {action_dim} != policy's {self.policy.action_dim}"
            )
        super().setup(obs_dim, action_dim, envs, rng)

    def init_state(self, envs: int) -> dict[str, Tensor]:
        mu, sigma = self.distribution.mu.detach(), self.distribution.sigma.detach()
        R, E, d, dev = self.runs, envs, self.distribution.dim, mu.device
        # a constant of the compiled cycle: the draw's index hashes (RunRNG.normal_at)
        self._index_hashes = RunRNG.row_index_hashes((R, E, d))
        cap = max(8, 2 * E)
        st = {
            "theta": mu.unsqueeze(1).expand(R, E, d).clone(),
            "_ret": torch.zeros(R, E, dtype=torch.float64, device=dev),
            "_disc": torch.ones(R, E, dtype=torch.float64, device=dev),
            "_steps": torch.zeros(R, E, dtype=torch.int64, device=dev),
            "_count": torch.zeros(R, dtype=torch.int64, device=dev),
            "_buf_theta": torch.zeros(R, cap, d, dtype=self.dtype, device=dev),
            "_buf_j": torch.zeros(R, cap, dtype=torch.float64, device=dev),
        }
        if self.records_origin:
            for k, v in (("mu", mu), ("sigma", sigma)):
                st[f"_origin_{k}"] = v.unsqueeze(1).expand(R, E, d).clone()
                st[f"_buf_origin_{k}"] = torch.zeros(R, cap, d, dtype=v.dtype, device=dev)
        return st

    # ------------------------------------------------------------------ the agent, over st
    def start_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        mu, sigma, m = st["mu"], st["sigma"], mask.unsqueeze(-1)
        if self.deterministic:
            st["theta"] = torch.where(m, mu.unsqueeze(1).expand_as(st["theta"]).to(st["theta"].dtype), st["theta"])
        else:
            st["theta"] = normal_where(st["theta"], mu.unsqueeze(1), sigma, mask, rng,
                                       (self.runs, self.envs, self.distribution.dim), self._index_hashes)
        if self.records_origin:
            for k, v in (("_origin_mu", mu), ("_origin_sigma", sigma)):
                st[k] = torch.where(m, v.unsqueeze(1).to(st[k].dtype), st[k])
        _restart(st, mask)

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        return self.policy.act_with(st["theta"], obs)

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        R, E = self.runs, self.envs
        r = tr["reward"].reshape(R, E).to(torch.float64)
        st["_ret"] = torch.where(mask, st["_ret"] + st["_disc"] * r, st["_ret"])
        if self.gamma != 1.0:  # an undiscounted return keeps disc = 1
            st["_disc"] = torch.where(mask, st["_disc"] * self.gamma, st["_disc"])
        st["_steps"] = st["_steps"] + mask.to(torch.int64)
        end = mask & tr["last"].reshape(R, E).to(torch.bool)
        if self.layout.fixed or bool(end.any()):
            self._append(st, end)
            _restart(st, end)

    def update_s(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        if self.layout.fixed:
            return self._update_fixed(st, run_mask)
        n = st["_count"]
        rows = (run_mask & (n > 0)).nonzero().squeeze(1)  # one host sync; only these runs' used slots
        out = {}
        if rows.numel():
            n_rows = n[rows]
            used = int(n_rows.max())
            valid = torch.arange(used, device=n.device).unsqueeze(0) < n_rows.unsqueeze(1)
            sub = {k: st[k][rows, :used] for k in self.slot_keys}
            sub.update(mu=st["mu"][rows], sigma=st["sigma"][rows])
            new = self._fit_rows(sub, valid, torch.ones_like(rows, dtype=torch.bool))
            j = sub["_buf_j"]
            new["J_mean"] = torch.where(valid, j, torch.zeros_like(j)).sum(1) / n_rows.to(torch.float64)
            for k, v in new.items():
                if k in ("mu", "sigma"):
                    out[k] = st[k].index_copy(0, rows, v.to(st[k].dtype))
                else:
                    out["info/" + k] = v.new_full((self.runs,), torch.nan).index_copy(0, rows, v)
        n_f = n.to(torch.float64)
        out["info/episodes"] = torch.where(run_mask, n_f, torch.zeros_like(n_f))
        return out

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(run_mask, 0)

    def clear_s(self, st: dict, runs: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(runs, 0)
        _restart(st, runs.unsqueeze(1).expand_as(st["_steps"]))

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        """Update the runs in ``run_mask`` that stored an episode. Diagnostics are ``[R]``: NaN
        for runs that did not update (only ``episodes`` when none did)."""
        if self.fit_partial:
            st = self._open()
            partial = (st["_steps"] > 0) & run_mask.reshape(self.runs, 1).to(torch.bool)
            self._append(st, partial)
            _restart(st, partial)
            self._close(st)
        return super().fit(run_mask)

    def parameter_norm(self) -> Tensor:
        return self.distribution.get_flat().norm(dim=-1)

    # ------------------------------------------------------------------ to override
    def _fit_rows(self, sub: dict[str, Tensor], valid: Tensor, do: Tensor) -> dict[str, Tensor]:
        """The new ``mu`` and ``sigma`` ``[k, d]`` of the runs ``do [k]`` among ``k`` rows (the
        others' unchanged), and diagnostics ``[k]``. ``sub`` holds their ``mu``, ``sigma``,
        samples ``_buf_theta [k, C, d]``, returns ``_buf_j [k, C]`` (float64) and, with
        :attr:`records_origin`, ``_buf_origin_mu`` / ``_buf_origin_sigma``; ``valid [k, C]``
        marks the used slots (none for the rows that do not fit, at least one for those that do)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def _returns(self, sub: dict, valid: Tensor, do: Tensor) -> tuple[Tensor, Tensor]:
        """The returns ``[k, C]`` (float64) and each fitting row's best return (0 for the others)."""
        j = sub["_buf_j"].to(torch.float64)
        j_max = torch.where(valid, j, torch.full_like(j, -torch.inf)).amax(1)
        return j, torch.where(do, j_max, torch.zeros_like(j_max))

    @staticmethod
    def _mle(sub: dict, w: Tensor, do: Tensor) -> dict[str, Tensor]:
        """The weighted MLE of the fitting rows ``do`` with weights ``w [k, C]``
        (:meth:`~hcgl_torch.agents.distributions.GaussianDiagonalDistribution.mle`'s rule);
        diagnostic ``mle_z``, the normaliser."""
        old_mu, old_sigma = sub["mu"], sub["sigma"]
        mu, sigma, z, ok = guarded_mle(sub["_buf_theta"], w, old_mu, old_sigma)
        ok = (ok & do).unsqueeze(-1)
        return {"mu": torch.where(ok, mu.to(old_mu.dtype), old_mu),
                "sigma": torch.where(ok, sigma.to(old_sigma.dtype), old_sigma), "mle_z": z}

    def _update_fixed(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """:meth:`_fit_rows` in the fixed layout, without host syncs: on the fitting runs' rows
        alone where at most :data:`~hcgl_torch.agents.state.FIT_ROWS` fit (most fit cycles,
        once runs go at their own pace), on all rows otherwise (a fit computes over
        ``[rows, N + 1, d]``; PGPE's gradient in float64)."""
        R, k, layout = self.runs, min(FIT_ROWS, self.runs), self.layout
        reads = {key: st[key] for key in ("mu", "sigma", "_count", *self.slot_keys)}

        def fit_of(sub: dict, run_mask: Tensor) -> dict[str, Tensor]:
            n = sub.pop("_count")
            do = run_mask & (n > 0)
            valid = (torch.arange(layout.slots + 1).unsqueeze(0) < n.unsqueeze(1)) & do.unsqueeze(1)
            new = self._fit_rows(sub, valid, do)
            return {"mu": new["mu"].contiguous(), "sigma": new["sigma"].contiguous()}

        def every(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
            return fit_of({key: layout.slots_of(v) if key in self.slot_keys else v for key, v in reads.items()},
                          run_mask)

        def few(reads: dict, run_mask: Tensor) -> dict[str, Tensor]:
            pick, rows = pick_rows(run_mask, k, R)
            sub = {key: (layout.slots_of(v) if key in self.slot_keys else v).index_select(0, rows)
                   for key, v in reads.items()}
            out = fit_of(sub, run_mask.index_select(0, rows) & (pick < R))
            return {key: put_rows(reads[key], pick, v) for key, v in out.items()}

        return run_if(run_mask.sum() > k, every, few, (reads, run_mask))

    def _append(self, st: dict, end: Tensor) -> None:
        """Append ``(theta, J)`` (and the sampling parameters) of the elements in ``end [R, E]``
        to their runs' buffers: at slot ``_count``, growing the buffers on the host in the
        growing layout; in the fixed one, a write past slot ``N - 1`` sets ``st["overflow"]``."""
        pos = st["_count"].unsqueeze(1) + torch.cumsum(end.to(torch.int64), 1) - 1
        values = {"_buf_theta": st["theta"], "_buf_j": st["_ret"]}
        if self.records_origin:
            values.update(_buf_origin_mu=st["_origin_mu"], _buf_origin_sigma=st["_origin_sigma"])
        if self.layout.fixed:
            slots = self.layout.slots
            st["overflow"] = st["overflow"] | (end & (pos >= slots)).any()
            slot = torch.where(end, pos.clamp(max=slots - 1), slots)  # slot N: discarded
            # in place: only the main pass stores (the reset pass never touches the buffers)
            for key, v in values.items():
                put_slots(st[key], slot, end, v, in_place=True)
        else:
            k = end.sum(1)
            need, cap = int((st["_count"] + k).max()), st["_buf_j"].shape[1]
            if need > cap:
                new_cap = cap
                while new_cap < need:
                    new_cap *= 2
                for key in self.slot_keys:
                    st[key] = grow_slots(st[key], new_cap - cap)
            r_idx, e_idx = end.nonzero(as_tuple=True)
            p = pos[r_idx, e_idx]
            for key, v in values.items():
                st[key][r_idx, p] = v[r_idx, e_idx].to(st[key].dtype)
        st["_count"] = st["_count"] + end.sum(1)


def _restart(st: dict, mask: Tensor) -> None:
    st["_ret"] = st["_ret"].masked_fill(mask, 0.0)
    st["_disc"] = st["_disc"].masked_fill(mask, 1.0)
    st["_steps"] = st["_steps"].masked_fill(mask, 0)


def masked_mean(x: Tensor, valid: Tensor) -> Tensor:
    """Mean over dim 1 of ``x [R, C, ...]`` restricted to ``valid [R, C]`` slots."""
    v = valid.reshape(*valid.shape, *([1] * (x.dim() - 2)))
    n = valid.sum(1).to(x.dtype).reshape(-1, *([1] * (x.dim() - 2)))
    return torch.where(v, x, torch.zeros_like(x)).sum(1) / n
