"""2-D Navigation: a point moves on the plane towards a hidden goal.

The paper's first domain (Section V-A-1): the state is the 2-D position, the action a 2-D
displacement clipped to ``[-1, 1]^2``, the start is ``(0, 0)``, and tasks differ only in the goal,
hence only in the reward function.

Examples:
    >>> import numpy as np
    >>> from torchrl_bpr.envs import Nav2dEnv
    >>> env = Nav2dEnv(goal=(3.0, 0.0))
    >>> obs, _ = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, _ = env.step(np.array([1.0, 0.0], dtype=np.float32))
    >>> obs.tolist(), round(reward, 3), terminated
    ([1.0, 0.0], -2.1, False)
"""

from __future__ import annotations

import math
import struct
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._checks import number, vector

__all__ = ["Nav2dEnv"]

_FLOAT32 = struct.Struct("f")


def _to_float32(x: float) -> float:
    """``x`` rounded to the nearest float32, as a Python float."""
    return _FLOAT32.unpack(_FLOAT32.pack(x))[0]


class Nav2dEnv(gym.Env[np.ndarray, np.ndarray]):
    """Point navigation to ``goal``; the goal is not part of the observation.

    Dynamics: ``p' = p + clip(a, -1, 1)`` (float32), ``p_0 = (0, 0)``.
    Reward: ``-||p' - goal|| - ctrl_cost_weight * ||clip(a)||^2``.
    Terminated when ``||p' - goal|| <= goal_tolerance`` (0.5, the paper's value). The 100-step
    limit is the ``TimeLimit`` that the registered id ``"torchrl_bpr/Nav2d-v0"`` adds.

    Args:
        goal: goal position ``(x, y)``, the task parameter.

    Keyword Args:
        ctrl_cost_weight: weight of the squared action norm in the reward. The paper says only
            "a control cost that is positively related to the scale of actions"; 0.1 keeps it
            small next to the distance term (at most 0.2 per step against distances up to 14).
        goal_tolerance: termination radius around the goal.
        render_mode: unused, accepted for gymnasium compatibility (only ``None``).

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_bpr.envs  # registers the ids
        >>> env = gym.make("torchrl_bpr/Nav2d-v0", goal=(10.0, 10.0))
        >>> env.spec.max_episode_steps
        100
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        goal: tuple[float, float] = (10.0, 10.0),
        *,
        ctrl_cost_weight: float = 0.1,
        goal_tolerance: float = 0.5,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError("Nav2dEnv has no render modes.")
        self.render_mode = render_mode
        self.goal = vector("goal", goal, 2)
        self.ctrl_cost_weight = number("ctrl_cost_weight", ctrl_cost_weight, non_negative=True)
        self.goal_tolerance = number("goal_tolerance", goal_tolerance, non_negative=True)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = (0.0, 0.0)
        self._offset = np.empty(2)  # p' - goal, for the norm

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # The start is fixed at the origin, as in the paper: nothing here is random.
        self._position = (0.0, 0.0)
        return np.zeros(2, dtype=np.float32), {"distance": float(np.linalg.norm(self.goal))}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        # The arithmetic of the numpy expressions in the class docstring, on Python floats (the
        # env is stepped once per sub-env and step, so its cost is per-call overhead):
        # clip(a) on float32 values; p + a rounded once to float32 (the exact sum of two
        # float32s rounded to float64 and then to float32 is their float32 sum); the distance as
        # np.linalg.norm computes it (sqrt of the float64 dot product); the control cost from
        # the float64 squares of the float32 action.
        a = np.asarray(action, dtype=np.float32).reshape(2)
        a0 = min(max(float(a[0]), -1.0), 1.0)  # np.clip's result, NaN kept
        a1 = min(max(float(a[1]), -1.0), 1.0)
        p0 = _to_float32(self._position[0] + a0)
        p1 = _to_float32(self._position[1] + a1)
        self._position = (p0, p1)
        offset = self._offset
        offset[0], offset[1] = p0 - self.goal[0], p1 - self.goal[1]
        distance = math.sqrt(offset.dot(offset))
        ctrl_cost = self.ctrl_cost_weight * (a0 * a0 + a1 * a1)
        reward = -distance - ctrl_cost
        terminated = distance <= self.goal_tolerance
        info = {"distance": distance, "reward_ctrl": -ctrl_cost, "is_success": np.bool_(terminated)}
        return np.array(self._position, dtype=np.float32), reward, terminated, False, info
