"""The paper's five task families as gymnasium envs, and the TorchRL builders of any family.

Importing this package registers the gymnasium ids of the registered families
(``torchrl_bpr/Nav2d-v0``, ``torchrl_bpr/CartPoleForce-v0``, ``torchrl_bpr/LunarLanderPower-v0``,
``torchrl_bpr/AntNav-v0``, ``torchrl_bpr/HumanoidNav-v0``). What a family is (ids, task lists,
signal, dims, training settings) lives in :mod:`torchrl_bpr.presets`; the env classes live here.

Examples:
    >>> from torchrl_bpr import envs
    >>> info = envs.get_domain("cartpole")
    >>> env = envs.make("cartpole", **info.sources[0], seed=0)
    >>> env.action_spec.shape  # one-hot over the two pushes
    torch.Size([2])
"""

from __future__ import annotations

from ._factory import get_domain, make, make_gym, register_envs
from .ant import AntNavEnv, ant_xml_with_gear
from .cartpole import CartPoleForceEnv
from .humanoid import HumanoidNavEnv
from .lunarlander import LunarLanderPowerEnv
from .nav2d import Nav2dEnv

register_envs()

__all__ = [
    "AntNavEnv",
    "CartPoleForceEnv",
    "HumanoidNavEnv",
    "LunarLanderPowerEnv",
    "Nav2dEnv",
    "ant_xml_with_gear",
    "get_domain",
    "make",
    "make_gym",
    "register_envs",
]
