"""What Ant-Navigation and Humanoid-Navigation share: a goal in the plane for the MuJoCo torso,
optionally appended to the observation."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


class GoalNavigationMixin:
    """Mix in before a gymnasium MuJoCo env whose ``qpos[:2]`` is the torso's x-y.

    The subclass sets ``self.goal`` (``[2]``) and ``self.goal_in_observation`` before building
    the MuJoCo env, then calls :meth:`_add_goal_to_observation_space`.
    """

    goal: np.ndarray
    goal_in_observation: bool

    def _add_goal_to_observation_space(self) -> None:
        obs_size = self.observation_space.shape[0] + 2 * self.goal_in_observation
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_size,), dtype=np.float64)
        self.observation_structure = {
            **self.observation_structure,
            "goal": 2 * self.goal_in_observation,
        }

    @property
    def xy(self) -> np.ndarray:
        """Torso position in the plane (``qpos[:2]``, the free joint of the torso)."""
        return self.data.qpos[:2].copy()

    def distance(self) -> float:
        """Euclidean distance of the torso to the goal."""
        return float(np.linalg.norm(self.xy - self.goal))

    def _get_obs(self) -> np.ndarray:
        obs = super()._get_obs()
        if self.goal_in_observation:
            obs = np.concatenate((obs, self.goal))
        return obs

    def _get_reset_info(self) -> dict[str, Any]:
        return {**super()._get_reset_info(), "distance": self.distance()}
