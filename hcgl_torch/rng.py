"""Counter-based random streams, one per run, vectorised over the run dimension.

Why not ``torch.Generator``: R runs batched in one process must draw exactly the numbers
that R separate processes (one run each, same seeds) would draw. One generator per run
would need a Python loop over runs at every draw; a shared generator mixes the runs.
Instead every number is a hash of ``(seed of the run, counter of the run, salt, index)``.

Counter rule (what keeps batched == separate): a draw takes a per-run ``active`` mask
(default: every run). Run r's counter advances by one iff ``active[r]``. Code that draws
only when ``mask.any()`` is therefore consistent, provided the mask it passes is the
per-run reduction of that same condition (see :meth:`RunRNG.active_from`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_MASK32 = 0xFFFFFFFF
KEY_BLOCK = 64  # counter values whose keys RunRNG hashes at once


# Both multipliers are below 2**31, so a 32-bit value times one fits in int64 (no overflow).
_C1 = 0x7FEB352D
_C2 = 0x5BD1E995


def hash32(x: Tensor) -> Tensor:
    """An xor-shift-multiply integer hash (lowbias32 structure) on int64 tensors holding
    32-bit values."""
    return _mix(x & _MASK32)


def index_hash(n: int) -> Tensor:
    """``hash32`` of the flat indices ``0 .. n - 1`` of a run's draw (int64 ``[n]``): what
    every draw xors with the run's key before mixing."""
    return hash32(torch.arange(n, dtype=torch.int64) + 0x632BE5AB)


def _mix(x: Tensor) -> Tensor:
    """:func:`hash32` of values already below 2**32, in place on ``x`` (a fresh tensor)."""
    x.bitwise_xor_(x >> 16).mul_(_C1).bitwise_and_(_MASK32)
    x.bitwise_xor_(x >> 15).mul_(_C2).bitwise_and_(_MASK32)
    return x.bitwise_xor_(x >> 16)


def _unit(bits: Tensor) -> Tensor:
    """32-bit integers (int64) as float64 uniforms in (0, 1)."""
    return (bits.to(torch.float64) + 0.5) / 4294967296.0


def _box_muller(u: Tensor) -> Tensor:
    """Standard normals from uniform pairs ``u [k, 2, ...]`` (float64)."""
    return torch.sqrt(-2.0 * torch.log(u[:, 0])) * torch.cos(2.0 * math.pi * u[:, 1])


def seeds_for_runs(seed: int, runs: int) -> Tensor:
    """The per-run seeds used by a process started with ``seed`` and ``runs`` runs:
    run r gets ``seed + r``, so run r of a batched process equals a one-run process
    started with ``seed + r``."""
    return torch.arange(runs, dtype=torch.int64) + int(seed)


