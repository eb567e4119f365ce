"""Test builders: libraries and tasks whose right answers are known, for tests, smoke runs and
the tutorials.

- :func:`toy_library`: a hand-made nav2d library (policies steering to each source goal).
- :class:`LinearGaussianEnv` / :func:`linear_gaussian_transitions`: tasks with known
  linear-Gaussian dynamics, on which the belief must settle on the generating task.
"""

from __future__ import annotations

from .synthetic import LinearGaussianEnv, linear_gaussian_transitions
from .toy import goal_policy, goal_policy_config, toy_library

__all__ = [
    "LinearGaussianEnv",
    "goal_policy",
    "goal_policy_config",
    "linear_gaussian_transitions",
    "toy_library",
]
