"""Features, policies, distributions, step rules and the REPS dual solver."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from hcgl_torch.agents import (
    AdaptiveStep,
    DeterministicControlPolicy,
    DeterministicPolicy,
    DiagonalGaussianPolicy,
    EpsilonGreedy,
    Features,
    GaussianDiagonalDistribution,
    Identity,
    LearningRate,
    PolynomialBasis,
    Tiles,
)
from hcgl_torch.agents.distributions import gaussian_grad_log_prob, guarded_mle, weighted_mle
from hcgl_torch.agents.reps import ETA_MIN, solve_eta
from hcgl_torch.rng import RunRNG, seeds_for_runs

F64 = torch.float64


# ---------------------------------------------------------------------------- features
def test_polynomial_basis() -> None:
    x = torch.tensor([[2.0, 3.0], [-1.0, 0.5]])
    assert torch.equal(PolynomialBasis()(x), torch.ones(2, 1))
    assert torch.equal(PolynomialBasis([1], [1])(x), x[:, 1:])
    assert torch.equal(PolynomialBasis([0, 1], [2, 1])(x), (x[:, 0] ** 2 * x[:, 1]).unsqueeze(-1))
    f = Features(PolynomialBasis(), PolynomialBasis([0], [1]))
    assert f.n_features == 2
    assert torch.equal(f(x), torch.stack([torch.ones(2), x[:, 0]], -1))


def test_tiles_single_tiling_is_grid() -> None:
    tiles = Tiles(1, [5, 5, 8], [0, 0, -math.pi], [150, 150, math.pi])
    assert tiles.n_features == 200
    pts = torch.tensor(
        [
            [0.0, 0.0, -math.pi],  # tile 0
            [149.9, 0.0, -math.pi],  # x in the last column: 4
            [0.0, 30.0, -math.pi],  # y = 30 starts row 1: 5
            [0.0, 0.0, 0.0],  # theta = 0 -> floor(8 * pi / 2pi) = 4 -> 4 * 25
            [75.0, 75.0, 3.0],  # 2 + 2 * 5 + 7 * 25
            [150.0, 10.0, 0.0],  # x == high: outside (half-open) -> zeros
            [-1.0, 10.0, 0.0],  # outside
        ],
        dtype=F64,
    )
    idx, inside = tiles.indices(pts)
    assert idx[:5, 0].tolist() == [0, 4, 5, 100, 2 + 10 + 175]
    assert inside[:, 0].tolist() == [True] * 5 + [False] * 2
    phi = tiles(pts)
    assert phi.shape == (7, 200)
    assert phi[:5].sum(-1).tolist() == [1.0] * 5 and phi[5:].abs().sum().item() == 0
    assert phi[4, 187].item() == 1.0


def test_tiles_hand_points_two_tilings() -> None:
    # uniform, 2 tilings of 2 tiles on [0, 1]: width = 1 / (2*2 - 2 + 1) = 1/3,
    # tiling 0 covers [-1/3, 1), tiling 1 covers [0, 4/3)
    tiles = Tiles(2, [2], [0.0], [1.0], uniform=True)
    x = torch.tensor([[0.5], [1.1], [-0.2], [1.4], [0.0]], dtype=F64)
    expected = [[0, 1, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0], [1, 0, 1, 0]]
    assert tiles(x).tolist() == expected


def _mushroom_tiles(n_tilings, n_tiles, low, high, uniform, x):  # noqa: ANN001, ANN202
    """Loop re-implementation of the original ``Tiles.generate`` + ``Features``."""
    low, high = np.array(low, dtype=float), np.array(high, dtype=float)
    shift = 1 if uniform else np.array([2 * i + 1 for i in range(len(low))], dtype=float)
    width = (high - low) / (np.array(n_tiles) * n_tilings - shift * n_tilings + shift)
    size = int(np.prod(n_tiles))
    out = np.zeros(n_tilings * size)
    for j in range(n_tilings):
        x_min = low - (n_tilings - 1 - j) * width * shift
        x_max = high + j * width
        index, mult = 0, 1
        for i, n in enumerate(n_tiles):
            if x_min[i] <= x[i] < x_max[i]:
                index += int(np.floor(n * (x[i] - x_min[i]) / (x_max[i] - x_min[i]))) * mult
                mult *= n
            else:
                index = None
                break
        if index is not None:
            out[j * size + index] = 1
    return out


def test_tiles_non_uniform_matches_loop_reference() -> None:
    args = (3, [5, 5, 10], [0.0, 0.0, -math.pi], [150.0, 150.0, math.pi], False)
    tiles = Tiles(*args)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(300, 3, generator=g, dtype=F64) * torch.tensor([190.0, 190.0, 8.0], dtype=F64)
    x = x - torch.tensor([20.0, 20.0, 4.0], dtype=F64)
    ref = np.stack([_mushroom_tiles(*args, xi) for xi in x.numpy()])
    assert np.array_equal(tiles(x).numpy(), ref)
    assert tiles(x.reshape(3, 100, 3)).shape == (3, 100, 750)


@pytest.mark.parametrize("dims", [[1, 2], [2, 0]])
def test_tiles_dims_make_no_tensor_in_the_trace(dims: list[int]) -> None:
    # the masked engine's reset pass runs inside torch.cond, where AOTInductor could not lower
    # a tensor made while tracing (x[..., list] makes one: flat ship RWR fell back to dynamo)
    tiles = Tiles(1, [4, 3], [0.0, 0.0], [1.0, 1.0], dims=dims)
    x = torch.rand(6, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    plain = Tiles(1, [4, 3], [0.0, 0.0], [1.0, 1.0])
    assert torch.equal(tiles(x), plain(x[:, dims]))

    class Indices(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return tiles.indices(x)

    program = torch.export.export(Indices(), (x,), strict=False)
    targets = {str(n.target) for n in program.graph.nodes}
    assert not any("lift_fresh" in t for t in targets), targets


# ---------------------------------------------------------------------------- policies
def test_gaussian_policy_init_and_grad_log_prob() -> None:
    pol = DiagonalGaussianPolicy(PolynomialBasis(), mean_init=[75.0, 75.0], std_init=[40.0, 40.0])
    pol.build(3, F64)
    assert pol.weights.shape == (3, 2, 1) and torch.all(pol.weights == 75.0)
    obs = torch.zeros(3, 4, 2, dtype=F64)
    assert torch.equal(pol.act(obs), torch.full((3, 4, 2), 75.0, dtype=F64))
    rng = RunRNG(seeds_for_runs(0, 3))
    assert torch.equal(pol.sample(obs, rng, deterministic=True), pol.act(obs))

    pol = DiagonalGaussianPolicy(Features(PolynomialBasis(), Identity(2)), std_init=[0.7, -1.3], action_dim=2)
    pol.build(2, F64)
    g = torch.Generator().manual_seed(1)
    pol.set_flat(torch.randn(2, pol.n_params, generator=g, dtype=F64))
    obs = torch.randn(2, 5, 2, generator=g, dtype=F64)
    act = torch.randn(2, 5, 2, generator=g, dtype=F64)
    grads = pol.grad_log_prob(obs, act)
    assert grads.shape == (2, 5, pol.n_params)
    flat = pol.get_flat().requires_grad_(True)
    for e in range(5):
        w = flat[:, :6].reshape(2, 2, 3)
        std = flat[:, 6:]
        phi = torch.cat([torch.ones(2, 1, dtype=F64), obs[:, e]], -1)
        mu = (w * phi[:, None]).sum(-1)
        lp = torch.distributions.Normal(mu, std.abs()).log_prob(act[:, e]).sum()
        (auto,) = torch.autograd.grad(lp, flat)
        torch.testing.assert_close(grads[:, e], auto)


def test_deterministic_policies_bind_theta() -> None:
    pol = DeterministicPolicy(Features(PolynomialBasis(), Identity(2)), action_dim=2)
    pol.build(2)
    obs = torch.randn(2, 3, 2)
    theta = torch.randn(2, 3, 6)
    out = pol.act_with(theta, obs)
    phi = torch.cat([torch.ones(2, 3, 1), obs], -1)
    torch.testing.assert_close(out, torch.einsum("reaf,ref->rea", theta.reshape(2, 3, 2, 3), phi))
    assert torch.equal(pol.act(obs), torch.zeros(2, 3, 2))  # own weights start at zero

    ctrl = DeterministicControlPolicy(3)
    ctrl.build(2)
    theta = torch.tensor([[[-1.0, 2.0, -3.0]], [[1.0, 0.0, 0.5]]])
    obs = torch.tensor([[[1.0, 1.0, 1.0]], [[2.0, 5.0, -2.0]]])
    assert ctrl.act_with(theta, obs).tolist() == [[[6.0]], [[1.0]]]
    ship_low = DeterministicControlPolicy(PolynomialBasis([0], [1]))  # r = |k| dtheta
    assert ship_low.act_with(torch.tensor([[[-2.0]]]), torch.tensor([[[0.5, 99.0]]])).item() == 1.0


def test_epsilon_greedy_ties_and_exploration() -> None:
    pol = EpsilonGreedy(0.0)
    rng = RunRNG(seeds_for_runs(3, 2))
    q = torch.tensor([[1.0, 3.0, 3.0, 0.0], [0.0, 0.0, 0.0, 5.0]]).reshape(2, 1, 4).expand(2, 2000, 4)
    a = pol.sample(q, rng)
    assert set(a[0].tolist()) == {1, 2} and set(a[1].tolist()) == {3}
    assert abs((a[0] == 1).double().mean().item() - 0.5) < 0.05
    pol.epsilon = 1.0
    a = pol.sample(q, rng)
    counts = torch.bincount(a.reshape(-1), minlength=4).double() / a.numel()
    assert torch.all((counts - 0.25).abs() < 0.03)
    pol.epsilon = torch.tensor([0.0, 1.0])  # per-run epsilon
    a = pol.sample(q, rng)
    assert set(a[0].tolist()) == {1, 2} and len(set(a[1].tolist())) == 4


# ---------------------------------------------------------------------------- distributions
def test_distribution_sample_and_grad_log_prob() -> None:
    dist = GaussianDiagonalDistribution([1.0, -2.0], [0.5, -3.0])
    dist.build(2, F64)
    rng = RunRNG(seeds_for_runs(0, 2))
    theta = dist.sample(rng, 20000)
    assert theta.shape == (2, 20000, 2)
    torch.testing.assert_close(theta.mean(1), dist.mu.data, atol=0.06, rtol=0)
    torch.testing.assert_close(theta.std(1), dist.sigma.data.abs(), atol=0.06, rtol=0)
    mu = dist.mu.detach().clone().requires_grad_(True)
    sigma = dist.sigma.detach().clone().requires_grad_(True)
    th = theta[:, :3]
    lp = torch.distributions.Normal(mu[:, None], sigma[:, None].abs()).log_prob(th).sum()
    gm, gs = torch.autograd.grad(lp, (mu, sigma))
    g = gaussian_grad_log_prob(th, dist.mu, dist.sigma)
    torch.testing.assert_close(g[..., :2].sum(1), gm)
    torch.testing.assert_close(g[..., 2:].sum(1), gs)


def test_weighted_mle_matches_numpy() -> None:
    g = torch.Generator().manual_seed(2)
    theta = torch.randn(3, 30, 4, generator=g, dtype=F64)
    w = torch.rand(3, 30, generator=g, dtype=F64)
    w[2, 10:] = 0.0  # ragged run: only 10 valid slots
    mu, sigma, _ = weighted_mle(theta, w)
    for r in range(3):
        t, d = theta[r].numpy(), w[r].numpy()
        sum_d, sum_d2 = d.sum(), (d**2).sum()
        z = sum_d - sum_d2 / sum_d
        mu_np = d.dot(t) / sum_d
        sigma_np = np.sqrt(d.dot((t - mu_np) ** 2) / z)
        np.testing.assert_allclose(mu[r].numpy(), mu_np, rtol=1e-12)
        np.testing.assert_allclose(sigma[r].numpy(), sigma_np, rtol=1e-12)
    old_mu, old_sigma = torch.zeros(3, 4), torch.ones(3, 4)
    new_mu, new_sigma, _ = guarded_mle(theta, w, old_mu, old_sigma, torch.tensor([True, False, True]))
    torch.testing.assert_close(new_mu[0], mu[0].float())
    torch.testing.assert_close(new_sigma[2], sigma[2].float())
    assert torch.equal(new_mu[1], torch.zeros(4)) and torch.equal(new_sigma[1], torch.ones(4))
    one_hot = torch.zeros(3, 30, dtype=F64)
    one_hot[:, 0] = 1.0  # Z = 0: mu moves, sigma is kept (NaN in the original)
    new_mu, new_sigma, _ = guarded_mle(theta, one_hot, new_mu, new_sigma)
    torch.testing.assert_close(new_mu, theta[:, 0].float())
    assert torch.isfinite(new_sigma).all()


# ---------------------------------------------------------------------------- steps
def test_adaptive_step() -> None:
    g = torch.tensor([[3.0, 4.0], [0.0, 0.0], [1e-3, 0.0]])
    d = AdaptiveStep(4.0)(g)
    torch.testing.assert_close(d[0], torch.tensor([1.2, 1.6]))
    assert torch.equal(d[1], torch.zeros(2))
    torch.testing.assert_close(d[2], torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(d.norm(dim=-1)[[0, 2]], torch.tensor([2.0, 2.0]))
    assert torch.equal(LearningRate(0.5)(g), 0.5 * g)


# ---------------------------------------------------------------------------- REPS dual
def _dual(j: np.ndarray, e: float, eps: float) -> float:
    """The REPS dual ``g(eta)`` of the returns ``j`` (``hcgl_torch.agents.reps``' docstring)."""
    r = j - j.max()
    return e * eps + e * np.log(np.mean(np.exp(r / e))) + j.max()


def _scipy_eta(j: np.ndarray, eps: float) -> float:
    def dual(e: np.ndarray) -> float:
        return _dual(j, e.item(), eps)

    def dual_grad(e: np.ndarray) -> np.ndarray:
        e = e.item()
        r = j - j.max()
        s1, s2 = np.mean(np.exp(r / e)), np.mean(np.exp(r / e) * r)
        return np.array([eps + np.log(s1) - s2 / (e * s1)])

    bounds = ((np.finfo(np.float32).eps, np.inf),)
    return scipy.optimize.minimize(dual, np.ones(1), jac=dual_grad, bounds=bounds).x.item()


@pytest.mark.parametrize("eps", [0.05, 1.0])
def test_reps_eta_matches_scipy_and_kl(eps: float) -> None:
    g = torch.Generator().manual_seed(5)
    j = (
        torch.randn(6, 25, generator=g, dtype=F64)
        * torch.tensor([1.0, 10.0, 100.0, 0.1, 1000.0, 5.0])[:, None]
    )
    valid = torch.ones(6, 25, dtype=torch.bool)
    valid[5, 7:] = False  # ragged run
    eta = solve_eta(j, valid, eps)
    # the masked engine's variant: every bracket expansion at once, no host sync, the same
    # bracket (these eps need none; eps 1e-5 needs 2-3 expansions per run)
    assert torch.equal(solve_eta(j, valid, eps, sync_free=True), eta)
    assert torch.equal(solve_eta(j, valid, 1e-5, sync_free=True), solve_eta(j, valid, 1e-5))
    for r in range(6):
        jr = j[r][valid[r]].numpy()
        eta_sp = _scipy_eta(jr, eps)
        np.testing.assert_allclose(eta[r].item(), eta_sp, rtol=2e-3)
        ours, theirs = _dual(jr, eta[r].item(), eps), _dual(jr, eta_sp, eps)
        assert ours <= theirs + 1e-9 * abs(theirs)
        w = np.exp((jr - jr.max()) / eta[r].item())
        p = w / w.sum()
        np.testing.assert_allclose(np.sum(p * np.log(len(jr) * p)), eps, rtol=1e-6)  # KL = eps


def test_reps_eta_at_bound() -> None:
    j = torch.tensor([[-100.0] * 20, [0.0, -1.0] + [-100.0] * 18], dtype=F64)  # all equal / eps > log N
    eta = solve_eta(j, torch.ones_like(j, dtype=torch.bool), 4.0)
    assert eta.tolist() == [ETA_MIN, ETA_MIN]
    assert solve_eta(j, torch.ones_like(j, dtype=torch.bool), 4.0, sync_free=True).tolist() == [ETA_MIN, ETA_MIN]
    assert _scipy_eta(j[0].numpy(), 4.0) == pytest.approx(ETA_MIN)


def test_function_policy_with_black_box_agent() -> None:
    from hcgl_torch.agents import REPS, FunctionPolicy

    def segway_flat(theta: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        err = torch.remainder(s[..., 1] - theta[..., 0] * s[..., 0] + math.pi, 2 * math.pi) - math.pi
        u = theta[..., 1].abs() * err + theta[..., 2].abs() * s[..., 2] + theta[..., 3].abs() * s[..., 3]
        return u.unsqueeze(-1)

    agent = REPS(
        FunctionPolicy(segway_flat, 4), GaussianDiagonalDistribution(torch.zeros(4), 2.0), 0.05, runs=2
    )
    agent.setup(4, 1, 3, RunRNG(seeds_for_runs(0, 2)))
    obs = torch.randn(2, 3, 4)
    agent.start_episode(obs, torch.ones(2, 3, dtype=torch.bool))
    assert agent.theta.shape == (2, 3, 4)
    torch.testing.assert_close(agent.act(obs), segway_flat(agent.theta, obs))


@pytest.mark.parametrize("n_tilings", [1, 3])
def test_tiles_linear_equals_dense_product(n_tilings: int) -> None:
    """``Tiles.linear`` gathers one weight per tiling; it must equal ``w phi(x)`` for shared
    ``[R, A, F]`` and per-element ``[R, E, A, F]`` weights, points outside included."""
    tiles = Tiles(n_tilings, [5, 5, 10], [0.0, 0.0, -math.pi], [150.0, 150.0, math.pi], uniform=False)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 7, 3, generator=g, dtype=F64) * torch.tensor([190.0, 190.0, 8.0], dtype=F64)
    x = x - torch.tensor([20.0, 20.0, 4.0], dtype=F64)
    for w in (torch.randn(2, 2, tiles.n_features, generator=g, dtype=F64),
              torch.randn(2, 7, 2, tiles.n_features, generator=g, dtype=F64)):
        dense = ((w if w.dim() == 4 else w.unsqueeze(1)) * tiles(x).unsqueeze(-2)).sum(-1)
        torch.testing.assert_close(tiles.linear(w, x), dense, rtol=1e-12, atol=1e-12)
    runs = torch.tensor([1, 0, 1])  # rows of the batch, each with its run's weights: the same bits
    rows = x[runs, torch.tensor([2, 5, 6])].unsqueeze(1)
    assert torch.equal(tiles.linear(w[:, 0], rows, runs), tiles.linear(w[:, 0].index_select(0, runs), rows))
    outside = torch.tensor([[[-50.0, -50.0, 0.0]]], dtype=F64)
    assert tiles.linear(torch.ones(1, 1, tiles.n_features, dtype=F64), outside).item() == 0.0


def _hash32_py(x: int) -> int:
    x &= 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x5BD1E995) & 0xFFFFFFFF
    return x ^ (x >> 16)


