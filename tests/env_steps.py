"""A raw batched env step and a short Segway, shared by the tests."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from envs import SegwayLinearMotion, ShipSteering


def step(env: ShipSteering | SegwayLinearMotion, action: float | torch.Tensor) -> TensorDict:
    """Raw batched step with a scalar or per-element action."""
    a = torch.as_tensor(action, dtype=env.dtype).expand(*env.batch_size, 1)
    return env._step(TensorDict(action=a, batch_size=env.batch_size))


class ShortSegway(SegwayLinearMotion):
    """Segway truncated at 300 steps, not 1500: learning runs balance for the whole episode,
    so an engine test reaches the horizon (both ends of an episode stay covered) in a fifth
    of the cycles."""

    horizon = 300
