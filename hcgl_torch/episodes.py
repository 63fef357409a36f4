"""The episode bookkeeping of a control cycle, written once for both engines.

The event-driven :class:`~hcgl_torch.runner.Runner` and the masked engine's traced cycle
(:mod:`hcgl_torch.engine.cycle`) call these on ``[R, E]`` masks (R runs, E elements per run):
which episodes end and are counted, the sums they add to their run, and which elements start
the run's next episodes (``docs/semantics.md``, "Episodes and quotas"). Both are pure tensor
functions without host syncs, so the masked engine traces them as they are; the Runner skips
them on cycles where no episode ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Phase:
    """One learn (``learning=True``) or evaluate call: ``episodes`` per run."""

    learning: bool
    episodes: int


@dataclass
class EpisodeStats:
    """Per-run results of a learn/evaluate call (all ``[R]``).

    ``J``: mean discounted return (env gamma) of the counted episodes; ``L``: mean length;
    ``episodes``: episodes counted; ``steps``: env steps taken by live elements;
    ``busy_cycles``: cycles in which the run had a live element (the call's length had the
    run not waited for the others).
    """

    J: Tensor
    L: Tensor
    episodes: Tensor
    steps: Tensor
    busy_cycles: Tensor | None = None


def add_ended(ended: Tensor, ret: Tensor, length: Tensor, sum_j: Tensor, sum_l: Tensor,
              counts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The run sums ``sum_j``, ``sum_l``, ``counts`` ``[R]`` with the episodes ``ended [R, E]``
    added: their discounted returns ``ret`` and lengths ``length`` (``[R, E]``)."""
    return (sum_j + torch.where(ended, ret, 0.0).sum(1), sum_l + torch.where(ended, length, 0).sum(1),
            counts + ended.sum(1))


def episode_starts(ended: Tensor, still_playing: Tensor, left: Tensor, rounds: bool,
                   learning: bool | Tensor) -> Tensor:
    """The elements ``[R, E]`` that start one of their run's next episodes this cycle.

    ``ended``: the elements whose episode ended; ``still_playing``: those still in one;
    ``left [R, 1]``: the episodes the run has not started yet. An element whose episode ended
    takes the next one while any is left, lowest index first. With ``rounds``, a learning run
    (``learning``: a bool, or ``[R, E]``) instead starts a round when none of its elements is in
    an episode: elements ``0 .. left - 1`` together."""
    by_end = ended & (torch.cumsum(ended, 1) <= left)
    if not rounds or learning is False:
        return by_end
    element = torch.arange(ended.shape[1], device=ended.device).unsqueeze(0)
    in_rounds = ~still_playing.any(1, keepdim=True) & (element < left)
    return in_rounds if learning is True else torch.where(learning, in_rounds, by_end)
