"""A tiny batched counter environment for hand-checkable tests and examples."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from hcgl_torch.agents.base import Agent


class CounterEnv(EnvBase):
    """Observation = steps since reset ``t`` (float ``[1]``); reward = the applied action's
    first component; truncated when ``t == horizon``; terminated when ``t == terminate_at``
    (per element, ``0`` = never).

    Parameters
    ----------
    batch_size:
        any batch shape, e.g. ``(R, E)``.
    horizon:
        episode length limit (``truncated``).
    terminate_at:
        optional int tensor of ``batch_size``: the step at which each element terminates.
    action_dim:
        size of the action vector.
    """

    def __init__(self, batch_size=(), horizon: int = 10, terminate_at: torch.Tensor | None = None,
                 action_dim: int = 1, gamma: float = 1.0) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        bs = self.batch_size
        self.horizon = int(horizon)
        self.gamma = float(gamma)
        ta = torch.zeros(bs, dtype=torch.int64) if terminate_at is None else torch.as_tensor(terminate_at)
        self.terminate_at = ta.expand(bs).clone()
        self.observation_spec = Composite(observation=Unbounded((*bs, 1)), shape=bs)
        self.action_spec = Bounded(-1e6, 1e6, (*bs, action_dim))
        self.reward_spec = Unbounded((*bs, 1))
        flag = Categorical(2, (*bs, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs)
        self.t = torch.zeros(bs, dtype=torch.int64)

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.t = torch.zeros_like(self.t)
        else:
            self.t = torch.where(reset.reshape(self.batch_size), torch.zeros_like(self.t), self.t)
        z = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=self.t.unsqueeze(-1).float(), done=z, terminated=z.clone(),
                          truncated=z.clone(), batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.t = self.t + 1
        terminated = (self.t == self.terminate_at).unsqueeze(-1)
        truncated = (self.t >= self.horizon).unsqueeze(-1)
        reward = tensordict.get("action")[..., :1].clone()
        return TensorDict(observation=self.t.unsqueeze(-1).float(), reward=reward, terminated=terminated,
                          truncated=truncated, done=terminated | truncated, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        return None


class RecordingAgent(Agent):
    """A non-learning agent that records the protocol calls (for engine tests).

    ``act`` returns ``scale * obs[..., :action_dim] + episodes_started`` per element, so a
    test can read from the action both the observation it was computed from and which
    sub-episode it belongs to.
    """

    def __init__(self, runs: int = 1, action_dim: int = 1, gamma: float = 1.0, scale: float = 1.0) -> None:
        super().__init__(runs=runs, gamma=gamma)
        self.action_dim = action_dim
        self.scale = scale
        self.stores: list[tuple[TensorDict, torch.Tensor]] = []
        self.fits: list[torch.Tensor] = []
        self.starts: list[torch.Tensor] = []
        self.register_buffer("started", None)

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng) -> None:
        super().setup(obs_dim, self.action_dim, envs, rng)
        self.register_buffer("started", torch.zeros(self.runs, envs))

    def start_episode(self, obs: torch.Tensor, mask: torch.Tensor) -> None:
        self.starts.append(mask.clone())
        self.started = self.started + mask.to(self.started.dtype)

    def act(self, obs: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        started = self.started if self.started is not None else torch.zeros(obs.shape[:2])
        return self.scale * obs[..., : self.action_dim] + started.unsqueeze(-1)

    def store(self, transition: TensorDict, mask: torch.Tensor) -> None:
        self.stores.append((transition.clone(), mask.clone()))

    def fit(self, run_mask: torch.Tensor) -> dict[str, torch.Tensor]:
        self.fits.append(run_mask.clone())
        return {}
