"""traced_cond: ``torch.cond`` traced by ``torch.export`` without dynamo, and the package
build of :mod:`hcgl_torch.engine.aot_build`."""

import pytest
import torch
from torch._dynamo.utils import counters

from hcgl_torch.engine.agents import run_if  # traced_cond under torch.export, a host branch eagerly
from hcgl_torch.engine.aot_build import compile_package

#: a constant the branches close over (as an agent's table would be)
TABLE = torch.tensor([1.0, 2.0, 3.0, 4.0])


class Nested(torch.nn.Module):
    """Two levels of conds on a dict of operands holding one tensor twice; the branches close
    over a constant, an intermediate of the outer trace, and make a constant of their own."""

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        scaled = x * 3

        def inner_then(st: dict, k: torch.Tensor) -> dict:
            return {"z": st["x"] * 2 + k + TABLE + scaled}

        def inner_else(st: dict, k: torch.Tensor) -> dict:
            return {"z": st["again"] - torch.tensor([0.5, 0.5, 0.5, 0.5])}

        def outer_then(st: dict, k: torch.Tensor) -> dict:
            return run_if(st["y"].sum() > 1, inner_then, inner_else, (st, k))

        def outer_else(st: dict, k: torch.Tensor) -> dict:
            return {"z": st["x"].clone()}

        out = run_if(x.sum() > 0, outer_then, outer_else, ({"x": x, "y": y, "again": x}, y))
        return out["z"] + 1


#: inputs that take each of the three paths: outer else, inner then, inner else
CASES = [(-torch.ones(4), torch.zeros(4)), (torch.ones(4), torch.ones(4)), (torch.ones(4), -torch.ones(4))]


def _export() -> torch.export.ExportedProgram:
    return torch.export.export(Nested(), CASES[0], strict=False)


def test_the_exported_branches_compute_what_the_eager_ones_do_without_dynamo():
    frames = counters["frames"]["total"]
    program = _export()
    assert counters["frames"]["total"] == frames  # dynamo compiled no frame (torch.cond would)
    for gm in program.graph_module.modules():  # the constants became operands of the conds
        if isinstance(gm, torch.fx.GraphModule) and gm is not program.graph_module:
            attrs = [n.target for n in gm.graph.nodes if n.op == "get_attr"]
            assert not any(isinstance(getattr(gm, a), torch.Tensor) for a in attrs)
    conds = [n for n in program.graph.nodes if n.target is torch.ops.higher_order.cond]
    assert len(conds) == 1
    run = program.module()
    for x, y in CASES:
        assert torch.equal(run(x, y), Nested()(x, y))


def test_branches_of_different_structures_are_refused():
    class Mismatch(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return run_if(x.sum() > 0, lambda x: (x + 1,), lambda x: (x, x * 2), (x,))[0]

    with pytest.raises(RuntimeError, match="traced_cond: the branches return different structures"):
        torch.export.export(Mismatch(), (torch.ones(2),), strict=False)


def test_the_compiled_package_computes_the_eager_numbers(tmp_path):
    from torch._inductor import cpp_builder

    build = cpp_builder.CppBuilder.build
    compile_package(_export(), tmp_path / "nested.pt2", {})
    assert cpp_builder.CppBuilder.build is build  # the parallel wrapper build is undone
    package = torch._inductor.aoti_load_package(str(tmp_path / "nested.pt2"))
    for x, y in CASES:
        assert torch.equal(package(x, y), Nested()(x, y))


class Twice(torch.nn.Module):
    """A constant read in an outer branch and again in its nested cond: the outer branch's
    graph then reads it through two get_attr nodes (ship big Ghavamzadeh's cycle did)."""

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        def outer_then(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            inner = run_if(y.sum() > 0, lambda a, b: a * TABLE + b, lambda a, b: a - b, (x + TABLE, y))
            return inner * TABLE

        return run_if(x.sum() > 0, outer_then, lambda a, b: a.clone(), (x, y))


def test_a_constant_read_twice_in_a_branch_exports():
    run = torch.export.export(Twice(), CASES[1], strict=False).module()
    for x, y in CASES:
        assert torch.equal(run(x, y), Twice()(x, y))
