"""Episodic agents: each run learns from a batch of whole segments, a statistic and a return each.

A segment is a sub-episode, or the part of one between fits. Each element keeps its running
return ``_ret`` (float64, the agent's ``gamma``, the discount ``_disc`` restarting at each
segment) and its stored steps ``_steps``, next to what the subclass keeps per element. A
segment that ends is appended with its statistics (:meth:`EpisodicAgent.segment_values`) to its
run's batch: the slots of the :class:`~hcgl_torch.agents.state.Layout` (``_buf_j`` the returns,
``_count`` of them used; grown by doubling on the Runner, ``N + 1`` fixed ones in the masked
engine), by :func:`~hcgl_torch.agents.state.append_slots`. A fit reads the batch, and
``after_fit_s`` empties it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hcgl_torch.agents.state import StateAgent, append_slots

F64 = torch.float64


class EpisodicAgent(StateAgent):
    """The segment bookkeeping of :class:`~hcgl_torch.agents.black_box.BlackBoxAgent` (a
    segment's policy parameters) and :class:`~hcgl_torch.agents.reinforce.EpisodicPolicyGradient`
    (its score), written once.

    Subclasses give :meth:`segment_state`, :meth:`segment_values`, :meth:`param_keys`,
    ``start_s``, ``act_s``, ``update_s`` and ``_rebuild`` (which their ``__init__`` calls).

    :param policy: the policy (its ``action_dim`` is checked at set-up).
    :param runs: R, number of independent runs.
    :param gamma: the agent's discount for ``J``.
    :param fit_partial: at a fit, an in-flight segment with a stored step joins this batch as
        it is and continues as a fresh segment (:meth:`cut_s`; the Runner only).
    :param dtype: dtype of the parameters (default: the environment's, float32 until the control
        graph sets it, :meth:`~hcgl_torch.agents.base.Agent.adopt_dtype`).
    """

    #: :func:`~hcgl_torch.agents.state.append_slots` writes the fixed slot buffers in place (only where
    #: ``store_s`` alone ends segments, not the masked reset pass's ``start_s``)
    slots_in_place = False

    def __init__(self, policy: nn.Module, runs: int, gamma: float, fit_partial: bool,
                 dtype: torch.dtype | None) -> None:
        super().__init__(runs, gamma, dtype)
        self.policy = policy
        self.fit_partial = bool(fit_partial)

    # ------------------------------------------------------------------ to override
    def segment_state(self, envs: int, cap: int) -> dict[str, Tensor]:
        """The subclass's statistics: per element, and its slot buffers ``[R, cap, ...]``."""
        raise NotImplementedError

    def segment_values(self, st: dict) -> dict[str, Tensor]:
        """What a segment's end appends: ``[R, E, ...]`` per slot buffer (:attr:`slot_keys`)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the bookkeeping, over st
    def init_state(self, envs: int) -> dict[str, Tensor]:
        R, E, cap = self.runs, envs, max(8, 2 * envs)
        dev = next(iter(self.param_keys().values())).device
        return {"_ret": torch.zeros(R, E, dtype=F64, device=dev),  # J so far
                "_disc": torch.ones(R, E, dtype=F64, device=dev),  # gamma^t of the next step
                "_steps": torch.zeros(R, E, dtype=torch.int64, device=dev),  # steps stored in the segment
                "_count": torch.zeros(R, dtype=torch.int64, device=dev),  # segments in each run's batch
                "_buf_j": torch.zeros(R, cap, dtype=F64, device=dev), **self.segment_state(envs, cap)}

    def store_s(self, st: dict, tr: dict, mask: Tensor) -> None:
        r = tr["reward"].reshape(mask.shape).to(F64)
        st["_ret"] = torch.where(mask, st["_ret"] + st["_disc"] * r, st["_ret"])
        if self.gamma != 1.0:  # an undiscounted return keeps disc = 1
            st["_disc"] = torch.where(mask, st["_disc"] * self.gamma, st["_disc"])
        st["_steps"] = st["_steps"] + mask.to(torch.int64)
        self._end(st, mask & tr["last"].reshape(mask.shape).to(torch.bool))

    def after_fit_s(self, st: dict, run_mask: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(run_mask, 0)

    def clear_s(self, st: dict, runs: Tensor) -> None:
        st["_count"] = st["_count"].masked_fill(runs, 0)
        self._restart(st, runs.unsqueeze(1).expand_as(st["_steps"]))

    def cut_s(self, st: dict, run_mask: Tensor) -> None:
        self._end(st, (st["_steps"] > 0) & run_mask.reshape(self.runs, 1))

    def _end(self, st: dict, end: Tensor) -> None:
        """Append the segments of the elements in ``end [R, E]`` to their runs' batches (a write
        past slot ``N - 1`` of the fixed layout sets ``st["overflow"]``) and restart them."""
        if append_slots(st, self.layout, end, "_count", self.segment_values(st), in_place=self.slots_in_place):
            self._restart(st, end)

    def _restart(self, st: dict, mask: Tensor) -> None:
        """Start the segments of the elements in ``mask [R, E]`` afresh."""
        st["_ret"] = st["_ret"].masked_fill(mask, 0.0)
        st["_disc"] = st["_disc"].masked_fill(mask, 1.0)
        st["_steps"] = st["_steps"].masked_fill(mask, 0)
