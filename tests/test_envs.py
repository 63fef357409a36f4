"""Tests of the HCGL environments (fast, deterministic): ship and Segway dynamics against
hand-computed steps, episode flags, partial resets and seeding. Specs, gymnasium, rendering
and compiling: test_envs_interfaces.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs import SegwayLinearMotion, ShipSteering, segway_integrate
from tests.env_steps import step

F64 = torch.float64


def ship_at(state: list[float], small: bool = True, t: int = 0) -> ShipSteering:
    env = ShipSteering(small=small, dtype=F64)
    env.reset()
    env.set_state(torch.tensor(state, dtype=F64), t=t)
    return env


def ref_ship_step(state: np.ndarray, a: float, field: float, gs: tuple, ge: tuple) -> tuple:
    """Straight transcription of reference section 2.1 (float64 numpy)."""
    r = min(max(a, -math.pi / 12), math.pi / 12)
    st = np.array(state, dtype=np.float64)
    for _ in range(3):
        ns = np.array(
            [
                st[0] + 3 * math.cos(st[2]) * 0.2,
                st[1] + 3 * math.sin(st[2]) * 0.2,
                st[2] + st[3] * 0.2,
                st[3] + (r - st[3]) * 0.2 / 5,
            ]
        )
        ns[2] = math.pi - (math.pi - ns[2]) % (2 * math.pi)  # (-pi, pi]
        if ns[0] > field or ns[1] > field or ns[0] < 0 or ns[1] < 0:
            ns[:2] = ns[:2].clip(0, field)
            return ns, -100.0, True
        s, e, start, end = np.array(gs), np.array(ge), st[:2], ns[:2]
        rv, sv = e - s, end - start
        den = rv[0] * sv[1] - rv[1] * sv[0]
        if den != 0:
            q = start - s
            t = (q[0] * sv[1] - q[1] * sv[0]) / den
            u = (q[0] * rv[1] - q[1] * rv[0]) / den
            if 0 <= u <= 1 and 0 <= t <= 1:
                return ns, 0.0, True
        st = ns
    return st, -1.0, False


# ---------------------------------------------------------------------------- ship: hand steps
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ship_straight_from_small_init(dtype: torch.dtype) -> None:
    env = ShipSteering(small=True, dtype=dtype)
    obs0 = env.reset()["observation"]
    assert torch.allclose(obs0.double(), torch.tensor([0, 0, math.pi / 2, 0], dtype=F64), atol=1e-6)
    out = step(env, 0.0)
    obs = out["observation"].double()
    # 3 substeps straight north at V dt = 0.6: y = 1.8, x = 1.8 cos(pi/2) >= 0 stays inside
    assert 0.0 <= obs[0] < 1e-6
    assert obs[1].item() == pytest.approx(1.8, abs=1e-6)
    assert obs[2].item() == pytest.approx(math.pi / 2, abs=1e-6) and obs[3].item() == 0.0
    assert out["reward"].item() == -1.0 and not out["terminated"].item() and not out["done"].item()


def test_ship_turning_right() -> None:
    env = ShipSteering(small=True, dtype=F64)
    env.reset()
    obs = step(env, -0.1)["observation"]
    # omega: 0 -> -0.004 -> -0.00784 -> -0.0115264; theta lags omega by one substep
    th2 = math.pi / 2 - 0.0008
    expected = [
        0.6 * math.cos(math.pi / 2) * 2 + 0.6 * math.cos(th2),
        1.2 + 0.6 * math.sin(th2),
        th2 - 0.00784 * 0.2,
        -0.0115264,
    ]
    torch.testing.assert_close(obs, torch.tensor(expected, dtype=F64), rtol=0, atol=1e-12)


def test_ship_wall_clipping() -> None:
    # turning left from the small init leaves through x = 0 in the third substep
    env = ShipSteering(small=True, dtype=F64)
    env.reset()
    out = step(env, 0.1)
    obs = out["observation"]
    assert out["reward"].item() == -100.0 and out["terminated"].item() and out["done"].item()
    assert obs[0].item() == 0.0 and obs[1].item() == pytest.approx(1.2 + 0.6 * math.cos(0.0008), abs=1e-12)
    # east wall in the first substep: later substeps are skipped (x clipped, theta/omega moved once)
    env = ship_at([149.5, 50.0, 0.0, 0.0])
    out = step(env, math.pi / 12)
    torch.testing.assert_close(
        out["observation"], torch.tensor([150.0, 50.0, 0.0, 0.04 * math.pi / 12], dtype=F64)
    )
    assert out["reward"].item() == -100.0 and out["terminated"].item()
    env = ship_at([20.0, 149.9, math.pi / 2, 0.0])
    out = step(env, 0.0)
    assert out["observation"][1].item() == 150.0 and out["reward"].item() == -100.0


@pytest.mark.parametrize(
    ("start", "heading", "substeps", "reward"),
    [
        ((108.9, 108.9), math.pi / 4, 3, 0.0),  # x + y = 217.8: crosses x + y = 220 in substep 3
        ((109.3, 109.3), math.pi / 4, 2, 0.0),  # crosses in substep 2; substep 3 is skipped
        ((111.0, 111.0), -3 * math.pi / 4, 3, 0.0),  # from the other side
        ((97.9, 119.9), math.pi / 4, 3, -1.0),  # crosses the gate line at x = 99, off the gate
    ],
)
def test_ship_gate(start: tuple, heading: float, substeps: int, reward: float) -> None:
    env = ship_at([start[0], start[1], heading, 0.0])
    out = step(env, 0.0)
    d = 0.6 * substeps
    expected = [start[0] + d * math.cos(heading), start[1] + d * math.sin(heading), heading, 0.0]
    torch.testing.assert_close(out["observation"], torch.tensor(expected, dtype=F64))
    assert out["reward"].item() == reward and out["terminated"].item() == (reward == 0.0)


def test_ship_matches_reference_transcription() -> None:
    gen = np.random.default_rng(0)
    for small in (True, False):
        n = 3000
        env = ShipSteering(small=small, batch_size=(n,), dtype=F64)
        env.reset()
        f, (gx0, gy0), (gx1, gy1) = env.field_size, env.gate_start, env.gate_end
        st = np.stack(
            [
                gen.uniform(0, f, n),
                gen.uniform(0, f, n),
                gen.uniform(-math.pi, math.pi, n),
                gen.uniform(-math.pi / 12, math.pi / 12, n),
            ],
            -1,
        )
        k = n // 2  # near the gate, and near the walls
        st[:k, 0] = (gx0 + gx1) / 2 + gen.uniform(-12, 12, k)
        st[:k, 1] = (gy0 + gy1) / 2 + gen.uniform(-4, 4, k)
        st[k : k + 400, 0] = gen.uniform(0, 2, 400)
        st[:, :2] = st[:, :2].clip(0, f)
        act = gen.uniform(-0.6, 0.6, n)
        env.set_state(torch.tensor(st))
        out = step(env, torch.tensor(act)[:, None])
        ref = [ref_ship_step(st[i], act[i], f, env.gate_start, env.gate_end) for i in range(n)]
        np.testing.assert_allclose(out["observation"].numpy(), np.stack([r[0] for r in ref]), atol=1e-12)
        np.testing.assert_array_equal(out["reward"].numpy()[:, 0], [r[1] for r in ref])
        np.testing.assert_array_equal(out["terminated"].numpy()[:, 0], [r[2] for r in ref])
        assert {r[1] for r in ref} == {-1.0, 0.0, -100.0}


def test_ship_action_clipping() -> None:
    for a, clipped in ((10.0, math.pi / 12), (-3.0, -math.pi / 12)):
        o1 = step(ship_at([50.0, 50.0, 0.3, 0.01]), a)["observation"]
        o2 = step(ship_at([50.0, 50.0, 0.3, 0.01]), clipped)["observation"]
        assert torch.equal(o1, o2)


# ---------------------------------------------------------------------------- episode flags
def test_flags_truncation_and_absorbing() -> None:
    env = ship_at([50.0, 50.0, 0.0, 0.0], t=ShipSteering.horizon - 2)
    out = step(env, 0.0)
    assert (
        not out["truncated"].item()
        and not out["done"].item()
        and env.steps.item() == ShipSteering.horizon - 1
    )
    out = step(env, 0.0)
    assert out["truncated"].item() and out["done"].item() and not out["terminated"].item()
    seg = SegwayLinearMotion(dtype=F64)
    seg.reset()
    seg.set_state(torch.zeros(4, dtype=F64), t=SegwayLinearMotion.horizon - 1)
    out = step(seg, 0.0)
    assert out["truncated"].item() and not out["terminated"].item()
    # a terminated element is frozen: state held, reward 0, counter stops, still terminated
    env = ship_at([149.5, 50.0, 0.0, 0.0])
    o1 = step(env, 0.0)
    o2 = step(env, 0.0)
    assert torch.equal(o1["observation"], o2["observation"]) and o2["reward"].item() == 0.0
    assert o2["terminated"].item() and env.steps.item() == 1
    assert (ShipSteering.gamma, ShipSteering.horizon, SegwayLinearMotion.horizon) == (0.99, 5000, 1500)
    assert ShipSteering(batch_size=(2,), contiguous_obs=True).reset()["observation"].is_contiguous()


def test_partial_reset() -> None:
    for env in (ShipSteering(small=False, batch_size=(3,)), SegwayLinearMotion(batch_size=(3,))):
        env.reset()
        for _ in range(3):
            out = step(env, torch.tensor([[0.05], [-0.05], [0.1]]))
        before, t_before = env.state.clone(), env.steps.clone()
        # as in a TorchRL rollout, the input carries the current data of the elements kept
        td = env.reset(out.set("_reset", torch.tensor([[False], [True], [False]])))
        assert torch.equal(td["observation"][[0, 2]], before[[0, 2]])
        assert torch.equal(env.state[[0, 2]], before[[0, 2]]) and torch.equal(
            env.state[1], td["observation"][1]
        )
        assert torch.equal(env.steps, torch.tensor([t_before[0], 0, t_before[2]]))
        assert not torch.equal(td["observation"][1], before[1])
        if isinstance(env, SegwayLinearMotion):
            assert torch.equal(td["observation"][1], env._init)


def test_rollout_with_partial_resets() -> None:
    env = ShipSteering(small=True, batch_size=(2, 3))
    ro = env.rollout(150, break_when_any_done=False)
    done = ro["next", "done"][..., 0]
    assert done.any()
    # the step after a done starts from the (reset) initial state
    obs_after = ro["observation"][:, :, 1:][done[:, :, :-1]]
    assert torch.equal(obs_after, env._init_small.expand_as(obs_after))


# ---------------------------------------------------------------------------- seeding
def test_seeding_runs_equal_separate_processes() -> None:
    r_, e_, s = 3, 4, 11
    big = ShipSteering(small=False, batch_size=(r_, e_), seed=s)
    first = big.reset()["observation"]
    masks = torch.tensor([[0, 1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 1]], dtype=torch.bool)[..., None]
    second = big.reset(TensorDict(_reset=masks, batch_size=(r_, e_)))["observation"]
    third = big.reset()["observation"]
    for r in range(r_):
        one = ShipSteering(small=False, batch_size=(1, e_), seed=s + r)
        assert torch.equal(one.reset()["observation"][0], first[r])
        td = one.reset(TensorDict(_reset=masks[r : r + 1], batch_size=(1, e_)))
        assert torch.equal(td["observation"][0], second[r])
        assert torch.equal(one.reset()["observation"][0], third[r])
    flat = ShipSteering(small=False, batch_size=(e_,), seed=s)
    assert torch.equal(flat.reset()["observation"], first[0])
    again = ShipSteering(small=False, batch_size=(r_, e_), seed=s)
    assert torch.equal(again.reset()["observation"], first)
    again.set_seed(s + 1)
    assert not torch.equal(again.reset()["observation"], first)
    assert (first[..., :2] >= 0).all() and (first[..., :2] <= 1000).all()
    assert (first[..., 3].abs() <= math.pi / 12).all()


@pytest.mark.parametrize("cls", [ShipSteering, SegwayLinearMotion])
def test_batched_equals_unbatched(cls: type) -> None:
    kw = {"small": True} if cls is ShipSteering else {}
    batched = cls(batch_size=(2, 3), **kw)
    batched.reset()
    singles = [cls(**kw) for _ in range(6)]
    for e in singles:
        e.reset()
    gen = torch.Generator().manual_seed(0)
    scale = 0.3 if cls is ShipSteering else 6.0
    for _ in range(60):
        a = (torch.rand(2, 3, 1, generator=gen) * 2 - 1) * scale
        ob = step(batched, a)
        for i, e in enumerate(singles):
            o = step(e, a.reshape(6, 1)[i])
            for key in ("observation", "reward", "terminated", "truncated"):
                assert torch.equal(o[key], ob[key].reshape(6, *o[key].shape)[i]), key


# ---------------------------------------------------------------------------- segway
def test_segway_rk4_matches_fine_reference() -> None:
    from scipy.integrate import solve_ivp

    mr, mp, ip, ir, ll, r, g = 0.6, 2.55, 2.6e-2, 9.08e-4, 0.138, 0.055, 9.81

    def f(_t: float, s: np.ndarray, u: float) -> list[float]:
        _, al, wp, bd = s
        h1, h2, h3 = (mr + mp) * r**2 + ir, mp * r * ll * math.cos(al), ll**2 * mp + ip
        d, sa = h1 * h3 - h2**2, math.sin(al)
        return [
            -bd * r,
            wp,
            -(h2 * ll * mp * r * sa * wp**2 - g * h1 * ll * mp * sa + (h2 + h1) * u) / d,
            (h3 * ll * mp * r * sa * wp**2 - g * h2 * ll * mp * sa + (h3 + h2) * u) / d,
        ]

    states = [
        [-1, -math.pi / 8, 0, 0],
        [0.3, 0.2, -1.0, 5.0],
        [-1.5, 0.8, 3.0, -20.0],
        [1.0, -1.2, -6.0, 40.0],
    ]
    for s in states:
        for u in (-5.0, 0.0, 2.5, 5.0):
            ref = solve_ivp(f, (0, 0.01), s, args=(u,), method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
            got = torch.stack(segway_integrate(*torch.tensor(s, dtype=F64), torch.tensor(u, dtype=F64)))
            assert np.abs(got.numpy() - ref).max() < 1e-6


def test_segway_equilibrium_fall_clip_reward() -> None:
    env = SegwayLinearMotion(dtype=F64)
    env.reset()
    env.set_state(torch.tensor([0.5, 0.0, 0.0, 0.0], dtype=F64))
    for _ in range(100):
        out = step(env, 0.0)
    assert torch.equal(out["observation"], torch.tensor([0.5, 0.0, 0.0, 0.0], dtype=F64))
    assert out["reward"].item() == pytest.approx(-2.5, abs=1e-12)
    # wheel spinning, pendulum upright: x' = 1 - r beta_dot dt
    env.set_state(torch.tensor([1.0, 0.0, 0.0, 2.0], dtype=F64))
    out = step(env, 0.0)
    assert out["reward"].item() == pytest.approx(-(10 * (1 - 0.055 * 0.02) ** 2 + 0.1 * 4.0), abs=1e-12)
    env.set_state(torch.tensor([1.999, 0.0, 0.0, -10.0], dtype=F64))
    out = step(env, 0.0)
    assert out["reward"].item() == -10000.0 and out["terminated"].item()
    # a small perturbation falls: absorbing with -10000 once |alpha| > pi/2
    env.set_state(torch.tensor([0.0, 0.01, 0.0, 0.0], dtype=F64))
    out, n_steps = step(env, 0.0), 1
    while n_steps < 300 and not out["terminated"].item():
        out, n_steps = step(env, 0.0), n_steps + 1
    assert out["reward"].item() == -10000.0 and abs(out["observation"][1].item()) > math.pi / 2
    assert 30 < n_steps < 300
    # torque clipping and reward on the post-step state
    e1, e2 = SegwayLinearMotion(dtype=F64), SegwayLinearMotion(dtype=F64)
    e1.reset(), e2.reset()
    o1, o2 = step(e1, 100.0), step(e2, 5.0)
    assert torch.equal(o1["observation"], o2["observation"])
    s = o1["observation"]
    assert o1["reward"].item() == pytest.approx(
        -(10 * s[0] ** 2 + 3 * s[1] ** 2 + 0.1 * s[2] ** 2 + 0.1 * s[3] ** 2).item()
    )


def test_segway_first_angle_from_action_reference_quirk() -> None:
    """The original's flat-Segway bug (opt-in): the first step of an episode integrates from
    the angle in ``action[..., 1]``, later steps from the state's own."""
    env = SegwayLinearMotion(batch_size=[2], dtype=F64, first_angle_from_action=True)
    assert env.full_action_spec["action"].shape == (2, 2)
    env.reset()
    # element 0 "writes" alpha0 = 0 with u = 0: exactly upright, it never moves; element 1
    # writes the initial angle itself: the plain env's fall
    a = torch.tensor([[0.0, 0.0], [0.0, -math.pi / 8]], dtype=F64)
    plain = SegwayLinearMotion(dtype=F64)
    plain.reset()
    for _ in range(50):
        out = env._step(TensorDict(action=a, batch_size=[2]))
        ref = step(plain, 0.0)
        assert torch.equal(out["observation"][0], torch.tensor([-1.0, 0.0, 0.0, 0.0], dtype=F64))
        assert out["reward"][0].item() == -10.0
        assert torch.equal(out["observation"][1], ref["observation"])
        a = torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=F64)  # ignored after the first step
    # the first step's state: the torque u from the reset state, integrated from alpha0
    env.reset()
    out = env._step(TensorDict(action=torch.tensor([[2.0, 0.3], [2.0, 0.3]], dtype=F64), batch_size=[2]))
    want = segway_integrate(*torch.tensor([-1.0, 0.3, 0.0, 0.0], dtype=F64), torch.tensor(2.0, dtype=F64))
    assert torch.allclose(out["observation"][0], torch.stack(want), rtol=0, atol=1e-15)
    # a partial reset starts the element's next episode from alpha0 again
    env.fast_reset(torch.tensor([True, False]))
    assert env.steps.tolist() == [0, 1]


