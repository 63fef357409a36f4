"""A raw batched env step shared by the environment tests."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from envs import SegwayLinearMotion, ShipSteering


def step(env: ShipSteering | SegwayLinearMotion, action: float | torch.Tensor) -> TensorDict:
    """Raw batched step with a scalar or per-element action."""
    a = torch.as_tensor(action, dtype=env.dtype).expand(*env.batch_size, 1)
    return env._step(TensorDict(action=a, batch_size=env.batch_size))
