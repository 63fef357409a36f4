"""The cycle's episode bookkeeping (``hcgl_torch.episodes.advance``), written once for the
event-driven path (host branches) and the masked one (masks): hand-checked values, and the
same state either way."""

from __future__ import annotations

import pytest
import torch

from hcgl_torch.episodes import Phase, Plan, advance, call_stats, file_ended, start_runs

GAMMA = 0.5


def play(host: bool, cycles: list[tuple[float, list[list[bool]]]], phases: list[Phase], rounds: bool = False,
         batch: tuple[int, int] = (2, 3)) -> tuple[dict, list, list]:
    """Run ``cycles`` (reward of every element, done ``[R, E]``) through :func:`advance`; the
    final state, each cycle's starting elements and the runs ``drop`` was called with."""
    plan = Plan.of(phases)
    run = start_runs(plan, batch[0], torch.Size(batch))
    phase = torch.zeros(batch[0], dtype=torch.int64)
    starts, dropped = [], []
    for reward, done in cycles:
        learning = run["learning"]  # the host path passes the graph's flag: a bool where uniform
        if host and bool((learning == learning.flatten()[0]).all()):
            learning = bool(learning.flatten()[0])
        start = advance(run, torch.tensor(done), torch.full(batch, reward), gamma=GAMMA, rounds=rounds,
                        learning=learning, drop=dropped.append, host=host)
        starts.append(torch.zeros(batch, dtype=torch.bool) if start is None else start)
        moved = run["moved"]
        if bool(moved.any()):  # the host's part (Runner._moved_on): the next phase's episodes
            phase = phase + moved.to(torch.int64)
            run["next_target"] = torch.where(moved, plan.episodes[phase + 1], run["next_target"])
            run["next_learning"] = torch.where(moved, plan.learning[phase + 1], run["next_learning"])
    return run, starts, dropped


T, F = True, False
# R = 2 runs of E = 3 elements, 4 learning episodes per run, then 2 evaluation episodes
CYCLES = [(1.0, [[F, T, F], [F, F, F]]), (2.0, [[T, T, F], [T, T, T]]), (1.0, [[F, F, T], [T, F, F]])]
PHASES = [Phase(True, 4), Phase(False, 2)]


@pytest.mark.parametrize("host", [True, False])
def test_episodes_are_counted_started_and_moved_on_as_worked_out_by_hand(host):
    """Cycle 1: run 0's element 1 ends (return 1) and takes the run's 4th episode. Cycle 2:
    five episodes end, each with return 2 (1 + 0.5 * 2; the restarted one 0 + 1 * 2); only
    run 1 has an episode left, for its element 0. Cycle 3: the last two end (2 + 0.25 * 1 and
    1), both runs' phase is over: their sums are saved and restart, they start their 2
    evaluation episodes on elements 0 and 1, every element resets, learning is off and their
    partial batches are dropped."""
    run, starts, dropped = play(host, CYCLES, PHASES)
    assert starts[0].tolist() == [[F, T, F], [F, F, F]]
    assert starts[1].tolist() == [[F, F, F], [T, F, F]]
    assert starts[2].tolist() == [[T, T, T], [T, T, T]]
    assert run["done_counts"].tolist() == [4, 4]
    assert run["done_sum_j"].tolist() == [1 + 2 + 2 + 2.25, 2 + 2 + 2 + 1]
    assert run["done_sum_l"].tolist() == [1 + 2 + 1 + 3, 2 + 2 + 2 + 1]
    assert run["done_steps"].tolist() == [7, 7]  # 3 + 3 + 1 live elements
    assert run["done_busy"].tolist() == [3, 3]
    for k in ("counts", "sum_j", "sum_l", "steps", "busy"):
        assert run[k].abs().sum() == 0, k
    assert run["moved"].tolist() == [T, T] and run["finished"].tolist() == [F, F]
    assert run["playing"].tolist() == [[T, T, F], [T, T, F]]
    assert run["target"].tolist() == [2, 2] and run["started"].tolist() == [2, 2]
    assert not run["learning"].any()
    assert [d.tolist() for d in dropped if d.any()] == [[T, T]]  # the masked form calls it every cycle
    assert run["ret"].abs().sum() == 0 and (run["disc"] == 1).all() and run["length"].sum() == 0


def test_the_host_and_the_masked_bookkeeping_agree_on_random_cycles():
    """Random done flags and rewards through three phases: both forms give the same state
    after every cycle (bitwise), the host form skipping what no element needs (so an idle
    element's stale return, and the saved sums of runs that did not just end a phase, are
    not kept up to date there)."""
    gen = torch.Generator().manual_seed(0)
    cycles = [(float(torch.rand(1, generator=gen)), (torch.rand(2, 3, generator=gen) < 0.3).tolist())
              for _ in range(60)]
    phases = [Phase(True, 5), Phase(False, 2), Phase(True, 4)]
    for n in range(1, len(cycles) + 1):
        a, starts_a, _ = play(True, cycles[:n], phases, rounds=True)
        b, starts_b, _ = play(False, cycles[:n], phases, rounds=True)
        assert torch.equal(starts_a[-1], starts_b[-1]), n
        for k in a:  # what is read: a phase's saved sums where it ended, an episode's where it is on
            if k.startswith("done_"):
                assert torch.equal(a[k][a["moved"]], b[k][b["moved"]]), (n, k)
            elif k in ("ret", "disc", "length"):
                assert torch.equal(a[k][a["playing"]], b[k][b["playing"]]), (n, k)
            else:
                assert torch.equal(a[k], b[k]), (n, k)


def test_rounds_start_a_learning_runs_elements_together():
    """With rounds, a learning run's element that ended waits until all its elements have,
    then its next episodes start together, lowest elements first."""
    cycles = [(1.0, [[T, F, F]]), (1.0, [[F, T, T]]), (1.0, [[F, T, F]])]
    run, starts, _ = play(True, cycles, [Phase(True, 5)], rounds=True, batch=(1, 3))
    assert [s.tolist() for s in starts] == [[[F, F, F]], [[T, T, F]], [[F, F, F]]]
    assert run["playing"].tolist() == [[T, F, F]] and run["started"].tolist() == [5]


def test_filed_sums_give_each_phases_stats():
    run, _, _ = play(True, CYCLES, PHASES)
    out = {k: torch.zeros(2, 2, dtype=run[k].dtype) for k in ("counts", "sum_j", "sum_l", "steps", "busy")}
    moved, phase = file_ended(run, out, torch.zeros(2, dtype=torch.int64))
    assert moved.tolist() == [T, T] and phase.tolist() == [1, 1]
    stats = call_stats(out)
    assert stats[0].J.tolist() == [7.25 / 4, 7 / 4] and stats[0].L.tolist() == [7 / 4, 7 / 4]
    assert stats[0].episodes.tolist() == [4, 4] and stats[0].busy_cycles.tolist() == [3, 3]
    assert stats[1].episodes.tolist() == [0, 0]


def test_a_phase_without_episodes_is_refused():
    with pytest.raises(ValueError, match="n_episodes >= 1"):
        Plan.of([Phase(True, 3), Phase(False, 0)])
