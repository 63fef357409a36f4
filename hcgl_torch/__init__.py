"""hcgl_torch: hierarchical control graphs of RL agents on PyTorch, TorchRL and tensordict.

What a user composes and runs, by role: blocks (:class:`FunctionBlock`, the dynamical systems
:class:`SampleHold`, :class:`Integrator` and :class:`PID`, :class:`RewardAccumulator`,
:class:`Selector`, :class:`LearningBlock`, and :class:`Block` to write one's own), the
:class:`ControlGraph` that wires them, the :class:`Runner` that runs it (event driven, or
compiled with ``compile="aot"``) and the recipe harness (:class:`Experiment`). Agents are in
:mod:`hcgl_torch.agents`; helpers stay importable from their modules (``hcgl_torch.rng``,
``hcgl_torch.blocks.base.Cycle``, ...).
"""

from hcgl_torch.blocks import (
    PID,
    Block,
    FunctionBlock,
    GraphError,
    Integrator,
    LearningBlock,
    RewardAccumulator,
    SampleHold,
    Selector,
)
from hcgl_torch.experiment import Experiment, ExperimentConfig
from hcgl_torch.graph import ControlGraph
from hcgl_torch.runner import EpisodeStats, Runner

__version__ = "0.1.0"

__all__ = [
    # blocks
    "Block", "FunctionBlock", "Integrator", "LearningBlock", "PID", "RewardAccumulator", "SampleHold", "Selector",
    # graph
    "ControlGraph", "GraphError",
    # engines
    "EpisodeStats", "Runner",
    # experiments
    "Experiment", "ExperimentConfig",
]
