"""Stateless function blocks."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping

from tensordict import TensorDictBase
from torch import Tensor, nn

from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.keys import Frame, NestedKey, key_str


class FunctionBlock(Block):
    """A stateless block ``outputs = fn(*inputs)``.

    ========== =====================================================================
    keys       meaning
    ========== =====================================================================
    in_keys    read in the current cycle, passed positionally to ``fn`` (a nested
               key whose value is a sub-tensordict passes that tensordict)
    out_keys   one per returned value; a returned ``dict`` becomes a sub-tensordict
    alarm_keys optional: evaluate only where an alarm fired on the previous cycle (or
               at episode start/end), hold the last output elsewhere
    ========== =====================================================================

    Parameters
    ----------
    fn:
        a callable or ``nn.Module`` (registered, so its parameters are the block's).
    name:
        defaults to ``fn.__name__``.
    """

    sync_free = True  # as long as fn itself does not sync (else compiling falls back to eager)

    def __init__(
        self,
        fn: Callable[..., Tensor | tuple | Mapping],
        in_keys: list[NestedKey] | NestedKey,
        out_keys: list[NestedKey] | NestedKey,
        name: str | None = None,
        alarm_keys: list[NestedKey] | NestedKey | None = None,
    ) -> None:
        name = name or getattr(fn, "__name__", None) or type(fn).__name__
        if name == "<lambda>":
            name = "fn_" + "_".join(key_str(k).replace(".", "_") for k in ([out_keys] if isinstance(
                out_keys, str) else out_keys))
        super().__init__(name, in_keys, out_keys, alarm_keys)
        _check_arity(self.name, fn, self.inputs)
        if isinstance(fn, nn.Module):
            self.fn = fn
        else:
            self._fn = fn

    def _call(self, *args):
        fn = self.fn if "fn" in self._modules else self._fn
        return fn(*args)

    def compute(self, frame: Frame, state: dict | None, cycle: Cycle) -> None:
        result = self._call(*(frame.read(k) for k in self.inputs))
        if not isinstance(result, tuple):
            result = (result,)
        if len(result) != len(self.outputs):
            raise GraphError(
                f"block '{self.name}' returned {len(result)} value(s) for {len(self.outputs)} out_keys "
                f"{[key_str(k) for k in self.outputs]}"
            )
        for key, value in zip(self.outputs, result):
            if isinstance(value, TensorDictBase):
                value = value.to_dict()
            leaves = list(value.values()) if isinstance(value, Mapping) else [value]
            for leaf in leaves:
                if not isinstance(leaf, Tensor):
                    raise GraphError(f"block '{self.name}' returned a {type(leaf).__name__} for '{key_str(key)}'")
                if leaf.shape[: len(frame.batch_size)] != frame.batch_size:
                    raise GraphError(
                        f"block '{self.name}' wrote '{key_str(key)}' with shape {tuple(leaf.shape)}, which does "
                        f"not start with the batch shape {tuple(frame.batch_size)}"
                    )
            frame.write(key, dict(value) if isinstance(value, Mapping) else value)

    def describe(self) -> str:
        return "function"


def _check_arity(name: str, fn: Callable, inputs: list) -> None:
    """A ``GraphError`` naming the block where ``fn`` cannot take one positional argument per
    in_key (a function without a Python signature, e.g. ``torch.cos``, is not checked)."""
    try:  # a module's own signature is forward's (its __call__ takes anything)
        signature = inspect.signature(fn.forward if isinstance(fn, nn.Module) else fn)
    except (TypeError, ValueError):
        return
    try:
        signature.bind(*inputs)
    except TypeError as e:
        keys = [key_str(k) for k in inputs]
        label = getattr(fn, "__name__", type(fn).__name__)
        raise GraphError(f"block '{name}' passes its {len(keys)} in_keys {keys} to {label}{signature} "
                         f"as positional arguments, which it does not accept ({e})") from None
