"""Transition likelihoods: the scalable observation model of the paper (Sec. III-A, III-B)."""

from .base import TransitionLikelihood
from .gp import GPConfig, GPTransitionLikelihood, fit_hyperparameters, make_gpytorch_model
from .mlp import MLPConfig, MLPTransitionLikelihood, fit_mlp
from .signal import TransitionSignal

__all__ = [
    "GPConfig",
    "GPTransitionLikelihood",
    "MLPConfig",
    "MLPTransitionLikelihood",
    "TransitionLikelihood",
    "TransitionSignal",
    "fit_hyperparameters",
    "fit_mlp",
    "make_gpytorch_model",
]
