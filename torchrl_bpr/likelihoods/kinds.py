"""The likelihood kinds by name: what a library's ``likelihood`` field names."""

from __future__ import annotations

from .base import TransitionLikelihood
from .gp import GPTransitionLikelihood
from .mlp import MLPTransitionLikelihood

#: The likelihood kinds by name (a library's ``likelihood``).
LIKELIHOODS: dict[str, type[TransitionLikelihood]] = {
    "gp": GPTransitionLikelihood,
    "mlp": MLPTransitionLikelihood,
}

__all__ = ["LIKELIHOODS"]
