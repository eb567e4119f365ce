"""Transition likelihoods: the scalable observation model of the paper (Sec. III-A, III-B)."""

from .base import TransitionLikelihood
from .gp import GPConfig, GPTransitionLikelihood, fit_hyperparameters, make_gpytorch_model
from .kinds import LIKELIHOODS
from .mlp import MLPConfig, MLPTransitionLikelihood, fit_mlp
from .selection import ModelCandidate, ModelSelection, default_candidates, select_model
from .signal import TransitionSignal

__all__ = [
    "LIKELIHOODS",
    "GPConfig",
    "GPTransitionLikelihood",
    "MLPConfig",
    "MLPTransitionLikelihood",
    "ModelCandidate",
    "ModelSelection",
    "TransitionLikelihood",
    "TransitionSignal",
    "default_candidates",
    "fit_hyperparameters",
    "fit_mlp",
    "make_gpytorch_model",
    "select_model",
]
