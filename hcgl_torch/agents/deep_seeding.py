"""Per-run seeds and global-generator streams of the deep-RL adapters.

SB3 and TorchRL draw from the *global* torch / numpy generators (policy sampling, replay
sampling, network initialisation). :class:`GlobalStreams` gives every run its own saved
generator states and swaps them in around each call into run r's model, so

* run r draws the same numbers whether it is batched with other runs or alone (same seed
  => same numbers), and
* the adapters never disturb the global generators other code relies on.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from hcgl_torch.rng import RunRNG, hash32


def run_seeds(rng: RunRNG, seed: int = 0) -> list[int]:
    """One 31-bit model seed per run, a hash of the run's seed, the block's salt and ``seed``.

    The learning block re-seeds its :class:`RunRNG` from the runner seed (run r: ``seed + r``,
    salted by the block name), so the models of run r depend only on that run's seed.
    """
    extra = hash32(torch.tensor(int(seed) & 0xFFFFFFFF, dtype=torch.int64) + 0x2545F491)
    key = hash32((rng.seeds * 0x61C88647) ^ hash32(torch.tensor(rng.salt, dtype=torch.int64)) ^ extra)
    return [int(k) & 0x7FFFFFFF for k in key.tolist()]


class GlobalStreams:
    """Per-run states of the global generators (torch CPU, numpy, python ``random``, and
    the CUDA device of the models if any), swapped in by :meth:`use`."""

    def __init__(self, seeds: Sequence[int], device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.torch: list[Tensor] = [torch.Generator().manual_seed(int(s)).get_state() for s in seeds]
        self.numpy: list[tuple] = [np.random.RandomState(int(s) % 2**32).get_state() for s in seeds]
        self.python: list[tuple] = [random.Random(int(s)).getstate() for s in seeds]
        self.cuda: list[Tensor | None] = [None] * len(seeds)
        if self.device.type == "cuda":
            for r, s in enumerate(seeds):
                with torch.random.fork_rng(devices=[self.device]):
                    torch.cuda.manual_seed(int(s))
                    self.cuda[r] = torch.cuda.get_rng_state(self.device)

    @contextlib.contextmanager
    def use(self, r: int, numpy: bool = True, python: bool = False) -> Iterator[None]:
        """Run ``r``'s generators are the global ones inside the block; the previous global
        states come back afterwards. ``numpy=False`` / ``python=False`` leave those generators
        alone (swapping numpy's MT19937 state costs ~0.3 ms; pass False where the code inside
        draws no numpy numbers)."""
        saved_torch = torch.get_rng_state()
        saved_np = np.random.get_state() if numpy else None
        saved_py = random.getstate() if python else None
        saved_cuda = torch.cuda.get_rng_state(self.device) if self.cuda[r] is not None else None
        torch.set_rng_state(self.torch[r])
        if numpy:
            np.random.set_state(self.numpy[r])
        if python:
            random.setstate(self.python[r])
        if saved_cuda is not None:
            torch.cuda.set_rng_state(self.cuda[r], self.device)
        try:
            yield
        finally:
            self.torch[r] = torch.get_rng_state()
            torch.set_rng_state(saved_torch)
            if numpy:
                self.numpy[r] = np.random.get_state()
                np.random.set_state(saved_np)
            if python:
                self.python[r] = random.getstate()
                random.setstate(saved_py)
            if saved_cuda is not None:
                self.cuda[r] = torch.cuda.get_rng_state(self.device)
                torch.cuda.set_rng_state(saved_cuda, self.device)

    @contextlib.contextmanager
    def construct(self, r: int) -> Iterator[None]:
        """Like :meth:`use`, and also protects every CUDA generator (model constructors may call
        ``torch.manual_seed``, which seeds all devices)."""
        devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=devices), self.use(r, numpy=True, python=True):
            yield

    def state_dict(self) -> dict:
        return {
            "torch": [t.clone() for t in self.torch],
            "numpy": [_np_state_to_dict(s) for s in self.numpy],
            "python": list(self.python),
            "cuda": [None if c is None else c.clone() for c in self.cuda],
        }

    def load_state_dict(self, state: dict) -> None:
        self.torch = [t.clone() for t in state["torch"]]
        self.numpy = [_np_state_from_dict(s) for s in state["numpy"]]
        self.python = [tuple(s) if not isinstance(s, tuple) else s for s in state["python"]]
        if self.device.type == "cuda":
            self.cuda = [None if c is None else c.clone() for c in state["cuda"]]


def _np_state_to_dict(s: tuple) -> dict:
    return {
        "name": s[0],
        "key": torch.from_numpy(np.asarray(s[1], dtype=np.int64)),
        "pos": int(s[2]),
        "has_gauss": int(s[3]),
        "cached": float(s[4]),
    }


def _np_state_from_dict(d: dict) -> tuple:
    return (d["name"], d["key"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached"])
