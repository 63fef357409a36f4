"""Building an AOTInductor package in less wall-clock time (:mod:`hcgl_torch.engine.aot`).

Two costs that do not change the package's code:

* every traced node records its Python stack (``torch.fx.config.do_not_emit_stack_traces``
  off), in every process's export and in the compile, only for error messages; recording it
  is about a third of the export's time;
* AOTInductor compiles its C++ wrapper (``-O1``) and then its kernels (``-O3``) one after the
  other, each with one compiler process on one core, ~10 s each on ship small H.
  :func:`compile_package` compiles the wrapper in a thread meanwhile and waits for it before
  the link.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import torch


@contextlib.contextmanager
def no_stack_traces() -> Iterator[None]:
    """Trace (``torch.export``, inductor's own re-trace) without recording each node's stack."""
    import torch.fx.config as fx_config

    old = fx_config.do_not_emit_stack_traces
    fx_config.do_not_emit_stack_traces = True
    try:
        yield
    finally:
        fx_config.do_not_emit_stack_traces = old


def compile_package(program: torch.export.ExportedProgram, path: Path, inductor_configs: dict) -> None:
    """``torch._inductor.aoti_compile_and_package`` of ``program`` into ``path``, the wrapper's
    object file compiled beside the kernels' (:func:`parallel_wrapper_build`)."""
    with no_stack_traces(), parallel_wrapper_build():
        torch._inductor.aoti_compile_and_package(program, package_path=str(path),
                                                 inductor_configs=dict(inductor_configs))  # it adds keys


@contextlib.contextmanager
def parallel_wrapper_build() -> Iterator[None]:
    """While inside, a ``CppBuilder`` compiling an AOTInductor wrapper's object file
    (``<hash>.wrapper``, compile only) runs its compiler in a thread and returns at once;
    the next build that links, and the exit, wait for it and raise its error."""
    from torch._inductor import cpp_builder

    builder_class, build = cpp_builder.CppBuilder, cpp_builder.CppBuilder.build
    pending: list[tuple[threading.Thread, list[BaseException]]] = []

    def wait() -> None:
        while pending:
            thread, errors = pending.pop()
            thread.join()
            if errors:
                raise errors[0]

    def compile_in_thread(builder: cpp_builder.CppBuilder) -> None:
        errors: list[BaseException] = []

        def run() -> None:  # what CppBuilder.build does, without its (not thread-safe) timer
            try:
                folder = os.path.join(builder._output_dir, f"{builder._name}_{cpp_builder._BUILD_TEMP_DIR}")
                os.makedirs(folder, exist_ok=True)
                cpp_builder._run_compile_cmd(builder.get_command_line(), cwd=folder)
                cpp_builder._remove_dir(folder)
            except BaseException as err:  # noqa: BLE001 - re-raised by wait()
                errors.append(err)

        thread = threading.Thread(target=run, name="hcgl-aot-wrapper", daemon=True)
        thread.start()
        pending.append((thread, errors))

    def parallel_build(self: cpp_builder.CppBuilder) -> None:
        if self._compile_only and self._name.endswith(".wrapper") and not self._use_relative_path:
            compile_in_thread(self)
            return
        if self._do_link:
            wait()
        build(self)

    builder_class.build = parallel_build
    try:
        yield
        wait()
    finally:
        builder_class.build = build
        for thread, _ in pending:  # after an error elsewhere: no compiler left running on
            thread.join()
