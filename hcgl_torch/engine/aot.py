"""The masked cycle compiled ahead of time: ``torch.export`` + AOTInductor.

``torch.compile`` (dynamo) runs the compiled cycle behind two layers of Python: the guard
checks on the ~85 state tensors and the engine's Python attributes, and inductor's generated
Python wrapper, which allocates the ~250 buffers and calls the kernels one by one. Both are
per-call costs of the same size as the kernels at ship small H's batch (``docs/engine.md``).
AOTInductor compiles the same graph into a shared library whose C++ wrapper does that work;
the call is one C++ entry point on the flat list of state tensors.

What that costs: the cycle is traced once per *variant* (:meth:`AOTCycle.__call__`'s ``key``)
and every Python-level fact it reads that is not in the key is baked in, as in any
ahead-of-time compiled model. The engine's key holds the facts an engine call can change
(the learning flag, the per-element learning mask, the frozen runs, the state's shapes and
dtypes); other attributes of the blocks, agents or env changed after a runner's first call
are not seen (make a new runner).

State tensors the cycle leaves as they are, or writes into in place (``Tensor.index_put_``:
GPOMDP's per-step tables, ``[R, horizon, d]``, far too large to copy every cycle), are not
outputs of the package: it reads them, writes the in-place ones through their pointers, and
the caller keeps its tensors. With :attr:`AOTCycle.write_in_place` (the default) so is every
other entry whose new value has its input's shape and dtype: the package computes it into
the input's buffer (``Tensor.copy_`` at the end of the traced cycle). That saves the ~50
output tensors a cycle would allocate, hand to Python and rebind. The caller's tensors are
cloned once per binding (:meth:`AOTCycle._bind`), so no tensor outside ``S`` (an agent's
parameter, the env's state) is written and no two entries share a buffer.

Packages are kept in memory per key and on disk (``cache_dir``) under a hash of the exported
program, so a later process that exports the same graph loads it instead of compiling it
(``HCGL_AOT_CACHE`` overrides the folder).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
import warnings
from collections.abc import Callable, Hashable
from pathlib import Path

import torch
from torch import Tensor
from torch.utils._pytree import tree_flatten, tree_flatten_with_path, tree_unflatten

from hcgl_torch.engine.aot_build import compile_package, no_stack_traces

#: ``force_pointwise_cat``: AOTInductor returned the outputs that a concatenation's inputs
#: were computed into (views of the concatenated buffer) with the strides of a contiguous
#: tensor: wrong numbers, e.g. PGPE's ``mu`` and ``sigma`` feeding ``cat([mu, sigma])``. A
#: pointwise cat computes its inputs into buffers of their own.
#: Scalar kernels (``"cpp.simdlen": 0``) are faster per cycle (the cycle's loops run over
#: per-run dims shorter than a vector), but 100-run ship small H recipes with them ended with
#: more unconverged runs, for a reason not found: not the default (``docs/engine.md``,
#: "Kernels").
#: ``cpp.enable_loop_tail_vec`` off: a vectorised loop's remainder runs the scalar kernel instead
#: of a third, masked-vector variant of it: less code to compile, and a faster cycle at these
#: short dims (``benchmarks/masked_aot.py --against tail-vec --cold``).
INDUCTOR_CONFIGS = {"force_pointwise_cat": True, "cpp.enable_loop_tail_vec": False}
#: the scalar variant, for benchmarks (``benchmarks/masked_aot.py --against scalar``)
SCALAR_CONFIGS = {**INDUCTOR_CONFIGS, "cpp.simdlen": 0}


def default_cache_dir() -> Path:
    """``$HCGL_AOT_CACHE``, or ``~/.cache/hcgl_torch/aot``."""
    return Path(os.environ.get("HCGL_AOT_CACHE", Path.home() / ".cache" / "hcgl_torch" / "aot"))


class AOTCycle:
    """A function ``fn(S) -> flags`` that rebinds tensors in the nested dict ``S`` (or writes
    into them in place), compiled with AOTInductor per variant key.

    :param fn: the cycle; it must be traceable by ``torch.export`` (non-strict) and keep the
        structure of ``S``.
    :param reraise: exception types raised by ``fn`` itself (the toolkit's errors), which
        propagate; any other failure to export or compile warns once and falls back to
        ``fallback`` for the rest of the process.
    :param fallback: what runs when ahead-of-time compiling fails (e.g. ``torch.compile`` of
        ``fn``, or ``fn`` itself).
    :param inductor_configs: inductor options of the packages (``None``: :data:`INDUCTOR_CONFIGS`).
    """

    def __init__(self, fn: Callable[[dict], Tensor], reraise: tuple[type[BaseException], ...] = (),
                 fallback: Callable | None = None, inductor_configs: dict | None = None) -> None:
        self.fn, self.reraise = fn, reraise
        self.inductor_configs = dict(INDUCTOR_CONFIGS if inductor_configs is None else inductor_configs)
        self.fallback = fallback if fallback is not None else fn
        self.cache_dir = default_cache_dir()  # where compiled packages are kept
        # package, its input strides, the leaves it returns and those it computes into their inputs
        self._loaded: dict[Hashable, tuple[Callable, tuple, tuple[int, ...], tuple[int, ...]]] = {}
        # (S, key, nested dicts, leaf slots, output slots with strides, package, outputs to restride)
        self._bound: tuple | None = None
        self.failed = False
        #: packages compiled / loaded from disk in this process (for benchmarks and tests)
        self.compiled, self.loaded_from_disk = 0, 0
        #: outputs copied into the strides the package expects of its next inputs
        self.restrided = 0
        #: the keys of the state entries the bound package does not return (unchanged, or
        #: written in place), for tests and benchmarks
        self.kept: list[object] = []

    #: compute the cycle's new state entries into their inputs' buffers (module docstring)
    write_in_place: bool = True

    def __call__(self, S: dict, key: Hashable) -> Tensor:
        """One cycle on ``S`` (rebinding its tensors); ``key``: the caller's variant facts.
        The leaf slots and the package are looked up again only when ``S``, one of its
        nested dicts (the host may replace one between cycles) or ``key`` changed."""
        if self.failed:
            return self.fallback(S)
        bound = self._bound
        if (bound is None or bound[0] is not S or bound[1] != key
                or any(parent[k] is not child for parent, k, child in bound[2])):
            bound = self._bind(S, key)
            if bound is None:
                return self.fallback(S)
        _, _, _, slots, out_slots, run, fix = bound
        outs = run([d[k] for d, k in slots])  # the C++ entry point; it empties its list
        if fix is None:  # the first call of this binding: which outputs come in other strides
            fix = [i for i, (v, (_, _, want)) in enumerate(zip(outs[1:], out_slots)) if v.stride() != want]
            self._bound = (*bound[:6], fix)
        for i in fix:
            outs[i + 1] = self._with_strides(outs[i + 1], out_slots[i][2])
        for (d, k, _), v in zip(out_slots, outs[1:]):
            d[k] = v
        return outs[0]

    def _with_strides(self, x: Tensor, strides: tuple[int, ...]) -> Tensor:
        """``x``, or a copy with ``strides``: the package reads its inputs with the strides it
        was built for."""
        if x.stride() == strides:
            return x
        self.restrided += 1
        return torch.empty_strided(x.shape, strides, dtype=x.dtype).copy_(x)

    def _bind(self, S: dict, key: Hashable) -> tuple | None:
        for d, k, v in tensor_leaves(S):  # the package takes and returns dense tensors (see _build)
            if not v.is_contiguous():
                d[k] = v.contiguous()
        leaves, spec = tree_flatten(S)
        full_key = (key, self.write_in_place, str(spec), tuple((x.shape, x.dtype) for x in leaves))
        entry = self._loaded.get(full_key)
        if entry is None:
            try:
                run, returned, written = self._build(leaves, spec)
            except self.reraise:
                raise
            except Exception as err:  # no compiler, an op AOTInductor cannot lower, ...
                warnings.warn(f"AOTInductor compile of the masked cycle failed ({type(err).__name__}: "
                              f"{str(err)[:300]}); using the fallback", RuntimeWarning, stacklevel=3)
                self.failed = True
                return None
            bad = self._verify(run, leaves, spec, returned)
            if bad:
                warnings.warn(f"the AOTInductor-compiled masked cycle disagrees with the eager one on its first "
                              f"cycle ({bad}); using the fallback", RuntimeWarning, stacklevel=3)
                self.failed = True
                return None
            entry = self._loaded[full_key] = (run, tuple(x.stride() for x in leaves), returned, written)
        run, strides, returned, written = entry
        found = tensor_leaves(S)
        if len(found) != len(leaves) or any(v is not x for (_, _, v), x in zip(found, leaves)):
            raise RuntimeError("AOTCycle: the state's leaves are not in tree_flatten order")
        slots = [(d, k) for d, k, _ in found]
        for (d, k), want in zip(slots, strides):  # e.g. buffers the host re-made on a phase move
            d[k] = self._with_strides(d[k], want)
        for i in written:  # S's own buffers: distinct, and no one else's tensor is written
            d, k = slots[i]
            d[k] = d[k].clone()
        # an output's strides are fixed by the package: checked on the binding's first call
        out_slots = [(*slots[i], strides[i]) for i in returned]
        out = set(returned)
        self.kept = [k for i, (_, k) in enumerate(slots) if i not in out]
        self._bound = (S, key, _nested(S), slots, out_slots, run, None)
        return self._bound

    def _verify(self, run: Callable, leaves: list[Tensor], spec, returned: tuple[int, ...]) -> str:  # noqa: ANN001
        """Play one cycle from ``leaves`` both with the package and eagerly (on copies) and
        name the state entries that differ beyond float rounding ("" if none): a check
        against miscompiles, once per package and process."""
        ref = tree_unflatten([x.clone() for x in leaves], spec)
        flags = self.fn(ref)
        inputs = [x.clone() for x in leaves]
        outs = run(list(inputs))
        got_all = list(inputs)  # the leaves it does not return are its inputs, written in place
        for i, v in zip(returned, outs[1:]):
            got_all[i] = v
        expected, _ = tree_flatten(ref)
        paths = [".".join(str(getattr(k, "key", k)) for k in path) for path, _ in tree_flatten_with_path(ref)[0]]
        bad = [] if torch.equal(outs[0], flags) else ["flags"]
        bad += [path for path, got, want in zip(paths, got_all, expected) if not agrees(got, want)]
        return ", ".join(bad[:5])

    def _build(self, leaves: list[Tensor], spec) -> tuple[Callable, tuple[int, ...], tuple[int, ...]]:  # noqa: ANN001
        """The package's entry point, the indices of the leaves it returns and of those it
        computes into their inputs (:attr:`write_in_place`)."""
        fn, returned, written, in_place = self.fn, [], [], self.write_in_place

        class Cycle(torch.nn.Module):
            def forward(self, *flat: Tensor) -> tuple[Tensor, ...]:
                state = tree_unflatten(list(flat), spec)
                flags = fn(state)
                out, out_spec = tree_flatten(state)
                if out_spec != spec:
                    raise RuntimeError("the masked cycle changed the structure of its state")
                # a leaf still bound to its input tensor is unchanged or written in place
                changed = [i for i, (x, y) in enumerate(zip(out, flat)) if x is not y]
                written[:] = [i for i in changed if in_place and out[i].shape == flat[i].shape
                              and out[i].dtype == flat[i].dtype]
                for i in written:
                    flat[i].copy_(out[i])
                returned[:] = [i for i in changed if i not in written]
                # AOTInductor returned an output that is a permuted view of another buffer (a
                # block's copy of the env state's observation) with a dense tensor's strides:
                # wrong numbers. Dense outputs have buffers of their own.
                return (flags, *(out[i].contiguous() for i in returned))

        # clones keep the caller's tensors out of the trace (the in-place writes included)
        with no_stack_traces():
            program = torch.export.export(Cycle(), tuple(x.clone() for x in leaves), strict=False)
        path = self.cache_dir / f"cycle-{_program_hash(program, self.inductor_configs)}.pt2"
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        with _exclusive(path.with_suffix(".lock")):  # the other shards wait, then load it
            if not path.exists():
                tmp = path.with_suffix(f".{os.getpid()}.tmp.pt2")
                compile_package(program, tmp, self.inductor_configs)
                os.replace(tmp, path)  # atomic: a process without the lock never loads a partial file
                self.compiled += 1
            else:
                self.loaded_from_disk += 1
        # the package's C++ entry point on a flat list, without the pytree (de)serialisation
        # of AOTICompiledModel.__call__ on every call
        return _load(path), tuple(returned), tuple(written)


def agrees(got: Tensor, want: Tensor, chunk: int = 1 << 22) -> bool:
    """Same shape and dtype, and equal (integers, bools) or ``allclose`` to float rounding
    (``rtol=1e-4, atol=1e-5``, NaN equal to NaN), compared ``chunk`` elements at a time
    along the first dimension: ``allclose`` on a whole tensor allocates several temporaries
    of its size, ~2 GiB for flat GPOMDP's 0.4 GB per-step table at 50 runs (the process's
    peak memory, in :meth:`AOTCycle._verify`)."""
    if got.shape != want.shape or got.dtype != want.dtype:
        return False
    if got.dim() == 0 or got.numel() == 0:
        return _agree_whole(got, want)
    rows = max(1, chunk // max(1, got[0].numel()))
    return all(_agree_whole(g, w) for g, w in zip(got.split(rows), want.split(rows)))


def _agree_whole(got: Tensor, want: Tensor) -> bool:
    if got.is_floating_point():
        return torch.allclose(got, want, rtol=1e-4, atol=1e-5, equal_nan=True)
    return torch.equal(got, want)


@contextlib.contextmanager
def _exclusive(lock: Path):  # noqa: ANN202
    """Hold an exclusive ``flock`` on ``lock`` (created if missing) while inside; a no-op where
    ``fcntl`` is missing. Two processes compiling the same program at once (the recipes'
    ``--workers`` shards) share inductor's build folders: one of them once read an empty
    metadata file there (``json parse error``) and fell back to ``torch.compile``."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(lock, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _load(path: Path) -> Callable:
    """The C++ entry point of the package at ``path``. The loader extracts the package's
    shared library into a new ``$TMPDIR/aotinductor_*`` folder (~4 MB) and never deletes
    it; here that folder is made in a temporary one, deleted once the library is loaded."""
    pkg_log = logging.getLogger("torch.export.pt2_archive._package")
    level, tmp_env = pkg_log.level, os.environ.get("TMPDIR")
    pkg_log.setLevel(logging.ERROR)  # it warns when a package's ISA is not this CPU's (scalar)
    try:
        with tempfile.TemporaryDirectory(prefix="hcgl_aot_") as folder:
            os.environ["TMPDIR"] = folder
            return torch._inductor.aoti_load_package(str(path)).loader.boxed_run
    finally:
        pkg_log.setLevel(level)
        if tmp_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = tmp_env