def test_run_rng_bits_follow_the_counter_formula_across_key_blocks() -> None:
    """bits[r, i] = hash32(key_r ^ hash32(i + c)), key_r = hash32(seed_r * m ^ hash32(counter_r + salt * m'));
    a run's counter advances only where it is active; checked in plain Python over 3 key blocks
    and through a state_dict round trip."""
    from hcgl_torch.rng import KEY_BLOCK

    seeds, salt = [5, 6, 7], 0xABC
    rng = RunRNG(torch.tensor(seeds), salt=salt)
    counters = [0, 0, 0]
    gen = torch.Generator().manual_seed(1)
    for step in range(3 * KEY_BLOCK + 5):
        active = torch.rand(3, generator=gen) < 0.7
        if step == KEY_BLOCK + 3:  # a restored stream goes on identically
            state = rng.state_dict()
            rng = RunRNG(torch.tensor([0, 0, 0]))
            rng.load_state_dict(state)
        got = rng.bits((3, 2), active)
        for r in range(3):
            key = _hash32_py(((seeds[r] * 0x61C88647) ^ _hash32_py(counters[r] + salt * 0x27D4EB2F)) & 0xFFFFFFFF)
            want = [_hash32_py(key ^ _hash32_py(i + 0x632BE5AB)) for i in range(2)]
            assert got[r].tolist() == want, (step, r)
            counters[r] += int(active[r])
    assert rng.counter.tolist() == counters


