"""PPO of :class:`~hcgl_torch.agents.torchrl_batched.BatchedTorchRLAgent`: the rollouts of R
runs since each one's last fit (:class:`RunRollouts`), laid out as the ``[R, E, T]`` batch of
TorchRL's ``GAE`` (per element in time order, padding terminal, the last row of an element
``done``: the trace stops there and bootstraps unless terminated), and the epochs of
minibatches of ``ClipPPOLoss`` (:func:`ppo_fit`), all runs in one call per minibatch.

Per run: the minibatch permutations (drawn from the run's stream), the minibatch size
(``min(batch_size, n_r)``) and count, the advantage normalisation (mean and std over the run's
minibatch, as ``ClipPPOLoss(normalize_advantage=True)`` does for one run) and the gradient-norm
clipping. A run with fewer minibatches than others stops stepping when its own are done.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.torchrl_run_optim import clip_grad_norm_per_run

#: the per-element entries a rollout keeps (``[R, E, ...]`` each)
KEYS = ("observation", "action", "log_prob", "reward", "next_observation", "absorbing", "last", "duration")


class RunRollouts:
    """The cycles stored since each run's last fit (a run's window starts where it last fitted
    or was cleared; cycles no run still needs are dropped)."""

    def __init__(self, runs: int) -> None:
        self.runs = int(runs)
        self.cycles: list[tuple[dict[str, Tensor], Tensor]] = []
        self.offset = 0  # the absolute index of cycles[0]
        self.start = torch.zeros(self.runs, dtype=torch.int64)  # absolute index of each run's first cycle

    def append(self, rows: dict[str, Tensor], mask: Tensor) -> None:
        self.cycles.append((rows, mask))

    def drop(self, runs: Tensor) -> None:
        """Forget what the runs in ``runs`` (bool ``[R]``) stored."""
        self.start = torch.where(runs, self.offset + len(self.cycles), self.start)
        k = int(self.start.min()) - self.offset
        if k > 0:
            del self.cycles[:k]
            self.offset += k

    def sequences(self, runs: Tensor, discrete: bool, action_dim: int, device) -> tuple[TensorDict, Tensor]:  # noqa: ANN001
        """``([R, E, T] TorchRL batch, valid [R, E, T])`` of the runs in ``runs``."""
        index = torch.arange(len(self.cycles)) + self.offset
        masks = torch.stack([m for _, m in self.cycles])  # [C, R, E]
        masks = masks & (index[:, None, None] >= self.start[None, :, None]) & runs[None, :, None]
        counts = masks.sum(0)
        t_max = max(int(counts.max()), 1)
        c, r, e = masks.nonzero(as_tuple=True)
        pos = (masks.cumsum(0) - 1)[c, r, e]
        valid = torch.zeros(self.runs, masks.shape[2], t_max, dtype=torch.bool)
        valid[r, e, pos] = True
        out = {}
        for k in KEYS:
            rows = torch.stack([cyc[k] for cyc, _ in self.cycles])[c, r, e]
            grid = torch.zeros(self.runs, masks.shape[2], t_max, *rows.shape[1:], dtype=rows.dtype)
            grid[r, e, pos] = rows
            out[k] = grid
        # the last valid row of each element ends its trace; padding is terminal with duration 1
        last_row = torch.zeros_like(valid)
        has = counts > 0
        rr, ee = has.nonzero(as_tuple=True)
        last_row[rr, ee, counts[has] - 1] = True
        pad = ~valid
        action = out["action"].round().long().squeeze(-1) if discrete else out["action"].float()
        td = TensorDict(
            {
                "observation": out["observation"].float(),
                "action": action,
                "action_log_prob": out["log_prob"].float(),
                "steps_to_next_obs": torch.where(valid, out["duration"], 1).unsqueeze(-1),
                "next": {
                    "observation": out["next_observation"].float(),
                    "reward": out["reward"].float().unsqueeze(-1),
                    "done": (out["last"] | last_row | pad).unsqueeze(-1),
                    "terminated": (out["absorbing"] | pad).unsqueeze(-1),
                },
            },
            batch_size=valid.shape,
        )
        if not discrete:
            td.set("noise", torch.zeros(*valid.shape, action_dim))
            td.set(("next", "noise"), torch.zeros(*valid.shape, action_dim))
        return td.to(device), valid


def _gather_rows(td: TensorDict, idx: Tensor) -> TensorDict:
    """Rows ``idx`` ``[R, M]`` of each run of a ``[R, N]`` tensordict."""
    def take(x: Tensor) -> Tensor:
        i = idx.reshape(*idx.shape, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:])
        return x.gather(1, i)

    return td.apply(take, batch_size=list(idx.shape))


def _normalised(adv: Tensor, w: Tensor) -> Tensor:
    """Per run: ``(adv - mean) / std`` over the weighted rows (unbiased std, at least 1e-6),
    where a run has more than one row."""
    n = w.sum(1, keepdim=True)
    mean = torch.where(w, adv, 0.0).sum(1, keepdim=True) / n.clamp(min=1)
    var = torch.where(w, (adv - mean) ** 2, 0.0).sum(1, keepdim=True) / (n - 1).clamp(min=1)
    return torch.where(n > 1, (adv - mean) / var.sqrt().clamp(min=1e-6), adv)


def ppo_fit(agent, fitting: Tensor) -> dict[str, Tensor]:  # noqa: ANN001
    """``n_epochs`` of minibatch updates of the runs in ``fitting`` from their rollouts;
    per-run means of the losses over their minibatch steps (NaN: no update)."""
    r_, dev, loss = agent.runs, agent.device, agent.nets.loss
    seq, valid = agent.rollouts.sequences(fitting, agent.discrete, agent.action_dim, dev)
    with torch.no_grad():
        seq = loss.value_estimator(seq)
    flat_valid = valid.reshape(r_, -1)
    n = flat_valid.sum(1)
    n_max = max(int(n.max()), 1)
    # each run's valid rows first (element-major, time order), then padding
    order = torch.argsort((~flat_valid).to(torch.int8), dim=1, stable=True)[:, :n_max]
    flat = _gather_rows(seq.reshape(r_, -1), order.to(dev))
    has = n > 0
    mb = torch.clamp(torch.minimum(n, torch.tensor(agent.batch_size)), min=1)
    n_mb = torch.where(has, (n + mb - 1) // mb, 0)
    params = agent.nets.groups["ppo"]
    sums: dict[str, Tensor] = {}
    count = torch.zeros(r_, dtype=torch.int64)
    for _ in range(agent.n_epochs if bool(has.any()) else 0):
        u = agent.stream.uniform((r_, n_max), has)
        perm = torch.argsort(torch.where(torch.arange(n_max) < n[:, None], u, 2.0), dim=1, stable=True)
        for j in range(int(n_mb.max())):
            active = j < n_mb
            size = torch.where(active, torch.minimum(mb, n - j * mb), 0)
            width = int(size.max())
            m = torch.arange(width)
            w = m[None, :] < size[:, None]
            pos = torch.where(w, j * mb[:, None] + m[None, :], 0)  # padding repeats the run's first row
            batch = _gather_rows(flat, perm.gather(1, pos).to(dev))
            wd = w.to(dev)
            batch.set("advantage", _normalised(batch.get("advantage").squeeze(-1), wd).unsqueeze(-1))
            out = loss(batch)
            per_run = {k: torch.where(wd, v.reshape(r_, width), 0.0).sum(1) / wd.sum(1).clamp(min=1)
                       for k, v in out.items() if k.startswith("loss_")}
            agent.optim.zero_grad()
            sum(torch.where(active.to(dev), v, 0.0).sum() for v in per_run.values()).backward()
            clip_grad_norm_per_run(params, agent.max_grad_norm, r_)
            agent.optim.step({"ppo": active.to(dev)})
            for k, v in per_run.items():
                sums[k] = sums.get(k, torch.zeros(r_, dtype=torch.float64)) + torch.where(
                    active, v.detach().double().cpu(), 0.0)
            count += active.to(torch.int64)
    agent.n_updates = agent.n_updates + count
    return {k: torch.where(count > 0, v / count.clamp(min=1), float("nan")).float() for k, v in sums.items()}
