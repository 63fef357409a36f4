"""One SB3 model of :class:`~hcgl_torch.agents.sb3.SB3Agent`, driven without ``learn()``:
its set-up after construction, the off-policy action rule (SB3's ``_sample_action`` on a
subset of the elements) and what of the model is saved and restored (SB3's own save list,
counters, action-space generator).
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import VectorizedActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import Tensor

from hcgl_torch.agents.deep_common import clone_state

# attributes SB3 advances while it trains / acts (schedules, target updates, logging)
COUNTERS = (
    "num_timesteps",
    "_n_updates",
    "_n_calls",
    "exploration_rate",
    "_current_progress_remaining",
    "_episode_num",
)


def prepare_model(model: BaseAlgorithm, algo: str, envs: int, total_timesteps: int, logger: Logger) -> None:
    """Make a freshly built model ready for the graph's loop: one action-noise process per
    element, what ``learn()`` would set up, the logger, and evaluation mode until a fit."""
    noise = getattr(model, "action_noise", None)
    if noise is not None and envs > 1 and not isinstance(noise, VectorizedActionNoise):
        model.action_noise = VectorizedActionNoise(noise, envs)
    # what _setup_learn would set (it also resets the env, which the graph owns)
    model._total_timesteps = total_timesteps
    model.num_timesteps = 0
    model.start_time = time.time_ns()
    model.ep_info_buffer = deque(maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    if algo == "DQN":
        model.exploration_rate = model.exploration_schedule(1.0)
    model.set_logger(logger)
    model.policy.set_training_mode(False)


def off_policy_action(model: OffPolicyAlgorithm, algo: str, obs: np.ndarray, m: Tensor) -> np.ndarray:
    """SAC / TD3 / DQN exploration actions for the rows ``obs`` (the elements ``m`` of E)."""
    n = obs.shape[0]
    if model.num_timesteps < model.learning_starts:  # SB3's warm-up: uniform actions
        return np.array([model.action_space.sample() for _ in range(n)])
    if algo == "DQN":  # epsilon-greedy per element with SB3's exploration_rate
        greedy, _ = model.policy.predict(obs, deterministic=True)
        explore = np.random.rand(n) < model.exploration_rate
        if explore.any():
            rand = np.array([model.action_space.sample() for _ in range(n)])
            greedy = np.where(explore, rand, greedy)
        return greedy
    # SAC / TD3: OffPolicyAlgorithm._sample_action (policy sample, then the action noise in
    # the scaled [-1, 1] space), restricted to the emitting elements' noise processes
    unscaled, _ = model.predict(obs, deterministic=False)
    scaled = model.policy.scale_action(unscaled)
    if model.action_noise is not None:
        noise = np.asarray(model.action_noise())
        if noise.ndim == 2:
            noise = noise[m.numpy()]
        scaled = np.clip(scaled + noise, -1, 1)
    return model.policy.unscale_action(scaled)


def torch_save_objects(model: BaseAlgorithm) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """SB3's own list of what to save: modules/optimizers with a state_dict, and tensors."""
    names, variables = model._get_torch_save_params()
    objs = {name: _attribute(model, name) for name in names}
    tensors = {name: _attribute(model, name) for name in variables}
    return objs, tensors


def _attribute(model: BaseAlgorithm, dotted: str) -> Any:
    """``model.a.b`` for ``"a.b"`` (SB3 names its save list by dotted attribute paths)."""
    obj = model
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def model_state(model: BaseAlgorithm) -> dict[str, Any]:
    """The model's learned state (copies): state dicts, tensors, counters, the action-space
    generator (warm-up / exploration samples). The replay buffer is the caller's choice."""
    objs, tensors = torch_save_objects(model)
    return {
        "state_dicts": {k: clone_state(o.state_dict()) for k, o in objs.items()},
        "tensors": {k: t.detach().clone() for k, t in tensors.items()},
        "counters": {k: getattr(model, k) for k in COUNTERS if hasattr(model, k)},
        "action_space_rng": model.action_space.np_random.bit_generator.state,
    }


def load_model_state(model: BaseAlgorithm, state: dict[str, Any]) -> None:
    """Restore what :func:`model_state` saved (in place: tensors are copied into the model's)."""
    objs, tensors = torch_save_objects(model)
    for k, o in objs.items():
        o.load_state_dict(clone_state(state["state_dicts"][k]))
    with torch.no_grad():
        for k, t in tensors.items():
            t.copy_(state["tensors"][k])
    for k, v in state["counters"].items():
        setattr(model, k, v)
    model.action_space.np_random.bit_generator.state = state["action_space_rng"]


def _sde_distribution(model: BaseAlgorithm) -> Any:
    """The gSDE distribution of a model that uses it (PPO's policy, SAC's actor), else None."""
    if not getattr(model, "use_sde", False):
        return None
    owner = getattr(model.policy, "actor", model.policy)
    return getattr(owner, "action_dist", None)


def sde_state(model: BaseAlgorithm) -> dict[str, Any]:
    """The current gSDE exploration matrices (``{}`` without gSDE, or before they are drawn)."""
    dist = _sde_distribution(model)
    names = ("exploration_mat", "exploration_matrices")
    if dist is None or not all(isinstance(getattr(dist, n, None), Tensor) for n in names):
        return {}
    return {"sde": {n: getattr(dist, n).detach().clone() for n in names}}


def load_sde_state(model: BaseAlgorithm, state: dict[str, Any]) -> None:
    """Restore what :func:`sde_state` saved."""
    dist = _sde_distribution(model)
    if dist is not None and "sde" in state:
        for name, value in state["sde"].items():
            setattr(dist, name, value.clone())
