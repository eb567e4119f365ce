"""CartPole with a constant extra force ``F'`` on the cart.

The paper's second domain (Section V-A-2): gymnasium's CartPole, where the agent pushes the cart
with ``F = 10`` N to the left or right and a constant disturbance ``F'`` (the task parameter)
is added to the applied force at every step. Tasks differ in the transition function.

Examples:
    >>> from torchrl_bpr.envs import CartPoleForceEnv
    >>> env = CartPoleForceEnv(force=5.0)
    >>> obs, _ = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, _ = env.step(1)
    >>> obs.shape, reward
    ((4,), 1.0)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.utils import EzPickle

from ._checks import number

__all__ = ["CartPoleForceEnv"]


class CartPoleForceEnv(CartPoleEnv, EzPickle):
    """CartPole whose applied force is ``(+10 if action == 1 else -10) + force``.

    Everything else is gymnasium's ``CartPole-v1`` (Euler integration, ``tau = 0.02``, masses,
    pole length, start state uniform in ``[-0.05, 0.05]^4``, termination when ``|theta| > 12``
    degrees or ``|x| > 2.4``), except the reward: ``1.0`` while the pole is within
    ``reward_angle`` of vertical after the step, else ``0.0`` (the paper: "+1 ... when the angle
    ... is smaller than a small threshold"). The 100-step limit is the ``TimeLimit`` of the
    registered id ``"torchrl_bpr/CartPoleForce-v0"``.

    Args:
        force: the constant extra force ``F'`` in newtons (positive pushes the cart right).

    Keyword Args:
        reward_angle: angle threshold of the reward, in radians. Default ``6`` degrees, half of
            the 12 degree fall angle: the reward then separates "balanced" from "about to
            fall", and a balancing policy still earns 1 at (nearly) every step.
        render_mode: as gymnasium's CartPole.

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_bpr.envs  # registers the ids
        >>> env = gym.make("torchrl_bpr/CartPoleForce-v0", force=-5.0)
        >>> env.unwrapped.extra_force, env.spec.max_episode_steps
        (-5.0, 100)
    """

    def __init__(
        self,
        force: float = 0.0,
        *,
        reward_angle: float = 6 * 2 * math.pi / 360,
        render_mode: str | None = None,
    ) -> None:
        extra_force = number("force", force)
        reward_angle = number("reward_angle", reward_angle, positive=True)
        CartPoleEnv.__init__(self, render_mode=render_mode)
        EzPickle.__init__(self, force, reward_angle=reward_angle, render_mode=render_mode)
        self.extra_force = extra_force
        self.reward_angle = reward_angle

    def applied_force(self, action: int) -> float:
        """The total horizontal force on the cart for ``action`` (0: left, 1: right)."""
        return (self.force_mag if action == 1 else -self.force_mag) + self.extra_force

    def step(self, action: int | np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        # An int or a numpy int 0/1 is checked here; the action space checks anything else.
        if not (type(action) in _INTEGERS and 0 <= action < 2):
            assert self.action_space.contains(action), f"{action!r} ({type(action)}) invalid"
        assert self.state is not None, "Call reset before using step method."
        # Python floats: float64 arithmetic as on numpy's float64 scalars, without their
        # per-operation cost; cos and sin stay numpy's.
        x, x_dot, theta, theta_dot = self.state.tolist()
        force = self.applied_force(int(action))

        # Same equations of motion as gymnasium's CartPoleEnv.step (Florian 2007), with the
        # total force in place of +-force_mag.
        costheta = float(np.cos(theta))
        sintheta = float(np.sin(theta))
        temp = (force + self.polemass_length * (theta_dot * theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * (costheta * costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        if self.kinematics_integrator == "euler":
            x = x + self.tau * x_dot
            x_dot = x_dot + self.tau * xacc
            theta = theta + self.tau * theta_dot
            theta_dot = theta_dot + self.tau * thetaacc
        else:  # semi-implicit euler
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)

        terminated = bool(
            x < -self.x_threshold
            or x > self.x_threshold
            or theta < -self.theta_threshold_radians
            or theta > self.theta_threshold_radians
        )
        reward = 1.0 if abs(theta) < self.reward_angle else 0.0
        if self.render_mode == "human":
            self.render()
        info: dict[str, Any] = {"applied_force": force}
        return self.state.astype(np.float32), reward, terminated, False, info


_INTEGERS = (int, np.int64, np.int32)
