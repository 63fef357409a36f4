"""The Runner's masked path: the control cycle as one sync-free function, compiled with
``Runner(env, graph, compile="aot" | "dynamo")`` (``docs/engine.md``)."""

from hcgl_torch.engine.masked_path import MaskedEngine

__all__ = ["MaskedEngine"]
