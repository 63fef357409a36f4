"""The AOT package's first-cycle check (:meth:`AOTCycle._verify`) and its comparison
(:func:`agrees`), on hand-made packages: no compiler needed."""

from __future__ import annotations

import torch
from torch.utils._pytree import tree_flatten

from hcgl_torch.engine.aot import AOTCycle, agrees


def test_agrees_compares_every_chunk() -> None:
    a = torch.randn(7, 5, 3)
    assert agrees(a, a.clone(), chunk=4)  # 4 elements: one row of 15 per chunk
    b = a.clone()
    b[-1, -1, -1] += 1e-2  # only in the last chunk
    assert not agrees(a, b, chunk=4)
    assert not agrees(a, b)
    b[-1, -1, -1] = a[-1, -1, -1] * (1 + 1e-6)  # rounding
    assert agrees(a, b, chunk=4)
    nan = a.clone()
    nan[3, 0, 0] = float("nan")
    assert agrees(nan, nan.clone(), chunk=4)
    assert not agrees(a, nan, chunk=4)
    assert not agrees(a, a[:, :, :2].clone())  # shape
    assert not agrees(a, a.double())  # dtype
    i = torch.arange(12).reshape(4, 3)
    assert agrees(i, i.clone(), chunk=1)
    j = i.clone()
    j[3, 2] = 0
    assert not agrees(i, j, chunk=1)
    assert agrees(torch.tensor(2.0), torch.tensor(2.0)) and not agrees(torch.tensor(True), torch.tensor(False))
    assert agrees(torch.empty(0, 3), torch.empty(0, 3))


def test_verify_names_the_entries_a_package_gets_wrong() -> None:
    def cycle(S: dict) -> torch.Tensor:
        S["x"] = S["x"] * 2
        S["inner"]["n"] = S["inner"]["n"] + 1
        return S["x"].sum() > 0

    S = {"inner": {"n": torch.arange(3)}, "x": torch.ones(4, 2), "kept": torch.zeros(2)}
    leaves, spec = tree_flatten(S)  # inner.n, x, kept: insertion order
    returned = (0, 1)  # the package returns n and x; "kept" is its input, unchanged
    aot = AOTCycle(cycle)

    def package(wrong_x: float = 0.0, wrong_n: int = 0, write_kept: bool = False):  # noqa: ANN202
        def run(flat: list[torch.Tensor]) -> list[torch.Tensor]:
            n, x, kept = flat
            if write_kept:
                kept.add_(1)  # an in-place write the eager cycle does not make
            return [(x * 2).sum() > 0, n + 1 + wrong_n, x * 2 + wrong_x]
        return run

    assert aot._verify(package(), leaves, spec, returned) == ""
    assert aot._verify(package(wrong_x=1e-7), leaves, spec, returned) == ""  # rounding
    assert aot._verify(package(wrong_x=1e-2), leaves, spec, returned) == "x"
    assert aot._verify(package(wrong_n=1), leaves, spec, returned) == "inner.n"
    assert aot._verify(package(write_kept=True), leaves, spec, returned) == "kept"
    assert torch.equal(S["x"], torch.ones(4, 2)) and torch.equal(S["kept"], torch.zeros(2))  # played on copies
