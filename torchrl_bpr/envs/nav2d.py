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

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._checks import number, vector

__all__ = ["Nav2dEnv"]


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
        self._position = np.zeros(2, dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # The start is fixed at the origin, as in the paper: nothing here is random.
        self._position = np.zeros(2, dtype=np.float32)
        return self._position.copy(), {"distance": float(np.linalg.norm(self.goal))}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(2), -1.0, 1.0)
        # float32 arithmetic, so that an observed transition satisfies s' == s + a exactly.
        self._position = (self._position + action).astype(np.float32)
        distance = float(np.linalg.norm(self._position.astype(np.float64) - self.goal))
        ctrl_cost = self.ctrl_cost_weight * float(np.sum(np.square(action, dtype=np.float64)))
        reward = -distance - ctrl_cost
        terminated = distance <= self.goal_tolerance
        info = {"distance": distance, "reward_ctrl": -ctrl_cost, "is_success": np.bool_(terminated)}
        return self._position.copy(), reward, terminated, False, info
