"""Agents for learning blocks, batched over runs, by role.

Algorithms: :class:`GPOMDP`, :class:`REINFORCE`, :class:`ENAC`, :class:`PGPE`, :class:`REPS`,
:class:`RWR`, :class:`QLambda`, and the deep-RL adapters :class:`SB3Agent` and
:class:`TorchRLAgent`. What they are built from: policies, parameter distributions, features
and step rules. Base classes for writing an agent (``docs/writing_an_agent.md``):
:class:`Agent` (the protocol, :mod:`hcgl_torch.agents.base`), :class:`BlackBoxAgent`,
:class:`EpisodicPolicyGradient` and :class:`DeepAgent`. Helpers (the REPS solver, buffers,
estimators) stay importable from their modules, e.g. ``hcgl_torch.agents.reps.solve_eta``.
"""

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.black_box import BlackBoxAgent
from hcgl_torch.agents.distributions import GaussianDiagonalDistribution
from hcgl_torch.agents.enac import ENAC
from hcgl_torch.agents.features import FeatureMap, Features, Identity, PolynomialBasis, Tiles
from hcgl_torch.agents.gpomdp import GPOMDP
from hcgl_torch.agents.pgpe import PGPE
from hcgl_torch.agents.policies import (
    DeterministicControlPolicy,
    DeterministicPolicy,
    DiagonalGaussianPolicy,
    EpsilonGreedy,
    FunctionPolicy,
    LinearPolicy,
    ParametricPolicy,
)
from hcgl_torch.agents.q_lambda import QLambda
from hcgl_torch.agents.reinforce import REINFORCE, EpisodicPolicyGradient
from hcgl_torch.agents.reps import REPS
from hcgl_torch.agents.rwr import RWR
from hcgl_torch.agents.steps import AdaptiveStep, LearningRate, StepRule

# The deep adapters import SB3/TorchRL (about a second): loaded on first use.
_LAZY = {
    "SB3Agent": "hcgl_torch.agents.sb3",
    "TorchRLAgent": "hcgl_torch.agents.torchrl_agents",
    "DeepAgent": "hcgl_torch.agents.deep_common",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hcgl_torch.agents' has no attribute {name!r}")


__all__ = [
    # algorithms
    "GPOMDP", "REINFORCE", "ENAC", "PGPE", "REPS", "RWR", "QLambda", "SB3Agent", "TorchRLAgent",
    # policies
    "DeterministicControlPolicy", "DeterministicPolicy", "DiagonalGaussianPolicy", "EpsilonGreedy",
    "FunctionPolicy", "LinearPolicy", "ParametricPolicy",
    # parameter distributions
    "GaussianDiagonalDistribution",
    # features
    "FeatureMap", "Features", "Identity", "PolynomialBasis", "Tiles",
    # step rules
    "AdaptiveStep", "LearningRate", "StepRule",
    # base classes for writing an agent
    "Agent", "BlackBoxAgent", "EpisodicPolicyGradient", "DeepAgent",
]
