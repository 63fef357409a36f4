"""Replay storage with a run dimension: plain tensors ``[R, capacity, ...]``, one write cursor
and one size per run (runs store different numbers of transitions), uniform sampling of each
run's own transitions from the run's own stream (:class:`~hcgl_torch.rng.RunRNG`).

The tensors grow by doubling up to ``capacity`` (a 10^6 capacity for 32 runs is allocated only
as far as it is used), and :meth:`RunReplay.state_dict` holds the used slots only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.rng import RunRNG

#: the stored fields (``[R, capacity, ...]`` each)
FIELDS = ("observation", "action", "reward", "next_observation", "absorbing", "last", "duration")


class RunReplay:
    """Ring buffers of R runs.

    :param runs: R.
    :param capacity: transitions kept per run (the oldest are overwritten).
    :param obs_dim: observation size.
    :param action_dim: action size (1 for a discrete action index, stored as int64).
    :param discrete: store the action as an int64 index.
    :param device: device of the tensors.

    Examples:
        >>> from hcgl_torch.rng import RunRNG, seeds_for_runs
        >>> buf = RunReplay(2, capacity=4, obs_dim=1, action_dim=1)
        >>> t = {k: torch.zeros(2, 3, 1) for k in ("observation", "action", "next_observation")}
        >>> t |= {"reward": torch.ones(2, 3), "absorbing": torch.zeros(2, 3, dtype=torch.bool),
        ...       "last": torch.zeros(2, 3, dtype=torch.bool), "duration": torch.ones(2, 3, dtype=torch.int64)}
        >>> buf.extend(t, torch.tensor([[True, True, False], [True, False, False]]))
        >>> buf.size.tolist()
        [2, 1]
        >>> buf.sample(5, RunRNG(seeds_for_runs(0, 2)))["observation"].shape
        torch.Size([2, 5, 1])
    """

    def __init__(self, runs: int, capacity: int, obs_dim: int, action_dim: int, *, discrete: bool = False,
                 device: torch.device | str = "cpu") -> None:
        self.runs, self.capacity = int(runs), int(capacity)
        if self.capacity < 1:
            raise ValueError(f"buffer_size must be >= 1, got {capacity}")
        self.obs_dim, self.action_dim, self.discrete = int(obs_dim), int(action_dim), bool(discrete)
        self.device = torch.device(device)
        self.cursor = torch.zeros(self.runs, dtype=torch.int64, device=self.device)
        self.size = torch.zeros(self.runs, dtype=torch.int64, device=self.device)
        self.data: dict[str, Tensor] = self._empty(0)
        self._rows: tuple[Tensor, Tensor] | None = None

    def _empty(self, n: int) -> dict[str, Tensor]:
        r, d = self.runs, self.device
        f = torch.float32
        return {
            "observation": torch.zeros(r, n, self.obs_dim, dtype=f, device=d),
            "action": torch.zeros(r, n, self.action_dim, dtype=torch.int64 if self.discrete else f, device=d),
            "reward": torch.zeros(r, n, dtype=f, device=d),
            "next_observation": torch.zeros(r, n, self.obs_dim, dtype=f, device=d),
            "absorbing": torch.zeros(r, n, dtype=torch.bool, device=d),
            "last": torch.zeros(r, n, dtype=torch.bool, device=d),
            "duration": torch.ones(r, n, dtype=torch.int64, device=d),
        }

    @property
    def allocated(self) -> int:
        return self.data["reward"].shape[1]

    def _grow(self, needed: int) -> None:
        if needed <= self.allocated:
            return
        n = min(self.capacity, max(needed, 2 * self.allocated, 256))
        new = self._empty(n)
        for k, v in self.data.items():
            new[k][:, : v.shape[1]] = v
        self.data = new

    def extend(self, transition, mask: Tensor) -> None:  # noqa: ANN001
        """Append the elements in ``mask`` ``[R, E]`` of ``transition`` (``[R, E, ...]`` entries
        named as :data:`FIELDS`; ``duration`` may be missing: 1), each run in element order."""
        mask = mask.to(device=self.device, dtype=torch.bool)
        every = bool(mask.all())  # the common case (every element stores): no gather of the rows
        counts = torch.full((self.runs,), mask.shape[1], dtype=torch.int64, device=self.device) if every \
            else mask.sum(1)
        if not (every or bool(counts.any())):
            return
        self._grow(int((self.size + counts).max()))
        # slot of the k-th stored element of run r: cursor[r] + k (mod capacity)
        if every:
            runs, elems = self._all_rows(mask.shape[1])
            slots = (self.cursor[:, None] + elems) % self.capacity
        else:
            order = mask.to(torch.int64).cumsum(1) - 1
            runs, elems = mask.nonzero(as_tuple=True)
            slots = (self.cursor[runs] + order[runs, elems]) % self.capacity
        for k in FIELDS:
            v = transition.get(k, None) if k == "duration" else transition[k]
            if v is None:
                v = torch.ones(mask.shape, dtype=torch.int64)
            v = v.to(self.device)
            if not every:
                v = v[runs, elems]
            if k == "action" and self.discrete:
                v = v.round()
            store = self.data[k]
            store[runs, slots] = v.reshape(*slots.shape, *store.shape[2:]).to(store.dtype)
        self.cursor = (self.cursor + counts) % self.capacity
        self.size = torch.minimum(self.size + counts, torch.full_like(self.size, self.capacity))

    def _all_rows(self, envs: int) -> tuple[Tensor, Tensor]:
        """``(run index [R, 1], element index [1, E])``: the rows of an extend where every element stores."""
        rows = self._rows
        if rows is None or rows[1].shape[1] != envs:
            rows = self._rows = (torch.arange(self.runs, device=self.device)[:, None],
                                 torch.arange(envs, device=self.device)[None, :])
        return rows

    def sample(self, batch_size: int, rng: RunRNG, active: Tensor | None = None) -> dict[str, Tensor]:
        """``batch_size`` uniform draws (with replacement) of each run's stored transitions:
        ``{field: [R, batch_size, ...]}``. Run r draws from ``rng`` iff ``active[r]``; a run with
        nothing stored gets slot 0 (garbage the caller masks out)."""
        high = self.size.clamp(min=1)[:, None].cpu()
        idx = rng.integers(high, (self.runs, int(batch_size)), active).to(self.device)
        return {k: v.gather(1, idx.reshape(*idx.shape, *([1] * (v.dim() - 2))).expand(-1, -1, *v.shape[2:]))
                for k, v in self.data.items()}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """The used slots (``[R, max(size), ...]``), cursors and sizes: tensors only."""
        used = int(self.size.max()) if self.runs else 0
        return {"cursor": self.cursor.clone(), "size": self.size.clone(),
                "data": {k: v[:, :used].clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        data = state["data"]
        used = data["reward"].shape[1]
        if data["reward"].shape[0] != self.runs or used > self.capacity:
            raise ValueError(f"replay state for {data['reward'].shape[0]} runs x {used} slots; "
                             f"this buffer holds {self.runs} runs x {self.capacity}")
        self.data = self._empty(0)
        self._grow(used)
        for k, v in data.items():
            self.data[k][:, :used] = v.to(self.device)
        self.cursor = state["cursor"].to(self.device).clone()
        self.size = state["size"].to(self.device).clone()

    def batch(self, rows: dict[str, Tensor], discrete: bool) -> TensorDict:
        """Sampled rows as TorchRL's transition layout ``[R, B]``: ``observation``, ``action``,
        ``steps_to_next_obs`` (= duration), ``("next", observation | reward | done | terminated)``."""
        r, b = rows["reward"].shape
        action = rows["action"].reshape(r, b) if discrete else rows["action"]
        return TensorDict(
            {
                "observation": rows["observation"],
                "action": action,
                "steps_to_next_obs": rows["duration"].unsqueeze(-1),
                "next": {
                    "observation": rows["next_observation"],
                    "reward": rows["reward"].unsqueeze(-1),
                    "done": rows["last"].unsqueeze(-1),
                    "terminated": rows["absorbing"].unsqueeze(-1),
                },
            },
            batch_size=[r, b],
            device=self.device,
        )
