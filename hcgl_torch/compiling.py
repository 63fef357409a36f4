"""``torch.compile`` with an eager fallback, shared by the env steps and the graph pass; and
the allocator setting the masked engine's compiled cycles need."""

from __future__ import annotations

import ctypes
import sys
import warnings
from collections.abc import Callable

import torch

#: glibc ``mallopt`` parameters (``malloc.h``) and the values :func:`keep_freed_memory` sets
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest on 64-bit
TRIM_THRESHOLD = 256 << 20
_kept = False


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` serve blocks up to 32 MiB from its heap and keep up to 256 MiB
    of freed memory there (once per process; ``False`` where there is no glibc).

    A compiled masked cycle allocates its temporaries (and, unless it writes its state in
    place, its new state tensors) anew each cycle. Without this, blocks above malloc's mmap
    threshold (128 KiB until it adapts) are mapped and unmapped every cycle and their pages
    faulted in again: up to half the time of a flat ship-small cycle (``benchmarks/masked_flat.py
    --default-malloc``). Setting the thresholds explicitly also turns off glibc's
    own adaptation of them. The cost: freed memory up to the trim threshold stays with the
    process."""
    global _kept
    if _kept:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        _kept = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(M_TRIM_THRESHOLD,
                                                                                            TRIM_THRESHOLD))
    except (OSError, AttributeError):  # musl, or no libc.so.6
        return False
    return _kept


def maybe_compile(fn: Callable, enabled: bool, reraise: tuple[type[BaseException], ...] = (),
                  fullgraph: bool = True) -> Callable:
    """``fn`` itself, or ``torch.compile(fn)`` (static shapes, one graph) with an eager fallback.

    Compilation happens on the first call (seconds), and again for each new variant of the
    arguments' Python-level values. If it fails, e.g. on a machine without a C++ compiler
    or because ``fn`` cannot be traced as one graph, a warning is issued and every later
    call runs ``fn`` eagerly. With ``fullgraph=True`` a failure comes while tracing, before
    anything ran, so the eager retry does not repeat side effects. Exceptions of the types
    in ``reraise`` (the toolkit's own errors raised by ``fn``) propagate unchanged. The
    compiled kernels agree with eager to float rounding (not bit for bit), so compare runs
    only within one mode. ``fullgraph=False``: graph breaks allowed (code that must run on the
    host, :func:`torch.compiler.disable`, splits the graph into compiled segments); a failure
    may then come after some of ``fn`` ran.
    """
    if not enabled:
        return fn
    compiled = torch.compile(fn, dynamic=False, fullgraph=fullgraph)
    impl = [compiled]

    def call(*args: object, **kwargs: object) -> object:
        try:
            return impl[0](*args, **kwargs)
        except reraise:
            raise
        except Exception as err:
            if impl[0] is fn:
                raise
            name = getattr(fn, "__qualname__", getattr(fn, "__name__", repr(fn)))
            warnings.warn(f"torch.compile of {name} failed ({type(err).__name__}: {err}); running eagerly",
                          RuntimeWarning, stacklevel=2)
            impl[0] = fn
            return fn(*args, **kwargs)

    call.__name__ = f"compiled_{getattr(fn, '__name__', 'fn')}"
    return call
