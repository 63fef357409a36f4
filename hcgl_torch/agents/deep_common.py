"""What the deep-RL adapters (:mod:`~hcgl_torch.agents.sb3`, :mod:`~hcgl_torch.agents.torchrl_agents`)
share: action bounds and scaling, gymnasium spaces of the induced environment, per-element
bookkeeping of emitted actions, copies of saved state, and the :class:`DeepAgent` base (one
model per run, state carried by ``get_extra_state``; the run-stacked
:class:`~hcgl_torch.agents.torchrl_batched.BatchedTorchRLAgent` replaces the per-run parts).

Randomness: every call into run r's model runs inside run r's own global-generator streams
(per-run seeds and :class:`~hcgl_torch.agents.deep_seeding.GlobalStreams`), so same seed =>
same numbers, batched or alone. (The run-stacked agent draws from its per-run
:class:`~hcgl_torch.rng.RunRNG` instead.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.deep_seeding import GlobalStreams, run_seeds
from hcgl_torch.rng import RunRNG

# ---------------------------------------------------------------------------- bounds & spaces


def action_bounds(
    action_low: float | Sequence[float] | Tensor | None,
    action_high: float | Sequence[float] | Tensor | None,
    action_dim: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Float32 bound vectors ``(low, high)`` of the continuous action.

    Scalars broadcast to ``action_dim`` (default 1); missing bounds default to ``[-1, 1]``.
    """

    def as_vec(x, default: float) -> np.ndarray:
        if x is None:
            return np.full((action_dim or 1,), default, dtype=np.float32)
        if isinstance(x, Tensor):
            x = x.detach().cpu().numpy()
        return np.asarray(x, dtype=np.float32).reshape(-1)

    low, high = as_vec(action_low, -1.0), as_vec(action_high, 1.0)
    dim = action_dim or max(low.size, high.size)
    low, high = np.broadcast_to(low, (dim,)).copy(), np.broadcast_to(high, (dim,)).copy()
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError("action bounds must be finite (tanh-squashed policies map onto [low, high])")
    if np.any(low >= high):
        raise ValueError(f"action_low {low} must be below action_high {high}")
    return low, high


