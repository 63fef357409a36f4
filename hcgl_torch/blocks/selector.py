"""The selector (multiplexer) block: an integer input picks one chain of blocks."""

from __future__ import annotations

import torch
from torch import nn

from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.keys import Frame, NestedKey, as_key, key_overlaps, key_str, where_value


class Selector(Block):
    """Runs, per batch element, only the chain of blocks chosen by an integer index.

    ========== ================================================================
    keys       meaning
    ========== ================================================================
    index_key  integer ``[*batch]`` or ``[*batch, 1]`` in ``[0, len(chains))``
    out_key    output of the selected chain's last block (its first out_key)
    ========== ================================================================

    Blocks of a chain read and write ordinary keys (their reward and alarm edges stay
    theirs). Per element, blocks of non-selected chains are not evaluated: they hold their
    state and outputs and emit alarm False. A chain's first activation since the episode
    start uses reset semantics (learning blocks start a sub-episode, store nothing).

    In the masked engine (:mod:`hcgl_torch.engine`) every chain is computed for every
    element on every cycle, with the selection as its ``live`` mask, so a chain's blocks
    keep (hold) everything where it is not selected; an index outside the range sets the
    state's ``bad_index`` flag (which the engine adds and reads) instead of raising at once.
    """

    masks_itself = True

    def __init__(
        self,
        name: str,
        index_key: NestedKey,
        chains: list[list[Block]],
        out_key: NestedKey,
        alarm_keys: list[NestedKey] | NestedKey | None = None,
    ) -> None:
        if not chains or not all(chains):
            raise GraphError(f"block '{name}': a selector needs at least one non-empty chain")
        self.index_key = as_key(index_key)
        self.chains = [list(c) for c in chains]
        inner = [b for c in self.chains for b in c]
        written = [k for b in inner for k in b.outputs]
        outside = []
        for b in inner:
            for k in b.read_keys:
                if not any(key_overlaps(k, w) for w in written) and k not in outside:
                    outside.append(k)
        super().__init__(name, [self.index_key, *outside], out_key, alarm_keys)
        self.blocks = nn.ModuleList(inner)
        self.out_key = as_key(out_key)

    @property
    def inner_blocks(self) -> list[Block]:
        return list(self.blocks)

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        p = cycle.owner  # no attribute store: a traced cond refuses one
        idx = frame.read(self.index_key)
        idx = idx.reshape(frame.batch_size).to(torch.int64)
        n = len(self.chains)
        bad = cycle.active & ((idx < 0) | (idx >= n))
        if cycle.masked:  # no host sync: the masked engine reads the flag after the cycle
            state["bad_index"] = state["bad_index"] | bad.any()
        elif bool(bad.any()):
            raise GraphError(
                f"selector '{self.name}': index key '{key_str(self.index_key)}' has value(s) "
                f"{sorted(set(idx[bad].tolist()))[:5]} outside [0, {n})"
            )
        out = None
        for c, chain in enumerate(self.chains):
            sel = cycle.active & (idx == c)
            activated = state.get(f"activated_{c}")
            if activated is None:
                activated = torch.zeros_like(sel)
            activated = activated & ~cycle.first
            chain_first = sel & (cycle.first | ~activated)
            for block in chain:
                block.run(p, chain_first, cycle.last & sel, sel, any_first=True, all_live=False)
            state[f"activated_{c}"] = activated | sel
            value = frame[chain[-1].outputs[0]]
            out = value if out is None else where_value(sel, value, out)
        held = state.get("held")
        if held is not None:
            out = where_value(cycle.active, out, held)
        state["held"] = out
        frame.write(self.out_key, out)

    def describe(self) -> str:
        return f"selector ({len(self.chains)} chains)"

