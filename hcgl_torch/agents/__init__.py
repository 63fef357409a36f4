"""Classical RL agents batched over runs (see :mod:`hcgl_torch.agents.base` for the protocol)."""

from hcgl_torch.agents.base import TRANSITION_KEYS, Agent
from hcgl_torch.agents.black_box import BlackBoxAgent
from hcgl_torch.agents.distributions import (
    GaussianDiagonalDistribution,
    gaussian_grad_log_prob,
    weighted_mle,
)
from hcgl_torch.agents.features import FeatureMap, Features, Identity, PolynomialBasis, Tiles, as_features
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
from hcgl_torch.agents.reps import REPS, reps_dual, reps_dual_grad, solve_eta
from hcgl_torch.agents.rwr import RWR
from hcgl_torch.agents.steps import AdaptiveStep, LearningRate, StepRule

# Deep agents import SB3/TorchRL (about a second): loaded on first use.
_LAZY = {
    "SB3Agent": "hcgl_torch.agents.sb3",
    "SemiMarkovReplayBuffer": "hcgl_torch.agents.sb3_buffers",
    "semi_markov_gae": "hcgl_torch.agents.sb3_buffers",
    "TorchRLAgent": "hcgl_torch.agents.torchrl_agents",
    "DeepAgent": "hcgl_torch.agents.deep_common",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hcgl_torch.agents' has no attribute {name!r}")


__all__ = [
    "SB3Agent",
    "TorchRLAgent",
    "DeepAgent",
    "SemiMarkovReplayBuffer",
    "semi_markov_gae",
    "TRANSITION_KEYS",
    "Agent",
    "BlackBoxAgent",
    "GaussianDiagonalDistribution",
    "gaussian_grad_log_prob",
    "weighted_mle",
    "FeatureMap",
    "Features",
    "Identity",
    "PolynomialBasis",
    "Tiles",
    "as_features",
    "GPOMDP",
    "PGPE",
    "DeterministicControlPolicy",
    "DeterministicPolicy",
    "DiagonalGaussianPolicy",
    "EpsilonGreedy",
    "FunctionPolicy",
    "LinearPolicy",
    "ParametricPolicy",
    "QLambda",
    "REPS",
    "reps_dual",
    "reps_dual_grad",
    "solve_eta",
    "RWR",
    "AdaptiveStep",
    "LearningRate",
    "StepRule",
]