def _program_hash(program: torch.export.ExportedProgram, inductor_configs: dict) -> str:
    """A hash of everything that defines the compiled package: the graph's code, its
    signature, the input shapes / dtypes / strides, the lifted constants' values, the torch
    version, the CPU instruction set inductor compiles for and the thread count (inductor
    writes it into the kernels' OpenMP loops: a 1-thread package runs on one thread)."""
    h = hashlib.sha256()
    h.update(f"{torch.__version__} threads={torch.get_num_threads()}".encode())
    h.update(repr(sorted(inductor_configs.items())).encode())
    h.update(str(torch.backends.cpu.get_cpu_capability()).encode())
    code = program.graph_module.print_readable(print_output=False)  # its comments name trace counters
    h.update("\n".join(line for line in code.splitlines() if not line.lstrip().startswith("#")).encode())
    h.update(str(program.graph_signature).encode())
    for node in program.graph.nodes:
        if node.op == "placeholder" and "val" in node.meta:
            v = node.meta["val"]
            if isinstance(v, Tensor):
                h.update(f"{node.name}{tuple(v.shape)}{v.dtype}{v.stride()}".encode())
    for name, value in sorted({**program.constants, **program.state_dict}.items()):
        h.update(name.encode())
        if isinstance(value, Tensor):
            h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:32]


def _nested(d: dict) -> list[tuple[dict, object, dict]]:
    """``(parent, key, child)`` of every dict nested in ``d``."""
    out: list[tuple[dict, object, dict]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.append((d, k, v))
            out.extend(_nested(v))
    return out


def tensor_leaves(d: dict) -> list[tuple[dict, object, Tensor]]:
    """``(container, key, tensor)`` of every tensor in a nested dict, in ``tree_flatten`` order."""
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(tensor_leaves(v))
        elif isinstance(v, Tensor):
            out.append((d, k, v))
    return out