def test_counter_rng_advances_after_a_cond_in_compiled_code() -> None:
    """A CounterRNG made inside compiled code still advances when a torch.cond came before the
    draw (dynamo in torch 2.13 drops a plain attribute store there; the masked engine's draws
    follow the fit's and the start's conds)."""
    from hcgl_torch.rng import CounterRNG

    def draw(seeds: torch.Tensor, counter: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rng = CounterRNG(seeds, 3, counter)
        x = torch.cond(active.any(), lambda c: c + 1, lambda c: c - 1, (counter,))
        z = rng.normal((4, 2), active)
        return z + x.unsqueeze(1), rng.counter

    args = (seeds_for_runs(5, 4), torch.tensor([0, 2, 5, 1]), torch.tensor([True, False, True, True]))
    want = draw(*args)
    got = torch.compile(draw, backend="eager", fullgraph=True)(*args)
    assert want[1].tolist() == [1, 2, 6, 2]
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@pytest.mark.parametrize("counter_rng", [False, True])
def test_normal_at_is_the_draws_rows(counter_rng: bool) -> None:
    """``normal_at`` gives rows ``[rows[k], cols[k]]`` of the full draw, bit for bit, and advances
    the counters as it does (the masked black-box agents draw only the starting elements),
    also from keys and index hashes computed by the caller."""
    from hcgl_torch.rng import CounterRNG

    def make() -> RunRNG:
        rng = RunRNG(seeds_for_runs(5, 4), salt=3)
        return CounterRNG(rng.seeds, 3, torch.tensor([0, 2, 5, 1])) if counter_rng else rng

    full, part = make(), make()
    gen = torch.Generator().manual_seed(2)
    for step in range(70):  # past a key block of RunRNG's cache
        active = torch.rand(4, generator=gen) < 0.6
        rows, cols = torch.randint(0, 4, (5,), generator=gen), torch.randint(0, 3, (5,), generator=gen)
        want = full.normal((4, 3, 7), active)[rows, cols]
        given = {"key": part._key(), "index_hashes": RunRNG.row_index_hashes((4, 3, 7))} if step % 2 else {}
        assert torch.equal(part.normal_at((4, 3, 7), rows, cols, active, **given), want), step
        assert torch.equal(full.counter, part.counter)
    with pytest.raises(ValueError, match="run count"):
        part.normal_at((3, 3, 7), rows, cols)
