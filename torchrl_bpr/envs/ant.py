"""Ant-Navigation: the MuJoCo Ant walks to a goal, with a task-specific leg gear.

The paper's fourth domain (Section V-B-1), a variation of Ant-v3; here built on gymnasium's
``Ant-v5``. A task is a goal position and the gear of the eight leg motors (the gear scales the
torque that a unit control produces), so tasks differ in both reward and transitions.

Examples:
    >>> import numpy as np
    >>> from torchrl_bpr.envs import AntNavEnv
    >>> env = AntNavEnv(goal=(1.0, -1.0), gear=100.0)
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape, obs[-2:].tolist(), env.model.actuator_gear[0, 0]
    ((109,), [1.0, -1.0], np.float64(100.0))
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils import EzPickle

from ._checks import interval, number, vector
from ._extras import missing_extra

try:
    import gymnasium.envs.mujoco as _gym_mujoco
    from gymnasium.envs.mujoco.ant_v5 import AntEnv
except (ImportError, DependencyNotInstalled) as _err:  # no mujoco (or imageio)
    raise missing_extra("Ant-Navigation", "mujoco", _err) from _err
from ._goal import GoalNavigationMixin

__all__ = ["AntNavEnv", "ant_xml_with_gear"]

_ANT_XML = Path(_gym_mujoco.__file__).parent / "assets" / "ant.xml"


def ant_xml_with_gear(gear: float, xml_file: str | os.PathLike = _ANT_XML) -> str:
    """Returns the text of gymnasium's ``ant.xml`` with every motor's ``gear`` set to ``gear``.

    Args:
        gear: the new gear of all eight leg motors (gymnasium's default is 150).
        xml_file: the MJCF file to edit.

    Examples:
        >>> from torchrl_bpr.envs.ant import ant_xml_with_gear
        >>> 'gear="50.0"' in ant_xml_with_gear(50.0)
        True
    """
    tree = ET.parse(xml_file)
    motors = tree.getroot().findall("./actuator/motor")
    if not motors:
        raise ValueError(f"No <actuator><motor> elements in {xml_file}.")
    for motor in motors:
        motor.set("gear", repr(float(gear)))
    return ET.tostring(tree.getroot(), encoding="unicode")


class AntNavEnv(GoalNavigationMixin, AntEnv):
    """Ant that must reach ``goal`` (torso x-y within ``goal_tolerance``) with leg gear ``gear``.

    Observation (109, float64; :func:`torchrl_bpr.envs.make` casts it to float32):
    ``qpos`` (15, *including* the torso x-y, which navigation needs), ``qvel`` (14), the clipped
    external contact forces of the 13 bodies (78, as Ant-v5), then ``goal`` (2). The paper's 113
    are Ant-v3's 111 (whose contact forces also held the world body's six, always zero, rows) plus
    the goal; Ant-v5 dropped those rows. ``goal_in_observation=False`` drops the goal (107).

    Reward: ``-||xy - goal|| - ctrl_cost_weight * ||a||^2 - contact_cost_weight *
    ||clip(cfrc_ext, -1, 1)||^2``, the three terms of the paper with Ant's own weights
    (0.5 and 5e-4); no healthy bonus (the paper lists none, and a bonus per step would pay the
    ant for not reaching the goal). Terminated when the torso is within ``goal_tolerance``
    (0.2) of the goal, as the paper's task; the 100-step limit is the ``TimeLimit`` of the
    registered id ``"torchrl_bpr/AntNav-v0"``. Actions are clipped to ``[-1, 1]^8``.

    A fall does not end the episode unless ``terminate_when_unhealthy=True`` (then: torso z
    outside ``healthy_z_range``, Ant's ``(0.2, 1.0)``, or a non-finite state). Every step's
    reward is negative here, so ending early is worth more than walking: with termination on
    falls a learner is paid for jumping out of the healthy range instead of reaching the goal.

    The gear is set by rewriting the ``gear`` attribute of every ``<motor>`` in gymnasium's
    ``ant.xml`` (:func:`ant_xml_with_gear`), so MuJoCo compiles the model with it:
    ``env.model.actuator_gear[:, 0] == gear``.

    Args:
        goal: goal position ``(x, y)`` of the torso, a task parameter.
        gear: gear of the eight leg motors, a task parameter.

    Keyword Args:
        goal_tolerance: termination radius around the goal.
        ctrl_cost_weight: weight of the squared action norm.
        contact_cost_weight: weight of the squared clipped contact forces.
        healthy_z_range: torso heights outside which the ant is unhealthy (``info``).
        terminate_when_unhealthy: whether a fall terminates the episode (off: see above).
        goal_in_observation: append the goal to the observation.
        reset_noise_scale: as Ant-v5 (uniform noise on qpos, Gaussian on qvel).
        render_mode: as gymnasium's MuJoCo envs.

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_bpr.envs  # registers the ids
        >>> env = gym.make("torchrl_bpr/AntNav-v0", goal=(1.0, 1.0), gear=50.0)
        >>> env.spec.max_episode_steps
        100
    """

    def __init__(
        self,
        goal: tuple[float, float] = (1.0, 1.0),
        gear: float = 150.0,
        *,
        goal_tolerance: float = 0.2,
        ctrl_cost_weight: float = 0.5,
        contact_cost_weight: float = 5e-4,
        healthy_z_range: tuple[float, float] = (0.2, 1.0),
        terminate_when_unhealthy: bool = False,
        goal_in_observation: bool = True,
        reset_noise_scale: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        self.goal = vector("goal", goal, 2)
        self.gear = number("gear", gear, positive=True)
        self.goal_tolerance = number("goal_tolerance", goal_tolerance, non_negative=True)
        ctrl_cost_weight = number("ctrl_cost_weight", ctrl_cost_weight, non_negative=True)
        contact_cost_weight = number("contact_cost_weight", contact_cost_weight, non_negative=True)
        healthy_z_range = interval("healthy_z_range", healthy_z_range)
        reset_noise_scale = number("reset_noise_scale", reset_noise_scale, non_negative=True)
        self.goal_in_observation = bool(goal_in_observation)
        # MujocoEnv compiles the model from a file path: write the edited XML to a temporary
        # file (ant.xml has no relative includes or assets, so any folder works) and delete it
        # once the model is built; nothing reads the file afterwards.
        fd, xml_path = tempfile.mkstemp(prefix="torchrl_bpr_ant_", suffix=".xml")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(ant_xml_with_gear(self.gear))
            AntEnv.__init__(
                self,
                xml_file=xml_path,
                ctrl_cost_weight=ctrl_cost_weight,
                contact_cost_weight=contact_cost_weight,
                healthy_reward=0.0,
                terminate_when_unhealthy=terminate_when_unhealthy,
                healthy_z_range=healthy_z_range,
                reset_noise_scale=reset_noise_scale,
                exclude_current_positions_from_observation=False,
                include_cfrc_ext_in_observation=True,
                render_mode=render_mode,
            )
        finally:
            os.unlink(xml_path)
        EzPickle.__init__(
            self,
            goal,
            gear,
            goal_tolerance=goal_tolerance,
            ctrl_cost_weight=ctrl_cost_weight,
            contact_cost_weight=contact_cost_weight,
            healthy_z_range=healthy_z_range,
            terminate_when_unhealthy=terminate_when_unhealthy,
            goal_in_observation=goal_in_observation,
            reset_noise_scale=reset_noise_scale,
            render_mode=render_mode,
        )
        self._add_goal_to_observation_space()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(action, self.action_space.low, self.action_space.high)
        self.do_simulation(action, self.frame_skip)
        distance = self.distance()
        ctrl_cost = float(self.control_cost(action))
        contact_cost = float(self.contact_cost)
        reward = -distance - ctrl_cost - contact_cost
        reached = distance <= self.goal_tolerance
        healthy = bool(self.is_healthy)
        terminated = reached or (not healthy and self._terminate_when_unhealthy)
        info = {
            "x_position": self.data.qpos[0],
            "y_position": self.data.qpos[1],
            "distance": distance,
            "is_success": np.bool_(reached),
            "is_healthy": healthy,
            "reward_distance": -distance,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
        }
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, terminated, False, info
