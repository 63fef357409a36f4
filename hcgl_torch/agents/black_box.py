"""Episodic black-box agents: search a distribution over policy parameters (PGPE, REPS, RWR).

At each sub-episode start an element draws ``theta ~ distribution`` (``theta = mu`` when
``deterministic``) and acts with ``policy.act_with(theta, obs)`` until its sub-episode ends;
its discounted return ``J`` (the agent's ``gamma``, discount restarting at each sub-episode)
is then appended with ``theta`` to the run's buffer. A fit updates the distribution of each
due run from that run's pairs ``(theta_i, J_i)``: :meth:`BlackBoxAgent._fit_rows`, the one
method a subclass writes.

The buffers are the segment slots of :class:`~hcgl_torch.agents.episodic.EpisodicAgent`: on the
Runner a fit gathers only the fitting runs' rows up to their largest count (its cost does not
grow with R or with another run's backlog); in the masked engine it computes the fitting runs'
rows when at most :data:`~hcgl_torch.agents.state.FIT_ROWS` fit, every run's otherwise
(:func:`~hcgl_torch.agents.state.fit_rows`). Empty slots get zero weight.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.agents.distributions import GaussianDiagonalDistribution, guarded_mle
from hcgl_torch.agents.episodic import EpisodicAgent
from hcgl_torch.agents.policies import ParametricPolicy
from hcgl_torch.agents.state import fit_rows, normal_where
from hcgl_torch.rng import RunRNG

__all__ = ["BlackBoxAgent", "masked_mean"]


class BlackBoxAgent(EpisodicAgent):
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
    slots_in_place = True  # start_s restarts segments without ending them

    def __init__(
        self,
        policy: ParametricPolicy,
        distribution: GaussianDiagonalDistribution,
        runs: int = 1,
        gamma: float = 1.0,
        fit_partial: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        if distribution.dim != policy.n_params:
            raise ValueError(f"{type(self).__name__}: distribution dim {distribution.dim} "
                             f"!= policy params {policy.n_params}")
        super().__init__(policy, runs, gamma, fit_partial, dtype)
        self.distribution = distribution
        self._rebuild(self.dtype)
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

    def segment_state(self, envs: int, cap: int) -> dict[str, Tensor]:
        mu, sigma = self.distribution.mu.detach(), self.distribution.sigma.detach()
        R, E, d, dev = self.runs, envs, self.distribution.dim, mu.device
        # a constant of the compiled cycle: the draw's index hashes (RunRNG.normal_at)
        self._index_hashes = RunRNG.row_index_hashes((R, E, d))
        st = {"theta": mu.unsqueeze(1).expand(R, E, d).clone(),
              "_buf_theta": torch.zeros(R, cap, d, dtype=self.dtype, device=dev)}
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
        self._restart(st, mask)

    def act_s(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> Tensor:
        return self.policy.act_with(st["theta"], obs)

    def segment_values(self, st: dict) -> dict[str, Tensor]:
        values = {"_buf_theta": st["theta"], "_buf_j": st["_ret"]}
        if self.records_origin:
            values.update(_buf_origin_mu=st["_origin_mu"], _buf_origin_sigma=st["_origin_sigma"])
        return values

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
        (:func:`~hcgl_torch.agents.distributions.guarded_mle`); diagnostic ``mle_z``, the normaliser."""
        mu, sigma, z = guarded_mle(sub["_buf_theta"], w, sub["mu"], sub["sigma"], do)
        return {"mu": mu, "sigma": sigma, "mle_z": z}

    def _update_fixed(self, st: dict, run_mask: Tensor) -> dict[str, Tensor]:
        """:meth:`_fit_rows` in the fixed layout, without host syncs, on the fitting runs' rows
        alone where few fit (:func:`~hcgl_torch.agents.state.fit_rows`; PGPE's gradient in float64)."""
        layout = self.layout
        reads = {key: st[key] for key in ("mu", "sigma", "_count", *self.slot_keys)}

        def slots(reads: dict) -> dict[str, Tensor]:
            return {key: layout.slots_of(v) if key in self.slot_keys else v for key, v in reads.items()}

        def fit_of(sub: dict, run_mask: Tensor) -> dict[str, Tensor]:
            do = run_mask & (sub["_count"] > 0)
            new = self._fit_rows(sub, layout.valid(sub["_count"], do), do)
            return {"mu": new["mu"].contiguous(), "sigma": new["sigma"].contiguous()}

        return fit_rows(run_mask, reads, fit_of, slots)


def masked_mean(x: Tensor, valid: Tensor) -> Tensor:
    """Mean over dim 1 of ``x [R, C, ...]`` restricted to ``valid [R, C]`` slots."""
    v = valid.reshape(*valid.shape, *([1] * (x.dim() - 2)))
    n = valid.sum(1).to(x.dtype).reshape(-1, *([1] * (x.dim() - 2)))
    return torch.where(v, x, torch.zeros_like(x)).sum(1) / n
