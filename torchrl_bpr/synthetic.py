"""The former home of :mod:`torchrl_bpr.testing.synthetic`, kept so that old imports work."""

from __future__ import annotations

from .testing.synthetic import LinearGaussianEnv, linear_gaussian_transitions

__all__ = ["LinearGaussianEnv", "linear_gaussian_transitions"]
