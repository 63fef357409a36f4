"""Any gymnasium id as a batched TorchRL environment.

``make_gym_env`` builds a gymnasium :class:`~gymnasium.vector.SyncVectorEnv` with
autoreset **disabled** (``AutoresetMode.DISABLED``, gymnasium >= 1.1) and wraps it with
torchrl's :class:`~torchrl.envs.GymWrapper`. For that mode torchrl 0.15 returns the plain
wrapper (no ``VecGymEnvTransform``) and forwards TorchRL partial resets
(``tensordict["_reset"]``) to gymnasium as ``reset(options={"reset_mask": ...})``, so the
wrapped env behaves like a native TorchRL batched env: the step after a ``done`` is only
taken once that element has been reset (``env.rollout(..., break_when_any_done=False)`` or
``step_and_maybe_reset`` do it), and the final observation is the true one.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from torchrl.envs import GymWrapper

import envs.gym_registration  # noqa: F401  (registers the hcgl/ ids)


def make_gym_env(
    env_id: str,
    num_envs: int = 1,
    seed: int | None = 0,
    device: torch.device | str | None = None,
    **kwargs: Any,
) -> GymWrapper:
    """A TorchRL env of batch ``[num_envs]`` running ``num_envs`` copies of ``env_id``.

    Parameters
    ----------
    env_id:
        any registered gymnasium id (e.g. ``"Pendulum-v1"``, ``"hcgl/ShipSteering-v0"``).
    num_envs:
        number of copies (the batch size).
    seed:
        copy i is seeded ``seed + i`` (gymnasium's vector convention; torchrl's ``set_seed``
        does it with a ``reset(seed=...)``, so the first ``env.reset()`` afterwards is the
        second episode start of each stream). None leaves the envs unseeded.
    device:
        device of the TorchRL tensors.
    kwargs:
        passed to ``gymnasium.make`` for every copy.
    """
    if num_envs < 1:
        raise ValueError("num_envs must be >= 1")

    def make_one() -> gymnasium.Env:
        return gymnasium.make(env_id, **kwargs)

    vec = SyncVectorEnv([make_one for _ in range(num_envs)], autoreset_mode=AutoresetMode.DISABLED)
    env = GymWrapper(vec, device=device)
    if seed is not None:
        env.set_seed(int(seed))
    return env
