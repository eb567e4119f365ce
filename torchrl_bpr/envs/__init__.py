"""The paper's five task families as gymnasium envs, and the TorchRL builders of any family.

Importing this package registers the gymnasium ids of the registered families
(``torchrl_bpr/Nav2d-v0``, ``torchrl_bpr/CartPoleForce-v0``, ``torchrl_bpr/LunarLanderPower-v0``,
``torchrl_bpr/AntNav-v0``, ``torchrl_bpr/HumanoidNav-v0``). What a family is (ids, task lists,
signal, dims, training settings) lives in :mod:`torchrl_bpr.presets`; the env classes live here.
LunarLander needs the ``box2d`` extra, Ant and Humanoid the ``mujoco`` extra
(:class:`MissingExtraError` otherwise); their modules are imported on first use.

Examples:
    >>> from torchrl_bpr import envs
    >>> info = envs.get_domain("cartpole")
    >>> env = envs.make("cartpole", **info.sources[0], seed=0)
    >>> env.action_spec.shape  # one-hot over the two pushes
    torch.Size([2])
"""

from __future__ import annotations

import importlib

from ._extras import MissingExtraError
from ._factory import get_domain, make, make_gym, register_envs
from .cartpole import CartPoleForceEnv
from .nav2d import Nav2dEnv

register_envs()

# The families on an optional simulator (MuJoCo: ``[mujoco]``, Box2D: ``[box2d]``) are imported
# on first use: by gymnasium when one of their envs is made, or here when their class is asked
# for; without the extra, that import raises a MissingExtraError naming it.
_LAZY = {"AntNavEnv": "ant", "ant_xml_with_gear": "ant", "HumanoidNavEnv": "humanoid",
         "LunarLanderPowerEnv": "lunarlander"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "AntNavEnv",
    "CartPoleForceEnv",
    "HumanoidNavEnv",
    "LunarLanderPowerEnv",
    "MissingExtraError",
    "Nav2dEnv",
    "ant_xml_with_gear",
    "get_domain",
    "make",
    "make_gym",
    "register_envs",
]
