"""Shared machinery of the natively batched HCGL environments.

Every environment here is a stateful TorchRL :class:`~torchrl.envs.EnvBase` whose whole
batch is advanced by vectorised torch code (no Python loop over elements).

Run dimension rule. Randomness comes from a :class:`~hcgl_torch.rng.RunRNG` with one
stream per run. For a batch of 2 or more dims the leading dim is the run dim:
``R = batch_size[0]``, and the elements ``env[r, ...]`` belong to run r. For a 0-D or 1-D
batch there is a single run (``R = 1``) owning every element. Seeding with ``s`` gives run r
the seed ``s + r`` (:func:`~hcgl_torch.rng.seeds_for_runs`), so run r of a ``[R, E]`` env
seeded ``s`` behaves exactly like a ``[1, E]`` (or ``[E]``) env seeded ``s + r``.

Episode bookkeeping per element: a step counter ``t`` (``truncated`` once ``t >= horizon``
and not terminated) and an absorbing flag (``terminated``). Stepping an element that has
already terminated is a no-op (its state is held, its reward is 0, ``terminated`` stays
True, its counter does not advance): it must be reset, e.g. with a partial reset through
the ``"_reset"`` mask.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from hcgl_torch.rng import CounterRNG, RunRNG, seeds_for_runs


def scalar_consts(
    dtype: torch.dtype, device: torch.device | str | None = None, **values: float
) -> SimpleNamespace:
    """0-d tensors of ``dtype`` for the scalars of a step function.

    A Python-float operand costs a conversion on every op (about twice the op's cost for small
    tensors); a 0-d tensor of the state's dtype does not, and on any device it is used as a
    scalar. Parameters: the dtype/device of the state and ``name=value`` pairs.
    """
    return SimpleNamespace(**{k: torch.tensor(v, dtype=dtype, device=device) for k, v in values.items()})


def run_count(batch_size: Sequence[int]) -> int:
    """Number of runs R of a batch shape: ``batch_size[0]`` for >= 2 dims, else 1."""
    return int(batch_size[0]) if len(batch_size) >= 2 else 1


class BatchedEnv(EnvBase):
    """Base of the stateful, batched HCGL environments.

    Parameters
    ----------
    batch_size:
        any batch shape; see the module docstring for which dim is the run dim.
    device:
        device of the state and of every returned tensor (default CPU).
    dtype:
        floating dtype of the state, observations and rewards (float32 or float64).
    seed:
        base seed; run r draws from the stream of seed ``seed + r``.
    salt:
        RunRNG salt distinguishing this environment's stream from agents' streams.
    compile_step:
        run the step's arithmetic through ``torch.compile`` (see :func:`maybe_compile`;
        several times faster at large batches, seconds to compile on the first step).
    contiguous_obs:
        the state is stored component-major (``[obs_dim, *batch, 1]``, every component
        contiguous, which keeps the vectorised step cheap) and ``"observation"`` is the
        ``[*batch, obs_dim]`` transposed *view* of it (not contiguous: use ``reshape``, not
        ``view``). True returns a contiguous copy instead (costs one copy per step).

    Subclasses set ``obs_dim``, ``gamma`` and ``horizon`` and implement :meth:`_initial_state`
    and :meth:`_step`. A step builds a *new* state buffer (returned observations are never
    written to afterwards) and calls :meth:`_commit`. Per-element tensors have the shape
    ``[*batch, 1]`` of the done/reward entries, so no reshapes are needed in the step.
    """

    obs_dim: int = 4
    gamma: float = 0.99
    horizon: int = 1

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int = 0,
        salt: int = 0,
        contiguous_obs: bool = False,
        compile_step: bool = False,
    ) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dtype}")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.dtype = dtype
        self.runs = run_count(self.batch_size)
        self.contiguous_obs = bool(contiguous_obs)
        self.compile_step = bool(compile_step)
        self._salt = int(salt)
        dev = self._tensor_device
        self._elem_shape = (*self.batch_size, 1)
        self._set_buf(torch.zeros((self.obs_dim, *self._elem_shape), dtype=dtype, device=dev))
        self._t = torch.zeros(self._elem_shape, dtype=torch.int64, device=dev)
        self._alive = torch.ones(self._elem_shape, dtype=torch.bool, device=dev)
        self._horizon_t = torch.tensor(self.horizon, dtype=torch.int64, device=dev)
        self.rng = RunRNG(seeds_for_runs(seed, self.runs).to(dev), salt=self._salt)
        self._make_common_specs()

    # ------------------------------------------------------------------ helpers
    @property
    def _tensor_device(self) -> torch.device:
        return self.device if self.device is not None else torch.device("cpu")

    def _make_common_specs(self) -> None:
        """Reward and done specs shared by all environments."""
        dev, b = self._tensor_device, self.batch_size
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*b, 1), dtype=self.dtype, device=dev), shape=b, device=dev
        )
        done = Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=b, device=dev
        )

    def _set_buf(self, buf: Tensor) -> None:
        """Installs a new state buffer ``[obs_dim, *batch, 1]`` and its component views."""
        self._buf = buf
        self._comp = buf.unbind(0)

    def _per_run(self, mask: Tensor) -> Tensor:
        """Per-run ``any`` of an element mask ``[*batch, 1]`` (returns ``[R]`` bool)."""
        return mask.reshape(self.runs, -1).any(-1)

    def _initial_state(self, mask: Tensor | None, rng: RunRNG | None = None) -> Tensor:
        """Initial states ``[obs_dim, *batch, 1]`` for the elements in ``mask`` (``[*batch, 1]``;
        None = all). Entries outside ``mask`` may hold anything. Random draws come from
        ``rng`` (default ``self.rng``) and must pass ``active=self._per_run(mask)``."""
        raise NotImplementedError

    def _commit(self, buf: Tensor, alive: Tensor, alive0: Tensor, reward: Tensor) -> TensorDictBase:
        """Stores the new state and flags (``alive0``: alive before the step) and returns the
        step output."""
        self._set_buf(buf)
        self._alive = alive
        self._t = self._t + alive0
        return self._out(reward)

    def _out(self, reward: Tensor | None) -> TensorDictBase:
        """Output tensordict of the current state, counters and flags (+ reward ``[*batch, 1]``)."""
        src = self._out_dict(self._buf, self._t, self._alive, reward)
        return TensorDict._new_unsafe(src, batch_size=self.batch_size, device=self.device)

    def _out_dict(self, buf: Tensor, t: Tensor, alive: Tensor, reward: Tensor | None) -> dict[str, Tensor]:
        over = t >= self._horizon_t
        dead = ~alive
        obs = buf.squeeze(-1).movedim(0, -1)
        src = {
            "observation": obs.contiguous() if self.contiguous_obs else obs,
            "done": over | dead,
            "terminated": dead,
            "truncated": over & alive,
        }
        if reward is not None:
            src["reward"] = reward
        return src

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        """Resets the elements flagged by ``tensordict["_reset"]`` (``[*batch, 1]`` bool),
        or every element when there is no such entry. The others keep their state."""
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None:
            self._set_buf(self._initial_state(None).clone())
            self._t = torch.zeros_like(self._t)
            self._alive = torch.ones_like(self._alive)
            return self._out(None)
        return self.fast_reset(mask)

    def _set_seed(self, seed: int | None) -> None:
        """Re-seeds the streams: run r gets ``seed + r``; counters restart at 0."""
        seed = 0 if seed is None else int(seed)
        self.rng = RunRNG(seeds_for_runs(seed, self.runs).to(self._tensor_device), salt=self._salt)

    # ------------------------------------------------------------------ hot-loop API
    def fast_step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """What ``env.step(td)["next"]`` holds (observation, reward, done flags), without
        TorchRL's generic per-call processing, which adds nothing here: the output already
        carries every done key. ``tensordict`` needs only ``"action"``. For hot loops (the
        :class:`~hcgl_torch.runner.Runner`); transforms are not applied, so call it on this
        class only, not through a wrapper."""
        return self._step(tensordict)

    def fast_reset(self, mask: Tensor) -> TensorDictBase:
        """Partial reset of the elements in the bool ``mask`` (``[*batch]`` or
        ``[*batch, 1]``), without TorchRL's generic processing: returns the observation and
        done flags of *every* element (the others' are unchanged, no reward entry). See
        :meth:`fast_step`."""
        mask = mask.reshape(self._elem_shape).to(self._tensor_device)
        self._set_buf(torch.where(mask, self._initial_state(mask), self._buf))
        self._t = self._t.masked_fill(mask, 0)
        self._alive = self._alive | mask
        return self._out(None)

    # ------------------------------------------------------------------ masked engine API
    def pure_state(self) -> dict[str, Tensor]:
        """The state as a dict of tensors, for the masked engine (:mod:`hcgl_torch.engine`),
        which steps it with :meth:`pure_step` / :meth:`pure_reset` and hands it back with
        :meth:`load_pure_state`. The run seeds are in it too (read, never written), so that a
        compiled cycle takes them as an input rather than baking them in."""
        return {"buf": self._buf, "t": self._t, "alive": self._alive, "rng": self.rng.counter,
                "seeds": self.rng.seeds.clone()}

    def load_pure_state(self, es: dict[str, Tensor]) -> None:
        """Adopt a state from :meth:`pure_state` / :meth:`pure_step`."""
        self._set_buf(es["buf"])
        self._t, self._alive = es["t"], es["alive"]
        self.rng.counter, self.rng._keys = es["rng"], None

    def pure_step(self, es: dict[str, Tensor], action: Tensor) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """:meth:`fast_step` as a pure function of the state ``es``: the new state and the
        step's entries (observation, reward, done flags)."""
        alive0 = es["alive"]
        buf, alive, reward = self._pure_transition(es["buf"], alive0, action)
        t = es["t"] + alive0
        return ({"buf": buf, "t": t, "alive": alive, "rng": es["rng"], "seeds": es["seeds"]},
                self._out_dict(buf, t, alive, reward))

    def pure_reset(self, es: dict[str, Tensor], mask: Tensor) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """:meth:`fast_reset` as a pure function of the state ``es`` (same draws)."""
        mask = mask.reshape(self._elem_shape)
        rng = CounterRNG(es["seeds"], self.rng.salt, es["rng"])
        buf = torch.where(mask, self._initial_state(mask, rng), es["buf"])
        t, alive = es["t"].masked_fill(mask, 0), es["alive"] | mask
        return ({"buf": buf, "t": t, "alive": alive, "rng": rng.counter, "seeds": es["seeds"]},
                self._out_dict(buf, t, alive, None))

    @property
    def has_pure_step(self) -> bool:
        """Whether this env implements :meth:`_pure_transition` (can run in the masked engine)."""
        return type(self)._pure_transition is not BatchedEnv._pure_transition

    def _pure_transition(self, buf: Tensor, alive0: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One step of every element, pure: ``(new buf, alive, reward)``; an env that
        implements it can run in the masked engine."""
        raise NotImplementedError(f"{type(self).__name__} has no pure step (the masked engine needs one)")

    # ------------------------------------------------------------------ state access
    @property
    def state(self) -> Tensor:
        """The current state ``[*batch, obs_dim]`` (a view; do not modify in place)."""
        return self._buf.squeeze(-1).movedim(0, -1)

    def set_state(self, state: Tensor, t: Tensor | int | None = None) -> None:  # type: ignore[override]
        """Overwrites the state of every element and marks them alive (tests, analysis).

        Parameters
        ----------
        state:
            ``[*batch, obs_dim]``, broadcastable.
        t:
            optional step counters ``[*batch]`` (broadcastable; default: unchanged).
        """
        dev = self._tensor_device
        st = torch.as_tensor(state, dtype=self.dtype, device=dev).expand(*self.batch_size, self.obs_dim)
        self._set_buf(st.movedim(-1, 0).unsqueeze(-1).contiguous())
        if t is not None:
            t = torch.as_tensor(t, dtype=torch.int64, device=dev).expand(self.batch_size)
            self._t = t.reshape(self._elem_shape).clone()
        self._alive = torch.ones_like(self._alive)

    @property
    def steps(self) -> Tensor:
        """Per-element step counters ``[*batch]`` since the last reset."""
        return self._t.squeeze(-1)

    @property
    def terminated(self) -> Tensor:
        """Per-element absorbing flags ``[*batch]``."""
        return ~self._alive.squeeze(-1)
