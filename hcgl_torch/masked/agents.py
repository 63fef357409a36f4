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
* The black-box agents' (PGPE's, RWR's) sample buffer is ``[R, N + 1, ...]`` the same way.
* A fit is computed for every run and applied where the run is due (``torch.where``).

A run's numbers are those of the event-driven agent up to float rounding (sums over more,
zero-padded slots reduce in another order). A buffer that would overflow sets
``st["overflow"]``, which the engine checks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import BlackBoxAgent, grow_slots
from hcgl_torch.agents.distributions import gaussian_grad_log_prob, guarded_mle
from hcgl_torch.agents.gpomdp import GPOMDP
from hcgl_torch.agents.pgpe import PGPE
from hcgl_torch.agents.reps import REPS, solve_eta
from hcgl_torch.agents.rwr import RWR
from hcgl_torch.rng import RunRNG


def _fit_to(buf: Tensor, slots: int) -> Tensor:
    """``buf [R, C, ...]`` with exactly ``slots`` slots along dim 1 (zero-padded; the
    dropped tail must be unused)."""
    have = buf.shape[1]
    return grow_slots(buf, slots - have) if have < slots else buf[:, :slots].clone()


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

    def _padded(self) -> dict[str, int]:
        a = self.agent
        out = {k: self.steps for k in ("_a", "_b", "_c") if getattr(a, k) is not None}
        if a.estimator == "2018":
            out.update({k: self.slots + 1 for k in ("_seg_g", "_seg_s", "_seg_t")})
        return out

    def _params(self) -> dict[str, Tensor]:
        return {"W": self.agent.policy.weights, "std": self.agent.policy.std}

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

    def fit(self, st: dict, run_mask: Tensor) -> None:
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
        st["W"] = torch.where(due, w + step[:, :n_w], w).reshape(W.shape).to(W.dtype).contiguous()
        st["std"] = torch.where(due, std + step[:, n_w:], std).to(std.dtype).contiguous()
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


class MaskedBlackBox(MaskedAgent):
    """The black-box agents' sample buffer, masked: one ``theta`` per element drawn at its
    episode start, the discounted return summed per element, ``(theta, J)`` (and PGPE's
    sampling parameters, ``records_origin``) written to slot ``_count`` of the run's buffer
    at the episode's end. Subclasses give the fit."""

    def __init__(self, agent: Agent, envs: int, steps: int, segments: int) -> None:  # noqa: D107
        super().__init__(agent, envs, steps, segments)
        self.records_origin = bool(agent.records_origin)
        self._keys = ("theta", "_ret", "_disc", "_steps", "_count") + (("_origin",) if self.records_origin else ())

    def _padded(self) -> dict[str, int]:
        keys = ("_buf_theta", "_buf_j") + (("_buf_origin",) if self.records_origin else ())
        return {k: self.slots + 1 for k in keys}

    def _params(self) -> dict[str, Tensor]:
        return {"mu": self.agent.distribution.mu, "sigma": self.agent.distribution.sigma}

    def exit(self, st: dict[str, Tensor]) -> None:
        super().exit(st)
        self.agent._capacity = self.slots + 1

    def start(self, st: dict, obs: Tensor, mask: Tensor, rng: RunRNG) -> None:
        a, m = self.agent, mask.unsqueeze(-1)
        mu, sigma = st["mu"], st["sigma"]
        if a.deterministic:
            new = mu.unsqueeze(1).expand_as(st["theta"])
        else:
            new = a.distribution.sample(rng, self.envs, mask.any(1), mu=mu, sigma=sigma)
        st["theta"] = torch.where(m, new.to(st["theta"].dtype), st["theta"])
        if self.records_origin:
            flat = torch.cat([mu, sigma], -1).unsqueeze(1)
            st["_origin"] = torch.where(m, flat.to(st["_origin"].dtype), st["_origin"])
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
        st["_buf_theta"] = st["_buf_theta"].scatter(
            1, slot.unsqueeze(-1).expand_as(st["theta"]), st["theta"].to(st["_buf_theta"].dtype))
        st["_buf_j"] = st["_buf_j"].scatter(1, slot, st["_ret"])
        if self.records_origin:
            st["_buf_origin"] = st["_buf_origin"].scatter(1, slot.unsqueeze(-1).expand_as(st["_origin"]),
                                                          st["_origin"])
        st["_count"] = st["_count"] + end.sum(1)
        self._restart(st, end)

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
        j = st["_buf_j"].to(torch.float64)
        j_max = torch.where(valid, j, torch.full_like(j, -torch.inf)).amax(1)
        return do, valid, j, torch.where(do, j_max, torch.zeros_like(j_max))

    @staticmethod
    def _mle(st: dict, w: Tensor, do: Tensor) -> None:
        """The weighted MLE of the fitting runs ``do`` with weights ``w [R, N + 1]``
        (:meth:`~hcgl_torch.agents.distributions.GaussianDiagonalDistribution.mle`'s rule)."""
        old_mu, old_sigma = st["mu"], st["sigma"]
        mu, sigma, _, ok = guarded_mle(st["_buf_theta"], w, old_mu, old_sigma)
        ok = (ok & do).unsqueeze(-1)
        st["mu"] = torch.where(ok, mu.to(old_mu.dtype), old_mu).contiguous()
        st["sigma"] = torch.where(ok, sigma.to(old_sigma.dtype), old_sigma).contiguous()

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

    def fit(self, st: dict, run_mask: Tensor) -> None:
        a, d = self.agent, self.agent.distribution.dim
        n = st["_count"]
        do, valid = self._batch(st, run_mask)
        omega = torch.cat([st["mu"], st["sigma"]], -1).to(torch.float64)
        origin = torch.where(valid.unsqueeze(-1), st["_buf_origin"].to(torch.float64), omega.unsqueeze(1))
        theta = st["_buf_theta"].to(torch.float64)
        g = gaussian_grad_log_prob(theta, origin[..., :d], origin[..., d:])
        count = n.clamp(min=1).to(torch.float64).unsqueeze(-1)
        jj = torch.where(valid, st["_buf_j"], 0.0).unsqueeze(-1)
        g2 = torch.where(valid.unsqueeze(-1), g * g, 0.0)
        baseline = ((jj * g2).sum(1) / count) / (g2.sum(1) / count)
        baseline = torch.where(torch.isfinite(baseline), baseline, torch.zeros_like(baseline))
        grad = torch.where(valid.unsqueeze(-1), g * (jj - baseline.unsqueeze(1)), 0.0).sum(1) / count
        grad = torch.where(do.unsqueeze(-1), grad, torch.zeros_like(grad))
        step, due = a.step(grad), do.unsqueeze(-1)  # per parameter: see MaskedGPOMDP.fit
        mu, sigma = omega[:, :d], omega[:, d:]
        st["mu"] = torch.where(due, mu + step[:, :d], mu).to(st["mu"].dtype).contiguous()
        st["sigma"] = torch.where(due, sigma + step[:, d:], sigma).to(st["sigma"].dtype).contiguous()
        st["_count"] = st["_count"].masked_fill(run_mask, 0)


