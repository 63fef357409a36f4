"""``torch.cond`` for ``torch.export``'s non-strict trace, without dynamo.

Outside ``torch.compile``, ``torch.cond`` runs dynamo on its branches to check them and to
lift the tensors they close over into operands; ``torch.export`` then traces the branches a
second time: most of the masked cycle's export time (``docs/engine.md``, "Branches").
:func:`traced_cond` traces each branch once, with the export's own tracer (``make_fx``), and
lifts the tensors the branches close over (the agents' constant tables, e.g.
:class:`~hcgl_torch.rng.RunRNG`'s index hashes) into operands itself: AOTInductor's
functionalisation refuses a constant inside a branch graph.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.utils._pytree import tree_flatten, tree_unflatten


def traced_cond(pred: Tensor, then: Callable, otherwise: Callable, operands: tuple) -> object:
    """``torch.cond(pred, then, otherwise, operands)`` inside a ``torch.export`` (non-strict)
    trace. ``operands`` may nest dicts / lists / tuples of tensors (one tensor may appear
    several times); both branches must return the same structure of new tensors. Outside a
    ``make_fx`` trace (e.g. under dynamo) it is ``torch.cond``."""
    from torch._higher_order_ops.cond import cond_op
    from torch._higher_order_ops.utils import reenter_make_fx
    from torch.fx.experimental import proxy_tensor

    if proxy_tensor._CURRENT_MAKE_FX_TRACER is None or torch.compiler.is_dynamo_compiling():
        return torch.cond(pred, then, otherwise, operands)

    flat, spec = tree_flatten(operands)
    unique = list({id(x): x for x in flat}.values())  # the HOP takes each tensor once (one placeholder each)
    slot = {id(x): i for i, x in enumerate(unique)}
    where = [slot[id(x)] for x in flat]
    out_specs = []

    def flat_branch(fn: Callable) -> Callable:
        def branch(*xs: Tensor) -> tuple[Tensor, ...]:
            out, out_spec = tree_flatten(fn(*tree_unflatten([xs[i] for i in where], spec)))
            out_specs.append(out_spec)
            return tuple(out)
        return branch

    graphs = [reenter_make_fx(flat_branch(fn))(*unique) for fn in (then, otherwise)]
    if out_specs[0] != out_specs[1]:
        raise RuntimeError(f"traced_cond: the branches return different structures ({out_specs[0]} and "
                           f"{out_specs[1]})")
    lifted: list[Tensor] = []
    for gm in graphs:
        for node in gm.graph.nodes:
            value = getattr(gm, node.target, None) if node.op == "get_attr" else None
            if isinstance(value, Tensor) and all(value is not t for t in lifted):
                lifted.append(value)
    if lifted:
        for gm in graphs:
            _as_inputs(gm, lifted)
    outs = cond_op(pred, graphs[0], graphs[1], (*unique, *lifted))
    return tree_unflatten(list(outs), out_specs[0])


def _as_inputs(gm: torch.fx.GraphModule, lifted: list[Tensor]) -> None:
    """Turn ``gm``'s tensor attributes (``get_attr`` of one of ``lifted``) into inputs that
    follow its own, one per entry of ``lifted`` in that order."""
    graph = gm.graph
    last = [n for n in graph.nodes if n.op == "placeholder"][-1]
    inputs = []
    for j in range(len(lifted)):
        with graph.inserting_after(last):
            last = graph.placeholder(f"lifted_{j}")
        inputs.append(last)
    done = set()  # several get_attr nodes may read one attribute: delete it after all of them
    for node in list(graph.nodes):
        if node.op != "get_attr":
            continue
        value = getattr(gm, node.target, None)
        if isinstance(value, Tensor):
            j = next(i for i, t in enumerate(lifted) if t is value)
            node.replace_all_uses_with(inputs[j])
            graph.erase_node(node)
            done.add(node.target)
    for target in done:
        delattr(gm, target)
    graph.lint()
    gm.recompile()
