"""The episode bookkeeping of a control cycle, written once for both execution paths.

:func:`advance` is the cycle's bookkeeping after its graph pass, on the call's state
:func:`start_runs` makes (``[R, E]`` masks and ``[R]`` sums: R runs, E elements per run):
returns and lengths, which episodes end and what they add to their run's sums, which
elements start the run's next episodes (:func:`episode_starts`), which runs' phase ends and
which move on to their next phase (``docs/semantics.md``, "Episodes and quotas", "Runs on
their own"). It is pure tensor code: the masked engine's
traced cycle (:meth:`~hcgl_torch.engine.masked_path.MaskedEngine._masked_cycle`) runs it as it is; the event-driven
:class:`~hcgl_torch.runner.Runner` passes ``host=True``, which skips on host branches what no
element needs (most cycles no episode ends). On the host, after a cycle where some run's
phase ended, :func:`file_ended` files its sums and :func:`call_stats` makes the call's results.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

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


#: a run's sums over its current phase, and their dtypes
SUMS = {"counts": torch.int64, "sum_j": torch.float64, "sum_l": torch.float64, "steps": torch.int64,
        "busy": torch.int64}


class Plan(NamedTuple):
    """A call's phases as tensors, indexed by phase: ``episodes [P + 2]`` and ``learning [P + 2]``
    (the two entries past the last phase: none, 0 episodes, not learning)."""

    episodes: Tensor
    learning: Tensor

    @classmethod
    def of(cls, phases: list[Phase]) -> Plan:
        """The plan of ``phases`` (``ValueError`` where a phase has no episode)."""
        if any(ph.episodes < 1 for ph in phases):
            raise ValueError(f"every learn/evaluate call needs n_episodes >= 1, got {[ph.episodes for ph in phases]}")
        return cls(torch.tensor([ph.episodes for ph in phases] + [0, 0]),
                   torch.tensor([ph.learning for ph in phases] + [False, False]))


def start_runs(plan: Plan, runs: int, batch: torch.Size, device: torch.device | None = None) -> dict[str, Tensor]:
    """The bookkeeping state ``run`` of a call's start (every run in phase 0, its first
    elements in an episode), which :func:`advance` updates every cycle: per element
    ``playing [R, E]``, the episode's ``ret`` / ``disc`` / ``length`` and ``learning`` (``[*batch]``);
    per run the episodes ``started`` and ``target`` ed in the current phase, the next phase's
    ``next_target`` / ``next_learning``, ``finished`` (no phase left), ``moved`` (the phase ended
    in the last cycle), the phase's :data:`SUMS` and, under ``done_<sum>``, the sums of the
    phase that ended last."""
    E, dev = batch.numel() // runs, device
    target = plan.episodes[0].expand(runs).to(dev, copy=True)
    playing = torch.arange(E, device=dev).unsqueeze(0) < target.unsqueeze(1)
    no = torch.zeros(runs, dtype=torch.bool, device=dev)
    run = {"playing": playing, "started": playing.sum(1), "target": target,
           "next_target": plan.episodes[1].expand(runs).to(dev, copy=True), "finished": no, "moved": no.clone(),
           "ret": torch.zeros(batch, dtype=torch.float64, device=dev),
           "disc": torch.ones(batch, dtype=torch.float64, device=dev),
           "length": torch.zeros(batch, dtype=torch.int64, device=dev),
           "learning": torch.full(batch, bool(plan.learning[0]), device=dev),
           "next_learning": plan.learning[1].expand(runs).to(dev, copy=True)}
    for k, dt in SUMS.items():  # distinct tensors: a compiled cycle is specialised on aliasing
        run[k], run["done_" + k] = torch.zeros(runs, dtype=dt, device=dev), torch.zeros(runs, dtype=dt, device=dev)
    return run


def advance(run: dict[str, Tensor], done: Tensor, reward: Tensor, *, gamma: float, rounds: bool,
            learning: bool | Tensor, moves: bool = True, drop: Callable[[Tensor], None] | None = None,
            ended_hook: Callable[[], None] | None = None, all_live: bool = False,
            host: bool = False) -> Tensor | None:
    """One cycle's episode bookkeeping (``docs/semantics.md``), after its graph pass: update
    ``run`` (:func:`start_runs`) and return the elements ``[R, E]`` that start an episode
    (the partial reset and the reset pass's), or ``None`` where ``host`` and none ended.

    The returns and lengths advance; the episodes that ended (``done [*batch]`` where playing)
    are added to their run's sums; the elements that start the run's next episodes are
    chosen (:func:`episode_starts`); a run with no element left in an episode ended its phase:
    its sums go to ``done_<sum>`` and restart, and (``moves``) it starts its next phase's
    episodes, all its elements reset, its learning flag becomes the next phase's and
    ``drop(runs)`` drops its blocks' partial fit batches; without a next phase it is
    ``finished``.

    :param reward: ``[*batch]``, the env's reward of the cycle.
    :param gamma: the discount of the returns.
    :param rounds: learning runs start their episodes in rounds (:func:`episode_starts`).
    :param learning: the cycle's learning flag, a bool or a ``[*batch]`` mask.
    :param ended_hook: called after the sums, before the starts (a callback's masked form).
    :param all_live: a host fact: every element is in an episode (fewer ops).
    :param host: the event-driven path: host branches skip what no element needs (the masked
        path computes everything under masks)."""
    playing = run["playing"]
    R, E = playing.shape
    ret = run["ret"] + run["disc"] * reward
    disc = run["disc"] * gamma
    length = run["length"] + 1
    done = done.reshape(R, E)
    if all_live:
        run["steps"], run["busy"] = run["steps"] + E, run["busy"] + 1
        ended = done
    else:
        run["steps"], run["busy"] = run["steps"] + playing.sum(1), run["busy"] + playing.any(1)
        ended = done & playing
    if host and not bool(ended.any()):
        # nothing is counted, started or reset: every run has an element in an episode (a
        # run's last end moves it on at once), and an idle element's stale values are cleared
        # when it starts again
        run["ret"], run["disc"], run["length"] = ret, disc, length
        run["moved"] = torch.zeros_like(run["finished"])
        return None
    run["sum_j"] = run["sum_j"] + torch.where(ended, ret.reshape(R, E), 0.0).sum(1)
    run["sum_l"] = run["sum_l"] + torch.where(ended, length.reshape(R, E), 0).sum(1)
    run["counts"] = run["counts"] + ended.sum(1)
    if ended_hook is not None:
        ended_hook()
    still = playing & ~ended
    if isinstance(learning, Tensor):
        learning = learning.reshape(R, E)
    start = episode_starts(ended, still, (run["target"] - run["started"]).unsqueeze(1), rounds, learning)
    run["started"] = run["started"] + start.sum(1)
    playing = still | start
    over = ~playing.any(1) & ~run["finished"]  # the runs whose phase just ended
    run["moved"] = over
    if not host or bool(over.any()):
        for k in SUMS:
            run["done_" + k] = run[k]
            run[k] = run[k].masked_fill(over, 0)
        nxt = run["next_target"]
        run["finished"] = run["finished"] | (over & (nxt == 0))
        if moves:
            moving = over & (nxt > 0)
            new = moving.unsqueeze(1) & (torch.arange(E, device=nxt.device).unsqueeze(0) < nxt.unsqueeze(1))
            run["target"] = torch.where(over, nxt, run["target"])
            run["started"] = torch.where(over, new.sum(1), run["started"])
            run["learning"] = torch.where(over.unsqueeze(1), run["next_learning"].unsqueeze(1),
                                          run["learning"].reshape(R, E)).reshape(run["learning"].shape)
            playing = playing | new
            start = start | moving.unsqueeze(1)  # a run moving on resets all its elements
            if drop is not None:
                drop(moving)
    run["playing"] = playing
    fresh = done.reshape(ret.shape) | start.reshape(ret.shape)
    run["ret"], run["disc"], run["length"] = ret.masked_fill(fresh, 0.0), disc.masked_fill(fresh, 1.0), \
        length.masked_fill(fresh, 0)
    return start


def file_ended(run: dict[str, Tensor], out: dict[str, Tensor], phase: Tensor) -> tuple[Tensor, Tensor]:
    """On the host, after a cycle where some run's phase ended (``run["moved"]``): file their
    ``done_<sum>`` under their phase in ``out`` (``[P, R]`` each, by :data:`SUMS` key).
    Returns the moved runs ``[R]`` (a copy) and the phases ``[R]`` they are in after the move."""
    moved = run["moved"].cpu().clone()
    rows = moved.nonzero().squeeze(1)
    for k in SUMS:
        out[k][phase[rows], rows] = run["done_" + k][rows.to(run[k].device)].to(out[k].dtype).cpu()
    return moved, phase + moved.to(torch.int64)


def call_stats(out: dict[str, Tensor]) -> list[EpisodeStats]:
    """Each phase's :class:`EpisodeStats` from the sums ``out`` (:func:`file_ended`)."""
    n = out["counts"].clamp(min=1).to(torch.float64)
    return [EpisodeStats(J=out["sum_j"][p] / n[p], L=out["sum_l"][p] / n[p], episodes=out["counts"][p],
                         steps=out["steps"][p], busy_cycles=out["busy"][p]) for p in range(len(n))]