@pytest.mark.parametrize("engine", ["runner", "masked"])
def test_flat_segway_state_write_quirk_in_the_recipe_graph(engine: str) -> None:
    """With ``w0 = pi/8`` and zero gains the original's policy wrote wrap(-pi/8 + pi/8) = 0 into
    the state: the segway stands upright at x = -1 for the whole episode, J = -10 sum 0.99^t
    over 1500 steps; without the quirk it falls from -pi/8."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recipes"))
    import segway

    from hcgl_torch.runner import Runner

    results = {}
    for quirk in (True, False):
        env = SegwayLinearMotion(batch_size=[2, 1], first_angle_from_action=quirk, dtype=F64)
        graph = segway.flat_graph(env, 2, "RWR")
        dist = graph.block("rwr").agent.distribution
        dist.mu.data[:] = torch.tensor([math.pi / 8, 0.0, 0.0, 0.0], dtype=F64)
        dist.sigma.data[:] = 0.0
        runner = Runner(env, graph) if engine == "runner" else Runner(env, graph, compile="eager")
        results[quirk] = runner.evaluate(1, log=False)
    upright = -10.0 * (1 - 0.99**1500) / (1 - 0.99)
    assert results[True].L.tolist() == [1500.0, 1500.0]
    assert results[True].J.tolist() == pytest.approx([upright, upright], rel=1e-12)
    assert (results[False].L < 1500).all() and (results[False].J < -10000 * 0.99**200).all()
