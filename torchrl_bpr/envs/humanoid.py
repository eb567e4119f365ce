"""Humanoid-Navigation: the MuJoCo Humanoid walks to within a goal radius.

The paper's fifth domain (Section V-B-2), a variation of Humanoid-v3; here built on gymnasium's
``Humanoid-v5``. A task is a goal position and a goal radius (the paper's "specified range").

Examples:
    >>> import numpy as np
    >>> from torchrl_bpr.envs import HumanoidNavEnv
    >>> env = HumanoidNavEnv(goal=(0.6, 0.6), radius=0.4)
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape, obs[-2:].tolist(), env.action_space.high[0]
    ((352,), [0.6, 0.6], np.float32(0.4))
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils import EzPickle

from ._checks import interval, number, vector
from ._extras import missing_extra
from ._goal import GoalNavigationMixin

try:
    from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
except (ImportError, DependencyNotInstalled) as _err:  # no mujoco (or imageio)
    raise missing_extra("Humanoid-Navigation", "mujoco", _err) from _err

__all__ = ["HumanoidNavEnv"]


class HumanoidNavEnv(GoalNavigationMixin, HumanoidEnv):
    """Humanoid that must bring its torso within ``radius`` of ``goal`` without falling.

    Observation (352, float64; :func:`torchrl_bpr.envs.make` casts it to float32): Humanoid-v5's
    348 with the torso x-y kept (``qpos`` 24, ``qvel`` 23, ``cinert`` 130, ``cvel`` 78,
    ``qfrc_actuator`` 17, ``cfrc_ext`` 78), then ``goal`` (2). The paper's 378 are Humanoid-v3's
    376 (which also held the world body's always-zero rows of cinert, cvel and cfrc_ext) plus
    the goal. ``goal_in_observation=False`` drops the goal (350).

    Action: ``Box(-0.4, 0.4, (17,))`` (the ctrlrange of ``humanoid.xml``), clipped in ``step``.

    Reward: ``healthy_reward * [z in healthy_z_range] - ||xy - goal|| + goal_bonus * [reached]
    - ctrl_cost_weight * ||a||^2 - min(contact_cost_weight * ||cfrc_ext||^2, 10)``: the alive
    bonus, distance, goal bonus, control and impact (contact) costs of the paper, with
    Humanoid's own weights (alive 5, control 0.1, contact 5e-7 capped at 10) and a goal bonus of
    1000: large enough that reaching the goal is worth more than standing still (the alive bonus
    is worth at most 5 / (1 - 0.99) = 500 discounted). Terminated when the torso x-y is within
    ``radius`` of the goal or the humanoid falls (torso z outside ``(1.0, 2.0)``). The 1000-step limit is the ``TimeLimit`` of the registered
    id ``"torchrl_bpr/HumanoidNav-v0"``.

    Args:
        goal: goal position ``(x, y)`` of the torso, a task parameter.
        radius: goal radius, a task parameter.

    Keyword Args:
        goal_bonus: reward added at the step that reaches the goal.
        healthy_reward: alive bonus per step while the torso z is in ``healthy_z_range``.
        ctrl_cost_weight: weight of the squared action norm.
        contact_cost_weight: weight of the squared external contact forces.
        healthy_z_range: torso heights outside which the humanoid has fallen.
        terminate_when_unhealthy: whether a fall terminates the episode.
        goal_in_observation: append the goal to the observation.
        reset_noise_scale: as Humanoid-v5.
        render_mode: as gymnasium's MuJoCo envs.

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_bpr.envs  # registers the ids
        >>> env = gym.make("torchrl_bpr/HumanoidNav-v0", goal=(-0.45, -0.45), radius=0.25)
        >>> env.spec.max_episode_steps
        1000
    """

    def __init__(
        self,
        goal: tuple[float, float] = (0.6, 0.6),
        radius: float = 0.4,
        *,
        goal_bonus: float = 1000.0,
        healthy_reward: float = 5.0,
        ctrl_cost_weight: float = 0.1,
        contact_cost_weight: float = 5e-7,
        healthy_z_range: tuple[float, float] = (1.0, 2.0),
        terminate_when_unhealthy: bool = True,
        goal_in_observation: bool = True,
        reset_noise_scale: float = 1e-2,
        render_mode: str | None = None,
    ) -> None:
        self.goal = vector("goal", goal, 2)
        self.radius = number("radius", radius, positive=True)
        self.goal_bonus = number("goal_bonus", goal_bonus)
        healthy_reward = number("healthy_reward", healthy_reward)
        ctrl_cost_weight = number("ctrl_cost_weight", ctrl_cost_weight, non_negative=True)
        contact_cost_weight = number("contact_cost_weight", contact_cost_weight, non_negative=True)
        healthy_z_range = interval("healthy_z_range", healthy_z_range)
        reset_noise_scale = number("reset_noise_scale", reset_noise_scale, non_negative=True)
        self.goal_in_observation = bool(goal_in_observation)
        HumanoidEnv.__init__(
            self,
            ctrl_cost_weight=ctrl_cost_weight,
            contact_cost_weight=contact_cost_weight,
            healthy_reward=healthy_reward,
            terminate_when_unhealthy=terminate_when_unhealthy,
            healthy_z_range=healthy_z_range,
            reset_noise_scale=reset_noise_scale,
            exclude_current_positions_from_observation=False,
            render_mode=render_mode,
        )
        EzPickle.__init__(
            self,
            goal,
            radius,
            goal_bonus=goal_bonus,
            healthy_reward=healthy_reward,
            ctrl_cost_weight=ctrl_cost_weight,
            contact_cost_weight=contact_cost_weight,
            healthy_z_range=healthy_z_range,
            terminate_when_unhealthy=terminate_when_unhealthy,
            goal_in_observation=goal_in_observation,
            reset_noise_scale=reset_noise_scale,
            render_mode=render_mode,
        )
        self._add_goal_to_observation_space()

    def reached(self, xy: np.ndarray | None = None) -> bool:
        """Whether ``xy`` (default: the torso) is within ``radius`` of the goal."""
        xy = self.xy if xy is None else np.asarray(xy, dtype=np.float64)
        return bool(np.linalg.norm(xy - self.goal) <= self.radius)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(action, self.action_space.low, self.action_space.high)
        self.do_simulation(action, self.frame_skip)
        distance = self.distance()
        reached = distance <= self.radius
        healthy = bool(self.is_healthy)
        alive = float(self.healthy_reward)  # gymnasium: 0 once unhealthy
        ctrl_cost = float(self.control_cost(action))
        contact_cost = float(self.contact_cost)
        bonus = self.goal_bonus if reached else 0.0
        reward = alive - distance + bonus - ctrl_cost - contact_cost
        terminated = reached or (not healthy and self._terminate_when_unhealthy)
        info = {
            "x_position": self.data.qpos[0],
            "y_position": self.data.qpos[1],
            "distance": distance,
            "is_success": np.bool_(reached),
            "is_healthy": healthy,
            "reward_survive": alive,
            "reward_distance": -distance,
            "reward_goal": bonus,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
        }
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, terminated, False, info
