"""The Runner's compiled path: the control cycle as one sync-free, masked function (see
:mod:`hcgl_torch.masked.engine`). Use it as ``Runner(env, graph, compile="aot")``."""

from hcgl_torch.masked.engine import MaskedEngine

__all__ = ["MaskedEngine", "MaskedRunner"]


def __getattr__(name: str):  # noqa: ANN202
    # MaskedRunner(...) is Runner(..., compile="aot"): kept while the tests move over
    if name == "MaskedRunner":
        from hcgl_torch.masked.runner_alias import MaskedRunner

        return MaskedRunner
    raise AttributeError(name)
