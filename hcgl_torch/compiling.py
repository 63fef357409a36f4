"""``torch.compile`` with an eager fallback, shared by the env steps and the graph pass."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch


def maybe_compile(fn: Callable, enabled: bool, reraise: tuple[type[BaseException], ...] = ()) -> Callable:
    """``fn`` itself, or ``torch.compile(fn)`` (static shapes, one graph) with an eager fallback.

    Compilation happens on the first call (seconds), and again for each new variant of the
    arguments' Python-level values. If it fails, e.g. on a machine without a C++ compiler
    or because ``fn`` cannot be traced as one graph, a warning is issued and every later
    call runs ``fn`` eagerly. With ``fullgraph=True`` a failure comes while tracing, before
    anything ran, so the eager retry does not repeat side effects. Exceptions of the types
    in ``reraise`` (the toolkit's own errors raised by ``fn``) propagate unchanged. The
    compiled kernels agree with eager to float rounding (not bit for bit), so compare runs
    only within one mode.
    """
    if not enabled:
        return fn
    compiled = torch.compile(fn, dynamic=False, fullgraph=True)
    impl = [compiled]

    def call(*args: object) -> object:
        try:
            return impl[0](*args)
        except reraise:
            raise
        except Exception as err:
            if impl[0] is fn:
                raise
            name = getattr(fn, "__qualname__", getattr(fn, "__name__", repr(fn)))
            warnings.warn(f"torch.compile of {name} failed ({type(err).__name__}: {err}); running eagerly",
                          RuntimeWarning, stacklevel=2)
            impl[0] = fn
            return fn(*args)

    call.__name__ = f"compiled_{getattr(fn, '__name__', 'fn')}"
    return call
