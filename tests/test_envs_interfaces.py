"""Environment interfaces: TorchRL spec checks, gymnasium registration and partial resets,
trajectory rendering, and the compiled step against eager."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import envs
from envs import SegwayLinearMotion, ShipSteering, make_gym_env
from envs.render import render_segway_trajectories, render_ship_trajectories
from tests.env_steps import step

F64 = torch.float64


# ---------------------------------------------------------------------------- specs, gym, render
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
@pytest.mark.parametrize(
    "make",
    [
        lambda b: ShipSteering(True, b),
        lambda b: ShipSteering(False, b),
        lambda b: SegwayLinearMotion(b, dtype=F64),
    ],
)
def test_check_env_specs(batch: tuple, make: object) -> None:
    env = make(batch)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (*batch, 4)
    assert env.full_done_spec["truncated"].shape == (*batch, 1)


@pytest.mark.parametrize(
    ("env_id", "kw"), [(envs.SHIP_ID, {}), (envs.SHIP_ID, {"small": False}), (envs.SEGWAY_ID, {})]
)
def test_gymnasium_env(env_id: str, kw: dict) -> None:
    genv = gymnasium.make(env_id, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(genv.unwrapped)
    # same numbers as the batched env in float64
    cls_env = (
        ShipSteering(dtype=F64, seed=7, **kw) if "Ship" in env_id else SegwayLinearMotion(dtype=F64, seed=7)
    )
    inner = genv.unwrapped
    obs, _ = genv.reset(seed=7)
    td = cls_env.reset()
    np.testing.assert_array_equal(inner.state, td["observation"].numpy())
    assert obs.dtype == np.float32 and genv.spec.max_episode_steps == cls_env.horizon
    for a in (0.05, -0.1, 0.02):
        obs, rew, term, trunc, _ = genv.step(np.array([a], dtype=np.float32))
        out = step(cls_env, float(np.float32(a)))
        np.testing.assert_array_equal(inner.state, out["observation"].numpy())
        assert rew == out["reward"].item() and term == out["terminated"].item()


def test_make_gym_env_partial_resets() -> None:
    env = make_gym_env("Pendulum-v1", num_envs=3, seed=1)
    check_env_specs(env)
    ro = env.rollout(420, break_when_any_done=False)
    assert ro.shape == (3, 420)
    assert torch.equal(ro["next", "truncated"][..., 0].nonzero()[:, 1], torch.tensor([199, 399] * 3))
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set("action", env.action_spec.rand()))["next"].clone()
    before = td["observation"].clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    after = env.reset(td)["observation"]
    assert torch.equal(after[1:], before[1:]) and not torch.equal(after[0], before[0])
    big = make_gym_env(envs.SHIP_ID, num_envs=2, seed=3, small=False)  # copy i: seed 3 + i
    first = big.reset()["observation"]
    for i in range(2):
        one = ShipSteering(small=False, dtype=F64, seed=3 + i)
        one.reset()  # set_seed's reset
        torch.testing.assert_close(first[i], one.reset()["observation"].float())
    ship = make_gym_env(envs.SHIP_ID, num_envs=2, seed=0, small=True)
    ro = ship.rollout(200, break_when_any_done=False)
    done = ro["next", "done"][..., 0]
    assert done.any()
    init = torch.tensor([0.0, 0.0, math.pi / 2, 0.0])
    obs_after = ro["observation"][:, 1:][done[:, :-1]]
    torch.testing.assert_close(obs_after, init.expand_as(obs_after))


def test_render(tmp_path: object) -> None:
    env = ShipSteering(small=True, batch_size=(3,))
    ro = env.rollout(40, break_when_any_done=False)
    p1 = render_ship_trajectories(ro["observation"], tmp_path / "ship.png", env=env)
    seg = SegwayLinearMotion(batch_size=(2,))
    ro2 = seg.rollout(50)
    p2 = render_segway_trajectories(ro2, tmp_path / "sub" / "segway.png")
    for p in (p1, p2):
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("make", [lambda c: ShipSteering(small=True, batch_size=[2, 3], seed=1, compile_step=c),
                                  lambda c: SegwayLinearMotion(batch_size=[2, 3], seed=1, compile_step=c)],
                         ids=["ship", "segway"])
def test_compiled_step_matches_eager(make):
    envs_ = [make(False), make(True)]
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(30, 2, 3, 1, generator=g) * 0.6 - 0.3
    outs = []
    for env in envs_:
        td = env.reset()
        rows = []
        for a in actions:
            td["action"] = a
            nxt = env.step(td)["next"]
            rows.append(torch.cat([nxt["observation"], nxt["reward"], nxt["done"].float()], -1))
        outs.append(torch.stack(rows))
    # fused kernels round differently, nothing more
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-4, atol=1e-4)
