"""hcgl_torch: hierarchical control graphs of RL agents on PyTorch, TorchRL and tensordict."""

from hcgl_torch.blocks import (
    PID,
    Block,
    Cycle,
    FunctionBlock,
    GraphError,
    Integrator,
    LearningBlock,
    RewardAccumulator,
    SampleHold,
    Selector,
)
from hcgl_torch.graph import ControlGraph
from hcgl_torch.masked import MaskedRunner
from hcgl_torch.rng import RunRNG, seeds_for_runs
from hcgl_torch.runner import EpisodeStats, Runner

__version__ = "0.1.0"

__all__ = [
    "Block", "Cycle", "ControlGraph", "EpisodeStats", "FunctionBlock", "GraphError", "Integrator",
    "LearningBlock", "MaskedRunner", "PID", "RewardAccumulator", "Runner", "RunRNG", "SampleHold", "Selector",
    "seeds_for_runs",
]
