"""The agent protocol every learning block drives.

An agent learns R independent runs at once. Every tensor it sees has the batch layout
``[R, E, ...]``: R runs (leading dim of all its parameters) times E parallel elements
(environments) per run. The learning block owns the induced-environment bookkeeping
(when a sub-episode starts/ends, which transitions are stored, when to fit); the agent
owns the statistics and the update.

Call order within one control cycle, per learning block (see ``docs/semantics.md``)::

    store(transition, mask)          # masked elements produced a transition this cycle
    fit(run_mask)                    # runs whose fit trigger fired (uses what was stored)
    start_episode(obs, mask)         # masked elements begin a new sub-episode
    act(obs, mask)                   # actions; the block uses those of the masked elements

The block skips ``start_episode`` / ``act`` on a cycle where their mask is all False.

Randomness comes only from ``self.rng`` (a :class:`~hcgl_torch.rng.RunRNG`), so that R
batched runs equal R separate runs with the same seeds. Draws pass the per-run ``active``
mask when they happen conditionally.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from hcgl_torch.rng import RunRNG, seeds_for_runs

#: Keys of a transition tensordict passed to :meth:`Agent.store` (batch ``[R, E]``).
TRANSITION_KEYS = ("observation", "action", "reward", "next_observation", "absorbing", "last", "duration")


class Agent(nn.Module, ABC):
    """Base class of batched agents.

    ``transition_keys`` names the transition entries :meth:`store` reads (default: all of
    :data:`TRANSITION_KEYS`); the learning block builds and tracks only those.

    :param runs: R, the number of independent runs whose parameters this agent holds.
    :param gamma: the agent's own discount in its induced environment.
    :param dtype: the dtype of its parameters (``None``: the environment's, float32 until the
        control graph sets it, :meth:`adopt_dtype`).
    """

    transition_keys: tuple[str, ...] = TRANSITION_KEYS
    #: the dtype of the agent's parameters, statistics and float actions
    dtype: torch.dtype = torch.float32
    #: the dtype a caller asked for (``None``: the environment's, see :meth:`adopt_dtype`)
    dtype_given: torch.dtype | None = None

    def __init__(self, runs: int = 1, gamma: float = 1.0, dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.runs = int(runs)
        self.gamma = float(gamma)
        self.dtype_given, self.dtype = dtype, dtype or torch.float32
        self.deterministic = False  # True: act with the mean (no exploration noise)
        self.obs_dim: int | None = None
        self.action_dim: int | None = None
        self.envs: int | None = None
        self.rng = RunRNG(seeds_for_runs(0, self.runs))

    def __setattr__(self, name: str, value) -> None:
        # Agents rebind plain tensor attributes every cycle; nn.Module.__setattr__ costs
        # microseconds per call. A name already in __dict__ is a plain attribute (parameters,
        # buffers and submodules live elsewhere), so it can be rebound directly.
        d = self.__dict__
        if name in d and not isinstance(value, (nn.Module, nn.Parameter)):
            d[name] = value
        else:
            super().__setattr__(name, value)

    # ------------------------------------------------------------------ set-up
    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        """Called once by the learning block when the batch shape is known.

        Allocates per-element state (E = ``envs``); subclasses extend and call super.
        """
        if rng.runs != self.runs:
            raise ValueError(f"{type(self).__name__}: rng has {rng.runs} runs, agent has {self.runs}")
        self.obs_dim, self.action_dim, self.envs, self.rng = obs_dim, action_dim, envs, rng

    def adopt_dtype(self, dtype: torch.dtype) -> None:
        """Run in ``dtype``, the environment's (the control graph calls it when it is built).

        An agent built without a dtype rebuilds its parameters from their init values in
        ``dtype`` (:meth:`_rebuild`); one built with another dtype, or already set up, is
        refused with a ``ValueError`` (the graph names the block)."""
        if dtype == self.dtype:
            return
        name = type(self).__name__
        if self.dtype_given is not None:
            raise ValueError(f"{name} was built with dtype={self.dtype_given}, the environment runs in {dtype}")
        if self.envs is not None:
            raise ValueError(f"{name} is set up in {self.dtype} already, the environment runs in {dtype}")
        self._rebuild(dtype)
        self.dtype = dtype

    def _rebuild(self, dtype: torch.dtype) -> None:
        """(Re)allocate the parameters in ``dtype`` from their init values (see :meth:`adopt_dtype`)."""
        raise ValueError(f"{type(self).__name__} runs in {self.dtype} only, the environment in {dtype}")

    # ------------------------------------------------------------------ protocol
    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        """Elements in ``mask`` ``[R, E]`` start a new sub-episode with observation ``obs``."""

    @abstractmethod
    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        """Actions ``[R, E, action_dim]`` for observations ``[R, E, obs_dim]``.

        ``mask`` ``[R, E]`` (optional): the elements whose action will be used; the others
        may get anything. Random draws pass its per-run ``any`` as ``active`` (so a run that
        uses no action draws nothing, as it would alone)."""

    @abstractmethod
    def store(self, transition: TensorDict, mask: Tensor) -> None:
        """Accumulate the transitions of the elements in ``mask`` ``[R, E]``.

        ``transition`` holds :data:`TRANSITION_KEYS`; ``absorbing`` and ``last`` are bool
        ``[R, E]``; ``last`` ends the element's sub-episode (it was cut by the horizon,
        the termination predicate or the env episode end); ``duration`` (int ``[R, E]``) is
        the number of env steps the action was held (semi-Markov discount ``gamma**duration``).
        """

    @abstractmethod
    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        """Update the runs in ``run_mask`` ``[R]`` from what they stored since their last
        fit, then forget it. Returns per-run diagnostics (``[R]`` tensors) for logging."""

    def clear(self, runs: Tensor | None = None) -> None:
        """Drop everything stored since the last fit (a new learn/evaluate call starts), of
        every run or only of the runs in the bool ``[R]`` mask ``runs``."""

    def parameter_norm(self) -> Tensor:
        """Per-run norm ``[R]`` of the learned parameters (for logging)."""
        norms = [p.detach().reshape(self.runs, -1).norm(dim=-1) ** 2 for p in self.parameters()]
        if not norms:
            return torch.zeros(self.runs)
        return torch.stack(norms).sum(0).sqrt()