class RunRNG:
    """Independent random streams for R runs.

    Parameters
    ----------
    seeds:
        int64 tensor ``[R]``, one seed per run.
    salt:
        any int; distinguishes components (env, each agent) sharing the run seeds.
    """

    def __init__(self, seeds: Tensor, salt: int = 0) -> None:
        self.seeds = torch.as_tensor(seeds, dtype=torch.int64).reshape(-1) & _MASK32
        self.salt = int(salt) & _MASK32
        self.counter = torch.zeros_like(self.seeds)
        self._idx_cache: dict[int, Tensor] = {}
        self._keys: Tensor | None = None  # [R, KEY_BLOCK] keys of counters base .. base + KEY_BLOCK - 1
        self._keys_base = self.counter
        self._draws_since_keys = 0

    @property
    def runs(self) -> int:
        return self.seeds.numel()

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Tensor | int]:
        return {"seeds": self.seeds.clone(), "salt": self.salt, "counter": self.counter.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.seeds = state["seeds"].clone()
        self.salt = int(state["salt"])
        self.counter = state["counter"].clone()
        self._idx_cache = {}
        self._keys = None

    @staticmethod
    def active_from(mask: Tensor, runs: int) -> Tensor:
        """Per-run ``any`` of a mask whose leading dim is the run dim (or has no run dim)."""
        if mask.dim() == 0:
            return mask.expand(runs)
        return mask.reshape(runs, -1).any(-1) if mask.shape[0] == runs else mask.any().expand(runs)

    # ------------------------------------------------------------------ draws
    def bits(self, shape: tuple[int, ...], active: Tensor | None = None) -> Tensor:
        """Uniform 32-bit integers (int64) of ``shape``; ``shape[0]`` must be R."""
        shape = tuple(shape)
        if shape[0] != self.runs:
            raise ValueError(f"RunRNG: leading dim {shape[0]} of {shape} is not the run count {self.runs}")
        per_run = math.prod(shape[1:])
        idx_hash = self._idx_cache.get(per_run)
        if idx_hash is None:
            idx_hash = self._idx_cache.setdefault(per_run, index_hash(per_run).to(self.seeds.device)[None, :])
        out = _mix(self._key()[:, None] ^ idx_hash)
        self._advance(active)
        return out.reshape(shape)

    def _advance(self, active: Tensor | None) -> None:
        """One draw's counter step: every run's, or the ``active`` runs'."""
        if active is None:
            self.counter = self.counter + 1
        else:
            self.counter = self.counter + active.to(torch.int64).reshape(-1)

    def _key(self) -> Tensor:
        """Each run's key for its current counter: ``hash32(seed * c ^ hash32(counter + salt * c'))``.

        The keys of the next ``KEY_BLOCK`` counter values are hashed in one go and looked
        up (a draw advances a counter by at most one, so ``KEY_BLOCK`` draws stay inside the
        block): two ops per draw instead of two hashes on ``[R]``. Same numbers."""
        if self._keys is None or self._draws_since_keys >= KEY_BLOCK:
            counters = self.counter[:, None] + torch.arange(KEY_BLOCK, dtype=torch.int64, device=self.seeds.device)
            self._keys = hash32((self.seeds[:, None] * 0x61C88647) ^ hash32(counters + self.salt * 0x27D4EB2F))
            self._keys_base = self.counter
            self._draws_since_keys = 0
        self._draws_since_keys += 1
        return self._keys.gather(1, (self.counter - self._keys_base)[:, None]).squeeze(1)

    def uniform(
        self, shape: tuple[int, ...], active: Tensor | None = None, dtype: torch.dtype = torch.float32
    ) -> Tensor:
        """Uniform in (0, 1) of ``shape``."""
        return _unit(self.bits(shape, active)).to(dtype)

    def normal(
        self, shape: tuple[int, ...], active: Tensor | None = None, dtype: torch.dtype = torch.float32
    ) -> Tensor:
        """Standard normal of ``shape`` (Box-Muller on two uniform draws of one counter step)."""
        shape = tuple(shape)
        u = self.uniform((shape[0], 2, *shape[1:]), active, dtype=torch.float64)
        return _box_muller(u).to(dtype)

    def normal_at(self, shape: tuple[int, int, int], rows: Tensor, cols: Tensor, active: Tensor | None = None,
                  dtype: torch.dtype = torch.float32, key: Tensor | None = None,
                  index_hashes: Tensor | None = None) -> Tensor:
        """The rows ``[rows[k], cols[k], :]`` (``[k, shape[2]]``) of ``normal(shape, active)``,
        computed without the others; the counters advance as that draw's would.

        In compiled code, pass what does not depend on ``rows``: ``key``, this draw's
        ``_key()`` ``[R]``, and ``index_hashes``, :meth:`row_index_hashes` of ``shape`` made
        outside the traced code (a constant). Otherwise inductor inlines both hashes into
        every number of the draw (4 hashes per number instead of 1: 5x slower)."""
        runs, n, d = shape
        if runs != self.runs:
            raise ValueError(f"RunRNG: leading dim {runs} of {tuple(shape)} is not the run count {self.runs}")
        key = self._key() if key is None else key
        table = self.row_index_hashes(shape) if index_hashes is None else index_hashes
        b = _mix(key[rows].reshape(-1, 1, 1) ^ table[cols.to(torch.int64)])  # [k, 2, d]: the two uniforms
        self._advance(active)
        return _box_muller(_unit(b)).to(dtype)

    @staticmethod
    def row_index_hashes(shape: tuple[int, int, int]) -> Tensor:
        """:func:`index_hash` of a ``normal(shape)`` draw's two uniforms, by element:
        int64 ``[n, 2, d]`` for ``shape = (R, n, d)``."""
        _, n, d = shape
        return index_hash(2 * n * d).reshape(2, n, d).transpose(0, 1).contiguous()

    def integers(self, high: int | Tensor, shape: tuple[int, ...], active: Tensor | None = None) -> Tensor:
        """Integers uniform in [0, high) of ``shape`` (``high`` may broadcast)."""
        u = self.uniform(shape, active, dtype=torch.float64)
        if not isinstance(high, Tensor):  # no tensor made of it: traced, it would be a constant in a branch graph
            return torch.floor(u * high).clamp(max=high - 1).to(torch.int64)
        high_t = high.to(torch.float64)
        return torch.minimum(torch.floor(u * high_t), high_t - 1).to(torch.int64)


class CounterRNG(RunRNG):
    """:class:`RunRNG`'s draws with the counters held by the caller (the masked engine keeps
    them in its state): no host-side key cache, so a draw traces into a compiled graph. The
    numbers are those of a :class:`RunRNG` with the same seeds, salt and counters.

    Parameters
    ----------
    seeds:
        int64 ``[R]`` (already masked to 32 bits, as ``RunRNG.seeds``).
    salt:
        the stream's salt.
    counter:
        int64 ``[R]``; each draw rebinds :attr:`counter` (advanced where ``active``).
    """

    def __init__(self, seeds: Tensor, salt: int, counter: Tensor) -> None:  # noqa: D107
        self._held = {"counter": counter}
        self.seeds, self.salt = seeds, int(salt) & _MASK32
        self._idx_cache = {}

    # held in a dict: dynamo (torch 2.13) drops an attribute store on an object made inside
    # the traced code once a torch.cond came before it in the frame; a dict store it keeps
    @property
    def counter(self) -> Tensor:  # noqa: D102
        return self._held["counter"]

    @counter.setter
    def counter(self, value: Tensor) -> None:
        self._held["counter"] = value

    def _key(self) -> Tensor:
        return hash32((self.seeds * 0x61C88647) ^ hash32(self.counter + self.salt * 0x27D4EB2F))
