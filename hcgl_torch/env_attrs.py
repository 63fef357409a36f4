"""Reading an environment's optional attributes without TorchRL's attribute forwarding.

TorchRL's batched envs (``SerialEnv``, ``ParallelEnv``) forward an unknown attribute to their
workers through ``__getattr__``, which, for an attribute none of them has, ends in a
``RecursionError`` instead of an ``AttributeError``; ``getattr(env, "gamma", 1.0)`` then never
returns its default. :func:`env_attribute` looks the attribute up statically, on the env and
then on the env it wraps (``TransformedEnv.base_env``), and never calls ``__getattr__``.
:func:`env_dtype` reads the env's float dtype the same way.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch

_MISSING = object()


def env_attribute(env: Any, name: str, default: Any = None) -> Any:
    """``env.name`` where the env (or the env it transforms) defines it, else ``default``."""
    seen: set[int] = set()
    while env is not None and id(env) not in seen:
        seen.add(id(env))
        value = _static(env, name)
        if value is not _MISSING:
            return value
        env = _static(env, "base_env")
        env = None if env is _MISSING else env
    return default


def env_dtype(env: Any) -> torch.dtype | None:
    """The env's floating dtype: its ``dtype`` attribute (the batched HCGL envs), else that of
    its first floating observation entry; ``None`` without an env or a floating observation."""
    if env is None:
        return None
    dtype = env_attribute(env, "dtype")
    if isinstance(dtype, torch.dtype) and dtype.is_floating_point:
        return dtype
    for spec in env.observation_spec.values(True, True):
        if spec.dtype is not None and spec.dtype.is_floating_point:
            return spec.dtype
    return None


def _static(obj: Any, name: str) -> Any:
    """``obj.name`` from its instance dict, class or (an ``nn.Module``'s) submodules and tensors,
    a property evaluated, else ``_MISSING``."""
    try:
        raw = inspect.getattr_static(obj, name)
    except AttributeError:
        # an nn.Module keeps its submodules (TransformedEnv's base_env) and tensors apart
        store = getattr(obj, "__dict__", {})
        for part in ("_modules", "_buffers", "_parameters"):
            if name in (store.get(part) or {}):
                return store[part][name]
        return _MISSING
    if isinstance(raw, (property, staticmethod, classmethod)) or hasattr(raw, "__get__"):
        try:
            return object.__getattribute__(obj, name)
        except (AttributeError, RecursionError):
            return _MISSING
    return raw
