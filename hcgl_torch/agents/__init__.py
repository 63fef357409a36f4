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

__all__ = [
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
