"""Block library: function, dynamical-system, reward accumulator, selector and learning blocks."""

from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.blocks.dynamical import PID, Integrator, RewardAccumulator, SampleHold
from hcgl_torch.blocks.function import FunctionBlock
from hcgl_torch.blocks.learning import LearningBlock
from hcgl_torch.blocks.selector import Selector

__all__ = ["Block", "Cycle", "GraphError", "FunctionBlock", "SampleHold", "Integrator", "PID",
           "RewardAccumulator", "Selector", "LearningBlock"]
