"""Key conventions of the control graph and small tensor/tensordict helpers."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Union

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

NestedKey = Union[str, tuple[str, ...]]  # noqa: UP007

#: Root of all per-element graph state inside the cycle tensordict.
STATE = "hcgl"
#: Per-cycle flags written by the runner (bool ``[*batch]``):
#: ``first`` = element starts an env episode (reset semantics), ``last`` = the env episode
#: ended at this cycle, ``live`` = element takes part in this pass (frozen where False).
FIRST = (STATE, "first")
LAST = (STATE, "last")
LIVE = (STATE, "live")
LEARNING = (STATE, "learning")  # runner callbacks: elements whose run is learning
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


def flat_cat(values: Sequence[Tensor], batch_shape: torch.Size) -> Tensor:
    """Concatenate values ``[*batch]`` or ``[*batch, ...]`` into ``[*batch, n]``."""
    nb = len(batch_shape)
    parts = [v.reshape(*batch_shape, -1) if v.dim() > nb else v.unsqueeze(-1) for v in values]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)


Value = Union[Tensor, dict]  # noqa: UP007


def where_value(mask: Tensor, new: Value, old: Value) -> Value:
    """:func:`where` on a tensor or on a (nested) dict of tensors."""
    if isinstance(new, Tensor):
        return where(mask, new, old)
    return {k: where_value(mask, v, old[k]) for k, v in new.items()}


class Frame(dict):
    """The data of one graph pass: a flat ``dict`` from key tuples to tensors.

    Plain dict look-ups keep the per-cycle overhead low (a ``TensorDict`` get costs
    microseconds). A block output that is a dict (a sub-tree such as ``err`` with
    ``heading`` and ``distance``) is stored under its own key *and* under each leaf key.
    """

    def __init__(self, batch_size: torch.Size, device: torch.device | None = None) -> None:
        super().__init__()
        self.batch_size = torch.Size(batch_size)
        self.device = device

    def read(self, key: tuple[str, ...]) -> Value:
        value = dict.get(self, key)
        if value is not None:
            return value
        n = len(key)
        sub = {k[n:]: v for k, v in self.items() if len(k) > n and k[:n] == key}
        if not sub:
            raise KeyError(key)
        return _nest(sub)

    def write(self, key: tuple[str, ...], value: Value) -> None:
        self[key] = value
        if isinstance(value, dict) or isinstance(value, TensorDictBase):
            items = value.items(True, True) if isinstance(value, TensorDictBase) else _flatten(value)
            for k, v in items:
                self[key + as_key(k)] = v

    @classmethod
    def from_tensordict(cls, td: TensorDictBase, exclude: tuple[str, ...] = (STATE, "next")) -> Frame:
        frame = cls(td.batch_size, td.device)
        for k, v in td.items(include_nested=True, leaves_only=True):
            k = as_key(k)
            if k[0] not in exclude:
                frame[k] = v
        return frame

    def to_tensordict(self) -> TensorDict:
        """A nested TensorDict of the frame's tensors (for callbacks and recording)."""
        td = TensorDict({}, batch_size=self.batch_size, device=self.device)
        for key in sorted(self, key=len):
            value = self[key]
            if not isinstance(value, dict):
                td.set(key, value)
        return td


def _flatten(d: dict, prefix: tuple[str, ...] = ()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _nest(flat: dict) -> dict:
    out: dict = {}
    for k, v in flat.items():
        node = out
        for part in k[:-1]:
            node = node.setdefault(part, {})
        node[k[-1]] = v
    return out

