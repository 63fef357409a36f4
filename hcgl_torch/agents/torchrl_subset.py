"""The k-run copy of a run-stacked agent's learning state that a gradient step of only k < R
active runs is computed on.

A gradient step over all R run-stacked networks costs R runs' work even when only k runs
update (their fits are not aligned: runs store different numbers of transitions, start
learning at different times, or one run fits alone). :class:`RunSubsets` keeps, per k, the
same TorchRL loss built for k runs (:class:`~hcgl_torch.agents.torchrl_batched_losses.RunLosses`)
and its :class:`~hcgl_torch.agents.torchrl_run_optim.RunAdam`: :meth:`RunSubsets.enter`
copies the k runs' parameters, targets, Adam moments and step counts into it,
:meth:`RunSubsets.leave` copies the updated values back. Each run's numbers are computed
from its own rows only, so a run's update is the one it gets in the full call (to float
rounding of the run-stacked matmuls) and the other runs are untouched.

Examples:
    >>> import torch
    >>> from hcgl_torch.agents.torchrl_batched_losses import build_dqn
    >>> from hcgl_torch.rng import RunRNG, seeds_for_runs
    >>> build = lambda k, rng: build_dqn(2, 3, hidden=(8,), runs=k, device=torch.device("cpu"), rng=rng,
    ...                                  gamma=0.9, loss_kwargs={})
    >>> full = build(4, RunRNG(seeds_for_runs(0, 4)))
    >>> subsets = RunSubsets(build, lr=1e-3, runs=4)
    >>> subsets.rows(torch.tensor([False, True, False, True])).tolist()
    [1, 3]
    >>> adam = RunAdam(full.groups, 4, 1e-3)
    >>> nets, optim = subsets.enter(full, adam, torch.tensor([1, 3]))
    >>> p, _ = nets.groups["q"][0]
    >>> torch.equal(p, full.groups["q"][0][0][[1, 3]])
    True
    >>> subsets.leave(full, adam, torch.tensor([1, 3]))
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from hcgl_torch.agents.torchrl_batched_losses import RunLosses
from hcgl_torch.agents.torchrl_run_optim import RunAdam
from hcgl_torch.rng import RunRNG


class RunSubsets:
    """Per k, a k-run copy of the agent's networks and optimiser.

    :param build: ``build(k, rng)`` -> the algorithm's :class:`RunLosses` for k runs (its
        initial weights are overwritten at every :meth:`enter`; ``rng`` is a throwaway stream,
        so building one never moves the agent's own streams).
    :param lr: the agent's Adam learning rate.
    :param runs: R.
    :param ladder: how many copy sizes are kept (their memory is at most ``(ladder + 1) / 2``
        times the agent's networks and Adam state).
    """

    def __init__(self, build: Callable[[int, RunRNG], RunLosses], lr: float, *, runs: int, ladder: int = 8) -> None:
        self.build, self.lr, self.runs, self.ladder = build, float(lr), int(runs), int(ladder)
        self.cache: dict[int, tuple[RunLosses, RunAdam]] = {}
        self.current: tuple[RunLosses, RunAdam] | None = None

    def rows(self, active: Tensor) -> Tensor | None:
        """The runs a step of the runs in ``active`` (bool ``[R]``) is computed on: the active
        ones and, to round their count up to the next of ``ceil(R j / ladder)`` (j = 1 ..
        ``ladder``; at most ``ladder`` copies are kept), the first inactive ones (masked in the
        step); None where that is all R."""
        k = int(active.sum())
        size = next(s for s in (math.ceil(self.runs * j / self.ladder) for j in range(1, self.ladder + 1)) if s >= k)
        if size >= self.runs:
            return None
        pad = (~active).nonzero().squeeze(1)[: size - k]
        return torch.cat([active.nonzero().squeeze(1), pad]).sort().values

    def _get(self, k: int) -> tuple[RunLosses, RunAdam]:
        if k not in self.cache:
            nets = self.build(k, RunRNG(torch.zeros(k, dtype=torch.int64)))
            self.cache[k] = (nets, RunAdam(nets.groups, k, self.lr))
        return self.cache[k]

    @torch.no_grad()
    def enter(self, full: RunLosses, optim: RunAdam, rows: Tensor) -> tuple[RunLosses, RunAdam]:
        """Copy runs ``rows`` (int64 ``[k]``, increasing: :meth:`rows`) of ``full`` and ``optim`` into the k-run
        copy; returns it."""
        nets, sub_optim = self.current = self._get(int(rows.numel()))
        sub_optim.lr, sub_optim.betas, sub_optim.eps = optim.lr, optim.betas, optim.eps
        for g, ps in full.groups.items():
            for (p, dim), (q, _), (m, v), (qm, qv) in zip(ps, nets.groups[g], optim.moments[g], sub_optim.moments[g]):
                q.copy_(p.index_select(dim, rows))
                qm.copy_(m.index_select(dim, rows))
                qv.copy_(v.index_select(dim, rows))
            sub_optim.steps[g] = optim.steps[g].index_select(0, rows.to(optim.steps[g].device))
        for g, pairs in full.targets.items():
            for (_, t, dim), (_, qt, _) in zip(pairs, nets.targets[g]):
                qt.copy_(t.index_select(dim, rows))
        return nets, sub_optim

    @torch.no_grad()
    def leave(self, full: RunLosses, optim: RunAdam, rows: Tensor) -> None:
        """Write the k-run copy's parameters, targets and Adam state back into runs ``rows``."""
        nets, sub_optim = self.current
        self.current = None
        for g, ps in full.groups.items():
            for (p, dim), (q, _), (m, v), (qm, qv) in zip(ps, nets.groups[g], optim.moments[g], sub_optim.moments[g]):
                p.index_copy_(dim, rows, q)
                m.index_copy_(dim, rows, qm)
                v.index_copy_(dim, rows, qv)
            optim.steps[g].index_copy_(0, rows.to(optim.steps[g].device), sub_optim.steps[g])
        for g, pairs in full.targets.items():
            for (_, t, dim), (_, qt, _) in zip(pairs, nets.targets[g]):
                t.index_copy_(dim, rows, qt)
