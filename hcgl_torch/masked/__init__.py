"""The masked engine: the control cycle as one sync-free, compiled function (see
:mod:`hcgl_torch.masked.engine`)."""

from hcgl_torch.masked.engine import MaskedRunner

__all__ = ["MaskedRunner"]
