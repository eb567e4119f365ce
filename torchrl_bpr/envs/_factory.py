"""Registration of the gymnasium ids and the ``make`` / ``make_gym`` factories.

A domain is any spec :func:`torchrl_bpr.presets.get_family` resolves: a registered family name
or ``"module:ATTR"``.

Examples:
    >>> from torchrl_bpr.envs import make
    >>> env = make("ant", goal=(1.0, 1.0), gear=50.0, seed=0)
    >>> env.observation_spec["observation"].dtype, env.action_spec.shape
    (torch.float32, torch.Size([8]))
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, TransformedEnv

from ..presets import TaskFamily, get_family, registered_names

__all__ = ["get_domain", "make", "make_gym", "register_envs"]


def get_domain(domain: str | TaskFamily) -> TaskFamily:
    """The :class:`~torchrl_bpr.presets.TaskFamily` of a domain
    (:func:`torchrl_bpr.presets.get_family`).

    Raises:
        ValueError: for an unknown name; the message lists the valid ones.

    Examples:
        >>> from torchrl_bpr.envs import get_domain
        >>> get_domain("cartpole").sources
        [{'force': 5.0}, {'force': -5.0}]
    """
    return get_family(domain)


def register_envs() -> None:
    """Registers the gymnasium ids of the registered families that have an entry point (each
    with a ``TimeLimit`` of its ``max_steps``); calling it again is a no-op.

    Runs on ``import torchrl_bpr.envs``; :func:`make` and :func:`make_gym` register a family's
    id themselves, so a family registered later needs no call.
    """
    for name in registered_names():
        get_family(name).register_env()


def _task_kwargs(family: TaskFamily, task_params: dict[str, Any]) -> dict[str, Any]:
    missing = [p for p in family.param_names if p not in task_params]
    if missing:
        raise TypeError(
            f"Domain {family.name!r} needs the task parameters {family.param_names}; missing "
            f"{missing}. Example: {family.sources[0]}."
        )
    # Lists (e.g. from JSON) become tuples: the constructors accept both, tuples print better.
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in task_params.items()}
    return {**family.gym_kwargs(), **kwargs}


def _in_range(family: TaskFamily, task_params: dict[str, Any], env):
    """``env``, once its task parameters lie in the family's ``param_ranges``; checked after the
    constructor, whose own checks (finite, ``> 0``) name a value first."""
    try:
        family.check_ranges(task_params)
    except ValueError:
        env.close()
        raise
    return env


def make_gym(domain: str | TaskFamily, **task_params: Any) -> gym.Env:
    """Builds the raw gymnasium env of a task (with gymnasium's usual wrappers).

    Args:
        domain: a family name (``"nav2d"``, ``"cartpole"``, ...), ``"module:ATTR"`` or a
            :class:`~torchrl_bpr.presets.TaskFamily`.
        **task_params: the family's task parameters (all of ``TaskFamily.param_names``), plus
            any other constructor or ``gymnasium.make`` keyword (``render_mode``,
            ``max_episode_steps``, ...).

    Examples:
        >>> from torchrl_bpr.envs import make_gym
        >>> env = make_gym("cartpole", force=5.0)
        >>> env.unwrapped.extra_force, env.spec.max_episode_steps
        (5.0, 100)
    """
    family = get_family(domain)
    family.register_env()
    env = gym.make(family.env_id, **_task_kwargs(family, task_params))
    return _in_range(family, task_params, env)


def make(
    domain: str | TaskFamily,
    *,
    device: torch.device | str | None = None,
    seed: int | None = None,
    **task_params: Any,
) -> EnvBase:
    """Builds the TorchRL env of a task: ``GymEnv(id, **task_params)`` plus clean-up transforms.

    The ``"observation"`` is float32 in every domain: a family whose gymnasium observations are
    float64 (the MuJoCo ones) comes as a :class:`~torchrl.envs.TransformedEnv` with
    :class:`~torchrl.envs.DoubleToFloat`, the others as the plain
    :class:`~torchrl.envs.GymEnv`, so that ``TransformedEnv(make(...), transform)`` nests
    nothing (torchrl warns about nested ``TransformedEnv``); ``env.append_transform(...)`` works
    on both. CartPole's action is one-hot, torchrl's default for a ``Discrete`` space.

    Args:
        domain: a family name, ``"module:ATTR"`` or a :class:`~torchrl_bpr.presets.TaskFamily`.

    Keyword Args:
        device: device of the TorchRL env.
        seed: if given, ``env.set_seed(seed)``.
        **task_params: the family's task parameters (all of ``TaskFamily.param_names``) and any
            other keyword for the env constructor or ``GymEnv``.

    Examples:
        >>> from torchrl_bpr.envs import make
        >>> env = make("nav2d", goal=(10.5, 10.0), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].dtype, td["next", "reward"].shape
        (torch.float32, torch.Size([3, 1]))
    """
    family = get_family(domain)
    family.register_env()
    base = _in_range(family, task_params,
                     GymEnv(family.env_id, device=device, **_task_kwargs(family, task_params)))
    env = base
    if any(spec.dtype == torch.float64 for spec in base.observation_spec.values(True, True)):
        env = TransformedEnv(base, DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env