def scale_action(action: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``[low, high] -> [-1, 1]``."""
    return 2.0 * (action - low) / (high - low) - 1.0


def unscale_action(action: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``[-1, 1] -> [low, high]`` (where a tanh-squashed policy's output lands)."""
    return low + 0.5 * (action + 1.0) * (high - low)


def observation_space(obs_dim: int) -> spaces.Box:
    """The induced observation space: unbounded float32 vectors of ``obs_dim``."""
    return spaces.Box(-np.inf, np.inf, shape=(int(obs_dim),), dtype=np.float32)


def action_space(low: np.ndarray | None, high: np.ndarray | None, n_actions: int | None) -> spaces.Space:
    """``Discrete(n_actions)`` if given, else the ``Box(low, high)`` of the block's action."""
    if n_actions is not None:
        return spaces.Discrete(int(n_actions))
    return spaces.Box(low, high, dtype=np.float32)


class PlaceholderEnv(gymnasium.Env):
    """A gymnasium env that only *declares* a block's induced spaces.

    SB3 models need an env to read the spaces from; the graph's own loop does the
    stepping, so ``reset``/``step`` must never be called.
    """

    metadata: dict = {"render_modes": []}

    def __init__(self, obs_space: spaces.Space, act_space: spaces.Space) -> None:
        super().__init__()
        self.observation_space = obs_space
        self.action_space = act_space

    def reset(self, *, seed=None, options=None):  # noqa: ANN001
        raise RuntimeError(
            "PlaceholderEnv only declares the spaces of a learning block; the control graph "
            "drives the model (no learn(), no env.reset())"
        )

    def step(self, action):  # noqa: ANN001
        raise RuntimeError(
            "PlaceholderEnv only declares the spaces of a learning block; the control graph "
            "drives the model (no learn(), no env.step())"
        )


# ---------------------------------------------------------------------------- transitions


def run_rows(transition: TensorDict, mask: Tensor, r: int) -> dict[str, Tensor]:
    """The transitions of run ``r`` selected by ``mask[r]``, flattened to ``N`` rows (CPU):
    ``observation [N, obs_dim]``, ``action [N, A]``, ``reward [N]``, ``next_observation``,
    ``absorbing [N]``, ``last [N]`` (bool) and ``duration [N]`` (int64, 1 when missing)."""
    m = mask[r]
    e = m.shape[0]
    out: dict[str, Tensor] = {}
    for key in ("observation", "next_observation"):
        out[key] = transition[key][r][m].reshape(int(m.sum()), -1).float().cpu()
    out["action"] = transition["action"][r][m].reshape(int(m.sum()), -1).cpu()
    out["reward"] = transition["reward"][r].reshape(e, -1)[m][:, 0].float().cpu()
    for key in ("absorbing", "last"):
        out[key] = transition[key][r].reshape(e)[m].to(torch.bool).cpu()
    duration = transition.get("duration", None)
    if duration is None:
        out["duration"] = torch.ones(int(m.sum()), dtype=torch.int64)
    else:
        out["duration"] = duration[r].reshape(e)[m].to(torch.int64).cpu()
    return out


class EmittedActions:
    """Per element, the action the block actually emitted last (for on-policy learners that
    need the *sampled* action and its log-probability, not the clipped/held copy).

    The block passes ``act(obs, mask)`` the elements whose new action it emits; the next
    transition an element stores uses that action. Without a mask (an older caller), the
    emitting elements are taken to be those that stored or started this cycle (the block's
    rule ``emit = start | (cont & ~last)``; where the env episode ended, the reset pass that
    follows overwrites the action).
    """

    def __init__(self, runs: int, envs: int) -> None:
        self.runs, self.envs = runs, envs
        self.values: dict[str, Tensor] = {}
        self._marked = torch.zeros(runs, envs, dtype=torch.bool)

    def mark(self, mask: Tensor) -> None:
        """Elements that stored or started this cycle (used when ``act`` gets no mask)."""
        self._marked |= mask.to(torch.bool).cpu().reshape(self.runs, self.envs)

    def record(self, mask: Tensor | None = None, **values: Tensor) -> None:
        """Keep ``values`` (each ``[R, E, ...]``) where ``mask`` (default: the marks) emits."""
        upd = self._marked if mask is None else mask.to(torch.bool).cpu().reshape(self.runs, self.envs)
        for k, v in values.items():
            v = v.detach().cpu()
            old = self.values.get(k)
            if old is None or old.shape != v.shape:
                old = torch.zeros_like(v)
            m = upd.reshape(self.runs, self.envs, *([1] * (v.dim() - 2)))
            self.values[k] = torch.where(m, v, old)
        self._marked = torch.zeros_like(self._marked)

    def get(self, key: str, r: int, mask: Tensor) -> Tensor:
        return self.values[key][r][mask.cpu()]


# ---------------------------------------------------------------------------- state


def clone_state(x: Any) -> Any:
    """A copy of a (nested) state dict whose tensors and TensorDicts are detached clones, so a
    saved state never aliases live parameters / optimizer moments / buffers."""
    if isinstance(x, Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: clone_state(v) for k, v in x.items()}
    if isinstance(x, list):
        return [clone_state(v) for v in x]
    if hasattr(x, "clone") and hasattr(x, "batch_size"):  # TensorDict (e.g. a replay storage)
        return x.clone()
    return x


# ---------------------------------------------------------------------------- base class


def check_algorithm(owner: str, algo: str, algorithms, n_actions: int | None, continuous: tuple[str, ...]) -> str:
    """Validate an algorithm name against its action kind; returns it upper-cased."""
    algo = algo.upper()
    if algo not in algorithms:
        raise ValueError(f"{owner}: algo must be one of {list(algorithms)}, got {algo!r}")
    if algo == "DQN" and n_actions is None:
        raise ValueError(f"{owner}('DQN') needs n_actions (the block's action is the action index)")
    if algo in continuous and n_actions is not None:
        raise ValueError(f"{owner}('{algo}') is for continuous actions; n_actions is for DQN/PPO")
    return algo


class DeepAgent(Agent):
    """One deep-RL model per run behind the :class:`~hcgl_torch.agents.base.Agent` protocol.

    Subclasses implement :meth:`_build` (create run r's model), :meth:`_run_state` /
    :meth:`_load_run_state` (its parameters, optimizer states, counters) and
    :meth:`_run_parameters` (for :meth:`parameter_norm`). The models are *not* registered as
    sub-modules (their parameters have no leading run dim); their state travels in the
    agent's ``get_extra_state``, so ``graph.state_dict()`` carries it and
    ``graph.load_state_dict`` restores it — also into an agent not yet set up (applied at
    :meth:`setup`).

    Parameters
    ----------
    runs, gamma:
        see :class:`~hcgl_torch.agents.base.Agent`.
    seed:
        mixed into each run's model seed (see :func:`~hcgl_torch.agents.deep_seeding.run_seeds`).
    name:
        used for logging (TensorBoard tag prefix); use the block's name.
    action_low, action_high, action_dim:
        bounds of a continuous action (default ``[-1, 1]`` of ``action_dim``).
    n_actions:
        number of discrete actions (discrete algorithms; the action is then the index).
    device:
        device of the networks (``"cpu"`` by default).
    save_replay_buffer:
        also put the replay buffers into the state (large; off by default).
    """

    def __init__(
        self,
        runs: int = 1,
        gamma: float = 0.99,
        seed: int = 0,
        name: str | None = None,
        action_low=None,
        action_high=None,
        action_dim: int | None = None,  # noqa: ANN001
        n_actions: int | None = None,
        device: str | torch.device = "cpu",
        save_replay_buffer: bool = False,
        action_dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(runs=runs, gamma=gamma)
        self.seed_offset = int(seed)
        self.name = name
        self.n_actions = None if n_actions is None else int(n_actions)
        self.discrete = self.n_actions is not None
        if self.discrete:
            if action_low is not None or action_high is not None:
                raise ValueError("give either n_actions (discrete) or action_low/action_high (continuous)")
            self.low = self.high = None
            self.action_dim = 1
        else:
            self.low, self.high = action_bounds(action_low, action_high, action_dim)
            self.action_dim = int(self.low.size)
        self.device = torch.device(device)
        self.save_replay_buffer = bool(save_replay_buffer)
        self.action_dtype = self.dtype = action_dtype
        self.models: list = []
        self._pending_state: dict | None = None
        self._since_fit: list[int] = []

    def _rebuild(self, dtype: torch.dtype) -> None:
        # the networks stay float32 (observations are cast in); the actions come out in dtype
        self.action_dtype = dtype

    # ------------------------------------------------------------------ set-up
    @property
    def built(self) -> bool:
        return len(self.models) == self.runs

    def clear(self, runs: Tensor | None = None) -> None:
        if not self.built:
            if self._pending_state is not None and "since_fit" in self._pending_state:
                # a loaded state not applied yet (the block binds on the first pass, after the clear)
                keep = [False] * self.runs if runs is None else (~runs.reshape(self.runs).cpu()).tolist()
                since = [n if k else 0 for n, k in zip(self._pending_state["since_fit"], keep)]
                self._pending_state = {**self._pending_state, "since_fit": since}
            return
        if runs is None:
            self._since_fit = [0] * self.runs
            self._rollouts = [[] for _ in range(self.runs)]
            return
        for r in runs.reshape(self.runs).nonzero().flatten().tolist():
            self._since_fit[r] = 0
            self._rollouts[r] = []

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        if action_dim != self.action_dim:
            raise ValueError(
                f"{type(self).__name__}: block action_dim {action_dim} != agent action_dim {self.action_dim}"
            )
        if self.built:
            if (obs_dim, envs) != (self.obs_dim, self.envs):
                raise ValueError(
                    f"{type(self).__name__}: already set up for obs_dim={self.obs_dim}, "
                    f"envs={self.envs}; got obs_dim={obs_dim}, envs={envs}"
                )
            super().setup(obs_dim, action_dim, envs, rng)
            return
        super().setup(obs_dim, action_dim, envs, rng)
        self.seeds = run_seeds(rng, self.seed_offset)
        self.streams = GlobalStreams(self.seeds, self.device)
        self.models = []
        for r in range(self.runs):
            with self.streams.construct(r):
                self.models.append(self._build(r))
        self._since_fit = [0] * self.runs
        if self._pending_state is not None:
            state, self._pending_state = self._pending_state, None
            self.set_extra_state(state)

    def _build(self, r: int):  # noqa: ANN202
        raise NotImplementedError

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict:
        if not self.built:
            return {"built": False} if self._pending_state is None else self._pending_state
        return {
            "built": True,
            "obs_dim": self.obs_dim,
            "envs": self.envs,
            "streams": self.streams.state_dict(),
            "since_fit": list(self._since_fit),
            "runs": [self._run_state(r) for r in range(self.runs)],
        }

    def set_extra_state(self, state: dict) -> None:
        if not state.get("built", False):
            return
        if not self.built:
            self._pending_state = state  # applied by setup() once the shapes are known
            return
        if state["obs_dim"] != self.obs_dim or len(state["runs"]) != self.runs:
            raise ValueError(
                f"{type(self).__name__}: state for obs_dim={state['obs_dim']}, "
                f"{len(state['runs'])} runs; agent has obs_dim={self.obs_dim}, {self.runs} runs"
            )
        self.streams.load_state_dict(state["streams"])
        self._since_fit = list(state["since_fit"])
        for r in range(self.runs):
            self._load_run_state(r, state["runs"][r])

    def _run_state(self, r: int) -> dict:
        raise NotImplementedError

    def _load_run_state(self, r: int, state: dict) -> None:
        raise NotImplementedError

    def _run_parameters(self, r: int) -> list[Tensor]:
        raise NotImplementedError

    def parameter_norm(self) -> Tensor:
        """Per-run norm ``[R]`` of the learned network parameters."""
        if not self.built:
            return torch.zeros(self.runs)
        out = []
        for r in range(self.runs):
            sq = sum(float(p.detach().double().pow(2).sum()) for p in self._run_parameters(r))
            out.append(math.sqrt(sq))
        return torch.tensor(out)

    # ------------------------------------------------------------------ helpers
    def _runs_to_fit(self, run_mask: Tensor) -> list[int]:
        return [r for r, m in enumerate(run_mask.reshape(-1).tolist()) if m]

    def _diagnostics(self, per_run: dict[int, dict[str, float]]) -> dict[str, Tensor]:
        """``{key: [R]}`` from ``{run: {key: value}}``; NaN where a run reported nothing."""
        keys = sorted({k for d in per_run.values() for k in d})
        out = {}
        for k in keys:
            v = torch.full((self.runs,), float("nan"))
            for r, d in per_run.items():
                if k in d:
                    v[r] = float(d[k])
            out[k] = v
        return out

    def _act_mask(self, obs: Tensor, mask: Tensor | None) -> Tensor:
        """Bool ``[R, E]`` (CPU) of the elements whose action is used (all without a mask).
        Runs with none draw nothing, as they would alone."""
        if mask is None:
            return torch.ones(obs.shape[:2], dtype=torch.bool)
        return mask.to(torch.bool).cpu().reshape(obs.shape[:2])

    def _emit(self, actions: Tensor, like: Tensor) -> Tensor:
        return actions.to(device=like.device, dtype=self.action_dtype)
