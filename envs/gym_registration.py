"""Plain gymnasium versions of the HCGL environments and their registration.

The classes are unbatched ``gymnasium.Env`` s with numpy in/out. They run the very same
torch dynamics as the batched envs (a batch of one, in float64) so the two never drift
apart. Registered ids (on ``import envs``)::

    hcgl/ShipSteering-v0        kwargs: small=True (default) / False
    hcgl/ShipSteeringBig-v0     the same with small=False
    hcgl/SegwayLinearMotion-v0

``max_episode_steps`` is the task horizon (5000 / 1500); the envs also report
``truncated`` themselves at the horizon. Without ``import envs``,
``gymnasium.make("envs:hcgl/ShipSteering-v0")`` imports this package first (gymnasium's
``module:id`` form); a bare ``gymnasium.make("hcgl/ShipSteering-v0")`` then fails with
``NamespaceNotFound``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from envs.base import BatchedEnv
from envs.segway import MAX_U, SegwayLinearMotion
from envs.ship_steering import OMEGA_MAX, ShipSteering

SHIP_ID = "hcgl/ShipSteering-v0"
SHIP_BIG_ID = "hcgl/ShipSteeringBig-v0"
SEGWAY_ID = "hcgl/SegwayLinearMotion-v0"


class _TorchBackedEnv(gymnasium.Env):
    """A gymnasium view of a 0-D :class:`~envs.base.BatchedEnv` (float64 dynamics).

    Parameters
    ----------
    env:
        the batch-() torch environment, in float64.
    obs_dtype:
        numpy dtype of observations and of the spaces (float32 by default, float64 to get
        the dynamics' full precision).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: BatchedEnv, obs_dtype: type = np.float32) -> None:
        super().__init__()
        self._env = env
        self._obs_dtype = np.dtype(obs_dtype)
        self.gamma = env.gamma
        self.horizon = env.horizon

    def _obs(self, td: TensorDict) -> np.ndarray:
        return td.get("observation").numpy().astype(self._obs_dtype)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets the episode; ``seed`` re-seeds the env's RunRNG (run seed = ``seed``).

        ``options={"state": array}`` starts from a given state instead."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(int(seed))
        td = self._env.reset()
        if options is not None and "state" in options:
            self._env.set_state(torch.as_tensor(np.asarray(options["state"], dtype=np.float64)))
            td = td.set("observation", self._env.state.clone())
        return self._obs(td), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One env step; the action is clipped like in the batched env."""
        a = torch.as_tensor(np.asarray(action, dtype=np.float64).reshape(1))
        out = self._env._step(TensorDict._new_unsafe({"action": a}, batch_size=()))
        return (
            self._obs(out),
            float(out.get("reward")),
            bool(out.get("terminated")),
            bool(out.get("truncated")),
            {},
        )

    @property
    def state(self) -> np.ndarray:
        """The full-precision (float64) current state."""
        return self._env.state.numpy().copy()


class ShipSteeringGym(_TorchBackedEnv):
    """Unbatched gymnasium ShipSteering.

    Parameters
    ----------
    small:
        small (F=150) or big (F=1000) variant, see :class:`~envs.ship_steering.ShipSteering`.
    obs_dtype:
        numpy dtype of the observation space (the dynamics are float64).
    """

    def __init__(self, small: bool = True, obs_dtype: type = np.float32) -> None:
        super().__init__(ShipSteering(small=small, dtype=torch.float64), obs_dtype)
        f = self._env.field_size
        self.small = bool(small)
        self.field_size = f
        self.gate_start, self.gate_end = self._env.gate_start, self._env.gate_end
        self.observation_space = spaces.Box(
            low=np.array([0.0, 0.0, -math.pi, -OMEGA_MAX], dtype=self._obs_dtype),
            high=np.array([f, f, math.pi, OMEGA_MAX], dtype=self._obs_dtype),
            dtype=self._obs_dtype,
        )
        self.action_space = spaces.Box(-OMEGA_MAX, OMEGA_MAX, shape=(1,), dtype=self._obs_dtype)


class SegwayLinearMotionGym(_TorchBackedEnv):
    """Unbatched gymnasium SegwayLinearMotion.

    Parameters
    ----------
    obs_dtype:
        numpy dtype of the observation space (the dynamics are float64).
    substeps:
        RK4 substeps per dt (see :class:`~envs.segway.SegwayLinearMotion`).
    """

    def __init__(self, obs_dtype: type = np.float32, substeps: int | None = None) -> None:
        kw = {} if substeps is None else {"substeps": substeps}
        super().__init__(SegwayLinearMotion(dtype=torch.float64, **kw), obs_dtype)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=self._obs_dtype)
        self.action_space = spaces.Box(-MAX_U, MAX_U, shape=(1,), dtype=self._obs_dtype)


def register_envs() -> None:
    """Registers the HCGL ids with gymnasium (idempotent)."""
    entries = [
        (SHIP_ID, "envs.gym_registration:ShipSteeringGym", ShipSteering.horizon, {"small": True}),
        (SHIP_BIG_ID, "envs.gym_registration:ShipSteeringGym", ShipSteering.horizon, {"small": False}),
        (SEGWAY_ID, "envs.gym_registration:SegwayLinearMotionGym", SegwayLinearMotion.horizon, {}),
    ]
    for env_id, entry_point, horizon, kwargs in entries:
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry_point, max_episode_steps=horizon, kwargs=kwargs)