class MaskedRWR(MaskedBlackBox):
    """:class:`~hcgl_torch.agents.rwr.RWR`, masked: weights ``exp(beta (J - max J))`` on the
    valid slots (zero elsewhere), then the weighted MLE with
    :meth:`~hcgl_torch.agents.distributions.GaussianDiagonalDistribution.mle`'s guards."""

    def fit(self, st: dict, run_mask: Tensor) -> None:
        do, valid, j, j_max = self._returns(st, run_mask)
        w = torch.where(valid, torch.exp(self.agent.beta * (j - j_max.unsqueeze(1))), torch.zeros_like(j))
        self._mle(st, w, do)
        st["_count"] = st["_count"].masked_fill(run_mask, 0)


class MaskedREPS(MaskedBlackBox):
    """:class:`~hcgl_torch.agents.reps.REPS`, masked: the dual's minimiser ``eta*`` per run
    (:func:`~hcgl_torch.agents.reps.solve_eta` without host syncs), computed only on cycles
    where some run fits (``torch.cond`` when compiled), then the weighted MLE with weights
    ``exp((J - max J) / eta*)``."""

    def fit(self, st: dict, run_mask: Tensor) -> None:
        do, valid, j, j_max = self._returns(st, run_mask)
        eps = self.agent.eps

        def solve(j: Tensor, valid: Tensor) -> Tensor:
            return solve_eta(j, valid, eps, sync_free=True)

        def idle(j: Tensor, valid: Tensor) -> Tensor:
            return torch.ones(j.shape[0], dtype=j.dtype, device=j.device)

        if torch.compiler.is_compiling():
            eta = torch.cond(do.any(), solve, idle, (j, valid))
        else:  # eagerly, a host branch
            eta = solve(j, valid) if bool(do.any()) else idle(j, valid)
        w = torch.where(valid, torch.exp((j - j_max.unsqueeze(1)) / eta.unsqueeze(1)), torch.zeros_like(j))
        self._mle(st, w, do)
        st["_count"] = st["_count"].masked_fill(run_mask, 0)


def masked_agent(agent: Agent, envs: int, steps: int, segments: int) -> MaskedAgent:
    """The masked protocol of ``agent``, or a ``NotImplementedError`` naming what is missing."""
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
