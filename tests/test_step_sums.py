"""StepSums (GPOMDP's per-run, per-step sums as pool rows) and GPOMDP's memory with one long
segment in flight."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from hcgl_torch.agents import GPOMDP, AdaptiveStep, DiagonalGaussianPolicy, Tiles
from hcgl_torch.agents.state import Layout
from hcgl_torch.agents.step_sums import StepSums
from hcgl_torch.rng import RunRNG

F64 = torch.float64


def random_adds(sums: StepSums, dense: list[torch.Tensor], n: int, T: int, gen: torch.Generator) -> None:
    """The same adds into ``sums`` and into the dense reference ``[R, T, d]`` arrays."""
    R = dense[0].shape[0]
    run = torch.randint(R, (n,), generator=gen)
    t = torch.randint(T, (n,), generator=gen)
    values = [torch.randn(n, sums.d, generator=gen, dtype=F64) for _ in dense]
    sums.add(run, t, values)
    for x, v in zip(dense, values):
        x.index_put_((run, t), v, accumulate=True)


def test_step_sums_equal_dense_arrays_bitwise_and_reuse_rows() -> None:
    R, d, T = 4, 3, 9
    gen = torch.Generator().manual_seed(0)
    sums = StepSums(R, d, 2, F64, torch.device("cpu"))
    dense = [torch.zeros(R, T, d, dtype=F64) for _ in range(2)]
    for _ in range(5):  # repeated pairs within one add and across adds
        random_adds(sums, dense, 12, T, gen)
    runs = torch.arange(R)
    for got, want in zip(sums.dense(runs, T + 2), dense, strict=True):
        assert torch.equal(got[:, :T], want) and not got[:, T:].any()
    touched = int((dense[1] != 0).any(-1).sum())
    assert sums.rows_in_use == touched  # one row per (run, step) reached, not R x T
    capacity = sums.capacity
    sums.drop(torch.tensor([1, 3]))
    for x in dense:
        x[[1, 3]] = 0.0
    assert sums.rows_in_use == int((dense[1] != 0).any(-1).sum())
    random_adds(sums, dense, 12, T, gen)  # handed-back rows are reused, zeroed
    assert sums.capacity == capacity
    for got, want in zip(sums.dense(torch.tensor([3, 0]), T), dense):
        assert torch.equal(got, want[[3, 0]])
    sums.drop(runs)
    assert sums.rows_in_use == 0 and sums.capacity == 1  # everything freed


def test_step_sums_load_round_trip() -> None:
    R, d, T = 3, 2, 6
    gen = torch.Generator().manual_seed(1)
    used = torch.tensor([4, 0, 6])
    arrays = [torch.randn(R, T, d, generator=gen, dtype=F64) for _ in range(3)]
    live = (torch.arange(T) < used.unsqueeze(1)).unsqueeze(-1)
    arrays = [torch.where(live, x, 0.0) for x in arrays]
    sums = StepSums(R, d, 3, F64, torch.device("cpu"))
    arrays[0][2, 1] = arrays[1][2, 1] = arrays[2][2, 1] = 0.0  # a zero row reads the same without a row
    sums.load(arrays, used)
    assert sums.rows_in_use == 9
    for got, want in zip(sums.dense(torch.arange(R), T), arrays, strict=True):
        assert torch.equal(got, want)


def long_and_short(runs: int = 6, envs: int = 4, long: int = 300, short: int = 10) -> GPOMDP:
    """Run 0 holds one ``long`` segment in flight; every other run stores ``envs`` closed
    ``short`` segments (the shape of ship big Ghavamzadeh's low levels)."""
    tiles = Tiles(2, [3, 3, 4], [0.0, 0.0, -torch.pi], [150.0, 150.0, torch.pi])
    agent = GPOMDP(DiagonalGaussianPolicy(tiles, std_init=3e-2, action_dim=1), AdaptiveStep(1e-2), runs=runs,
                   gamma=0.99, dtype=F64)
    agent.setup(3, 1, envs, RunRNG(torch.arange(runs)))
    gen = torch.Generator().manual_seed(0)
    for t in range(long):
        mask = torch.zeros(runs, envs, dtype=torch.bool)
        mask[0, 0] = True
        mask[1:] = t < short
        last = torch.zeros(runs, envs, dtype=torch.bool)
        last[1:] = t == short - 1
        obs = torch.rand(runs, envs, 3, generator=gen) * torch.tensor([150.0, 150.0, 6.0]) - 3.0
        agent.store(TensorDict(observation=obs, action=torch.randn(runs, envs, 1, generator=gen) * 0.03,
                               reward=-torch.rand(runs, envs, generator=gen), last=last,
                               batch_size=[runs, envs]), mask)
    return agent


def test_gpomdp_keeps_each_runs_steps_only_and_frees_them_at_its_fit() -> None:
    agent = long_and_short()
    R, long, short = agent.runs, 300, 10
    assert agent.state['sums'].rows_in_use == long + (R - 1) * short  # a dense array held R x long rows
    before = agent.policy.get_flat().clone()
    agent.fit(torch.arange(R) > 0)
    assert agent.state['sums'].rows_in_use == long  # the short runs' rows handed back, the long one kept
    after = agent.policy.get_flat()
    assert after[0].equal(before[0]) and not after[1:].eq(before[1:]).all(-1).any()
    agent.fit(torch.arange(R) == 0)  # the long segment, still in flight, counts in the next batch
    assert agent.state['sums'].rows_in_use == 0 and agent.state['sums'].capacity == 1



@pytest.mark.parametrize("estimator", ["correct", "2018"])
def test_gpomdp_in_the_fixed_layout_updates_as_in_the_growing_one(estimator: str) -> None:
    """The same stores through both layouts (gathered rows and pool rows; every element with
    where and the tagged table) give the same updates, before and after a fit that drops some
    runs' batches (stale table rows), and the fixed layout's statistics converted back are the
    growing layout's (one segment stays in flight across the fits)."""
    R, E = 3, 4
    tiles = Tiles(1, [3, 3, 4], [0.0, 0.0, -torch.pi], [150.0, 150.0, torch.pi])
    grow = GPOMDP(DiagonalGaussianPolicy(tiles, std_init=0.1, action_dim=1), AdaptiveStep(1e-2), runs=R, gamma=0.9,
                  estimator=estimator, dtype=F64)
    grow.setup(3, 1, E, RunRNG(torch.arange(R)))
    fixed, layout = copy.deepcopy(grow), Layout(slots=40, steps=24)
    st = {**fixed.relayout(fixed._open(), layout), "overflow": torch.zeros((), dtype=torch.bool)}
    fixed.layout = layout
    gen = torch.Generator().manual_seed(3)

    def stores(n: int) -> None:
        for _ in range(n):
            mask = torch.rand(R, E, generator=gen) < 0.7
            mask[0, 0] = True  # run 0's first element: one segment, never ended
            last = (torch.rand(R, E, generator=gen) < 0.3) & ~(torch.arange(E) == 0)
            obs = torch.rand(R, E, 3, generator=gen, dtype=F64) * torch.tensor([150.0, 150.0, 6.0]) - 3.0
            tr = {"observation": obs, "action": torch.randn(R, E, 1, generator=gen, dtype=F64) * 0.1,
                  "reward": -torch.rand(R, E, generator=gen, dtype=F64), "last": last}
            grow.store(TensorDict(tr, batch_size=[R, E]), mask)
            fixed.store_s(st, tr, mask)

    def fit(runs: list[bool]) -> None:
        run_mask = torch.tensor(runs)
        new = fixed.update_s(st, run_mask)
        st.update(W=new["W"], std=new["std"])
        fixed.after_fit_s(st, run_mask)
        grow.fit(run_mask)
        torch.testing.assert_close(new["W"], grow.policy.weights.data, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(new["std"], grow.policy.std.data, rtol=1e-12, atol=1e-12)

    stores(14)
    fit([True, False, True])
    stores(8)  # the dropped runs write over their stale rows
    fit([True, True, True])
    stores(2)
    assert not torch.equal(st["W"][0], st["W"][2]) and not bool(st["overflow"])
    back = fixed.relayout({k: v for k, v in st.items() if k not in ("W", "std", "overflow")}, Layout())
    want = grow.state
    assert back.keys() == want.keys() and int(want["t"][0]) == 24
    for k in ("used", "segments", "t"):
        assert torch.equal(back[k], want[k]), k
    runs = torch.arange(R)
    for got, exp in zip(back["sums"].dense(runs, 24), want["sums"].dense(runs, 24), strict=True):
        torch.testing.assert_close(got, exp, rtol=1e-12, atol=1e-12)
    assert back["sums"].rows_in_use == want["sums"].rows_in_use


class DensePolicy(DiagonalGaussianPolicy):
    """A Gaussian policy on tiles whose scores GPOMDP computes densely (:meth:`grad_log_prob`)."""

    sparse_scores = False


class DenseScores(GPOMDP):
    """GPOMDP computing every score densely and drawing every element's noise (the reference)."""

    def act_s(self, st, obs, mask, rng):  # noqa: ANN001, ANN201
        return self.policy.sample(obs, rng, self.deterministic, mask.any(1), weights=st["W"], std=st["std"])


@pytest.mark.parametrize("estimator", ["correct", "2018"])
def test_gpomdp_on_tiles_stores_entry_by_entry_as_densely_bitwise(estimator: str) -> None:
    """The growing layout's sparse scores and sums (tiles) and its actions drawn for the acting
    rows alone give the dense path's bits: states, actions, streams and updates, with weights
    whose dense mean sum rounds by where its terms are, points outside the tilings and two
    action dims."""
    R, E, A = 3, 5, 2
    tiles = Tiles(3, [5, 5, 10], [0.0, 0.0, -torch.pi], [150.0, 150.0, torch.pi], uniform=False)
    gen = torch.Generator().manual_seed(4)
    w0 = torch.randn(R, A, tiles.n_features, generator=gen, dtype=F64) * 0.1
    agents = [cls(policy(tiles, std_init=[0.05, 0.2]), AdaptiveStep(1e-2), runs=R, gamma=0.95, estimator=estimator,
                  dtype=F64) for cls, policy in ((GPOMDP, DiagonalGaussianPolicy), (DenseScores, DensePolicy))]
    assert agents[0].policy.sparse_scores and not agents[1].policy.sparse_scores
    for agent in agents:
        agent.setup(3, A, E, RunRNG(torch.arange(R) + 7))
        agent.policy.weights.data.copy_(w0)
    for k in range(60):
        mask = torch.rand(R, E, generator=gen) < 0.6
        obs = torch.rand(R, E, 3, generator=gen, dtype=F64) * torch.tensor([170.0, 170.0, 7.0], dtype=F64)
        obs = obs - torch.tensor([10.0, 10.0, 3.5], dtype=F64)
        last = torch.rand(R, E, generator=gen) < 0.15
        acts = [agent.act(obs, mask) for agent in agents]
        assert torch.equal(acts[0][mask], acts[1][mask])
        assert torch.equal(agents[0].rng.counter, agents[1].rng.counter)
        tr = TensorDict(observation=obs, action=acts[1] + 0.0, reward=-torch.rand(R, E, generator=gen, dtype=F64),
                        last=last, batch_size=[R, E])
        for agent in agents:
            agent.store(tr, mask)
        if k in (25, 59):
            for agent in agents:
                agent.fit(torch.tensor([True, k == 59, True]))
    got, want = agents[0].state, agents[1].state
    for key in want:
        if key == "sums":
            used = int(want["used"].max())
            for x, y in zip(got[key].dense(torch.arange(R), used), want[key].dense(torch.arange(R), used), strict=True):
                assert torch.equal(x, y)
        else:
            assert torch.equal(got[key], want[key]), key
    assert got["g"].count_nonzero() > 0 and not torch.equal(w0, agents[0].policy.weights.data)
    assert torch.equal(agents[0].policy.get_flat(), agents[1].policy.get_flat())
