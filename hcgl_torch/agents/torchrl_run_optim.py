"""Per-run optimisation of run-stacked parameters: Adam whose step counts and updates are per
run and masked (a run that does not update this step keeps its parameters, moments and step
count, as it would alone), gradient-norm clipping per run, and masked soft target updates.

Every parameter comes with its run dim (0 for ``[R, ...]`` weights, 1 for a TorchRL loss's
Q-ensemble ``[num_q, R, ...]``).
"""

from __future__ import annotations

import torch
from torch import Tensor


def run_view(mask: Tensor, like: Tensor, dim: int) -> Tensor:
    """``mask`` ``[R]`` shaped to broadcast against ``like`` along its run dim ``dim``."""
    shape = [1] * like.dim()
    shape[dim] = -1
    return mask.reshape(shape)


class RunAdam:
    """Adam (PyTorch's update, bias-corrected) on groups of run-stacked parameters.

    :param groups: ``{group: [(parameter, run_dim), ...]}``; each group has its own per-run
        step counts and is stepped with its own run mask.
    :param runs: R.
    :param lr: learning rate.
    :param betas: Adam's moment decays.
    :param eps: Adam's epsilon.
    """

    def __init__(self, groups: dict[str, list[tuple[Tensor, int]]], runs: int, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.groups, self.runs = groups, int(runs)
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        device = next(p for g in groups.values() for p, _ in g).device
        self.steps = {g: torch.zeros(self.runs, dtype=torch.float64, device=device) for g in groups}
        self.moments = {g: [(torch.zeros_like(p), torch.zeros_like(p)) for p, _ in ps] for g, ps in groups.items()}

    def zero_grad(self) -> None:
        for ps in self.groups.values():
            for p, _ in ps:
                p.grad = None

    @torch.no_grad()
    def step(self, masks: dict[str, Tensor]) -> None:
        """One Adam step of the runs in ``masks[group]`` (bool ``[R]``) for each group."""
        b1, b2 = self.betas
        every_run: list = []  # the groups every run of which steps: one _step_all for all of them
        for g, ps in self.groups.items():
            mask = masks[g]
            if not bool(mask.any()):
                continue
            every = bool(mask.all())  # the common case: no masking needed
            steps = self.steps[g] + mask.to(torch.float64)
            self.steps[g] = steps
            safe = steps.clamp(min=1.0)
            step_size = (self.lr / (1.0 - b1**safe)).to(torch.float32)
            bc2_sqrt = (1.0 - b2**safe).sqrt().to(torch.float32)
            live = [(p, dim, m, v) for (p, dim), (m, v) in zip(ps, self.moments[g]) if p.grad is not None]
            if every:
                every_run += [(p, m, v, run_view(step_size, p, d), run_view(bc2_sqrt, p, d)) for p, d, m, v in live]
                continue
            for p, dim, m, v in live:
                grad = p.grad
                # torch.optim.Adam's update: lerp, addcmul, (sqrt(v) / sqrt(bc2) + eps), p - lr/bc1 m/denom
                new_m = m.lerp(grad, 1.0 - b1)
                new_v = (v * b2).addcmul_(grad, grad, value=1.0 - b2)
                denom = (new_v.sqrt() / run_view(bc2_sqrt, p, dim)).add_(self.eps)
                new_p = p - run_view(step_size, p, dim) * (new_m / denom)
                keep = run_view(mask, p, dim)
                m.copy_(torch.where(keep, new_m, m))
                v.copy_(torch.where(keep, new_v, v))
                p.copy_(torch.where(keep, new_p, p))
        self._step_all(every_run)

    def _step_all(self, live: list) -> None:
        """The same update for every run of ``live`` (``(param, exp_avg, exp_avg_sq, step size,
        sqrt of the second bias correction)``, the last two shaped to the parameter) at once,
        with ``torch._foreach_*`` (what ``torch.optim.Adam(foreach=True)`` uses; on the CPU each
        is the per-tensor op, so the numbers do not depend on how the tensors are grouped): a
        few calls for all the groups instead of several per tensor."""
        if not live:
            return
        b1, b2 = self.betas
        params, ms, vs, step_sizes, bc2s = (list(x) for x in zip(*live))
        grads = [p.grad for p in params]
        torch._foreach_lerp_(ms, grads, 1.0 - b1)
        torch._foreach_mul_(vs, b2)
        torch._foreach_addcmul_(vs, grads, grads, value=1.0 - b2)
        denom = torch._foreach_sqrt(vs)
        torch._foreach_div_(denom, bc2s)
        torch._foreach_add_(denom, self.eps)
        update = torch._foreach_div(ms, denom)
        torch._foreach_mul_(update, step_sizes)
        torch._foreach_sub_(params, update)

    def state_dict(self) -> dict:
        return {"steps": {g: s.clone() for g, s in self.steps.items()},
                "moments": {g: [[m.clone(), v.clone()] for m, v in ms] for g, ms in self.moments.items()}}

    def load_state_dict(self, state: dict) -> None:
        for g in self.groups:
            self.steps[g] = state["steps"][g].clone().to(self.steps[g].device)
            for (m, v), (sm, sv) in zip(self.moments[g], state["moments"][g]):
                m.copy_(sm)
                v.copy_(sv)


@torch.no_grad()
def clip_grad_norm_per_run(params: list[tuple[Tensor, int]], max_norm: float, runs: int) -> Tensor:
    """Scale each run's gradients so that their joint norm is at most ``max_norm`` (what
    ``nn.utils.clip_grad_norm_`` does for one run's parameters); returns the norms ``[R]``."""
    sq = torch.zeros(runs, dtype=torch.float32)
    for p, dim in params:
        if p.grad is not None:
            g = p.grad.movedim(dim, 0).reshape(runs, -1)
            sq = sq.to(g.device) + g.pow(2).sum(1)
    norm = sq.sqrt()
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for p, dim in params:
        if p.grad is not None:
            p.grad.mul_(run_view(scale, p.grad, dim))
    return norm


@torch.no_grad()
def soft_update(pairs: list[tuple[Tensor, Tensor, int]], tau: float, mask: Tensor) -> None:
    """``target <- target + tau (online - target)`` (TorchRL's ``SoftUpdate``) for the runs in
    ``mask``; ``pairs`` are ``(online, target, run_dim)``."""
    if not pairs or not bool(mask.any()):
        return
    if bool(mask.all()):
        torch._foreach_lerp_([t for _, t, _ in pairs], [o for o, _, _ in pairs], tau)
        return
    for online, target, dim in pairs:
        target.copy_(torch.where(run_view(mask, target, dim), torch.lerp(target, online, tau), target))
