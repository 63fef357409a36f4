"""Key conventions of the control graph and small tensor/tensordict helpers."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Union

import torch
from tensordict import TensorDictBase
from torch import Tensor

NestedKey = Union[str, tuple[str, ...]]

#: Root of all per-element graph state inside the cycle tensordict.
STATE = "hcgl"
#: Per-cycle flags written by the runner (bool ``[*batch]``):
#: ``first`` = element starts an env episode (reset semantics), ``last`` = the env episode
#: ended at this cycle, ``live`` = element takes part in this pass (frozen where False).
FIRST = (STATE, "first")
LAST = (STATE, "last")
LIVE = (STATE, "live")
#: Where the graph keeps the alarm values of the previous cycle.
PREV_ALARMS = (STATE, "prev_alarms")
#: Where blocks keep their per-element state: ``(STATE, "blocks", <block name>)``.
BLOCK_STATE = (STATE, "blocks")
#: Interface keys the environment provides to blocks.
OBSERVATION = "observation"
REWARD = "reward"
ACTION = "action"
LAST_ACTION = "last_action"
DONE_KEYS = ("done", "terminated", "truncated")


def as_key(key: NestedKey) -> tuple[str, ...]:
    """Normalise a key to a tuple of strings."""
    if isinstance(key, str):
        return (key,)
    key = tuple(key)
    if not key or not all(isinstance(k, str) for k in key):
        raise TypeError(f"invalid tensordict key {key!r}")
    return key


def as_keys(keys: Iterable[NestedKey] | NestedKey | None) -> list[tuple[str, ...]]:
    """Normalise one key or a list of keys."""
    if keys is None:
        return []
    if isinstance(keys, str) or (isinstance(keys, tuple) and all(isinstance(k, str) for k in keys)):
        return [as_key(keys)]
    return [as_key(k) for k in keys]


def key_str(key: NestedKey) -> str:
    """Human-readable form of a key: ``a.b``."""
    return ".".join(as_key(key))


def key_overlaps(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """True if one key is a prefix of the other (reading ``("err", "d")`` needs ``"err"``)."""
    n = min(len(a), len(b))
    return a[:n] == b[:n]


def expand_mask(mask: Tensor, like: Tensor) -> Tensor:
    """View a batch mask ``[*batch]`` so that it broadcasts against ``like`` ``[*batch, ...]``."""
    return mask.reshape(mask.shape + (1,) * (like.dim() - mask.dim()))


def where(mask: Tensor, new: Tensor, old: Tensor) -> Tensor:
    """``torch.where`` with a batch mask broadcast over trailing dims."""
    return torch.where(expand_mask(mask, new), new, old)


def masked_assign(target: TensorDictBase, mask: Tensor, source: TensorDictBase) -> None:
    """In place: every leaf ``k`` of ``source`` sets ``target[k] = where(mask, source[k], target[k])``."""
    for key, value in source.items(include_nested=True, leaves_only=True):
        target.set(key, where(mask, value, target.get(key)))


def flat_cat(values: Sequence[Tensor], batch_shape: torch.Size) -> Tensor:
    """Concatenate values ``[*batch]`` or ``[*batch, ...]`` into ``[*batch, n]``."""
    nb = len(batch_shape)
    parts = [v.reshape(*batch_shape, -1) if v.dim() > nb else v.unsqueeze(-1) for v in values]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
