"""Registration of the gymnasium ids and the ``make`` / ``make_gym`` factories.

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

from ._domains import DOMAINS, get_domain

__all__ = ["ENTRY_POINTS", "make", "make_gym", "register_envs"]

#: gymnasium entry points, keyed by domain name. Strings (not classes) so that a registry spec
#: stays picklable and a spawned worker only imports what it builds.
ENTRY_POINTS: dict[str, str] = {
    "nav2d": "torchrl_bpr.envs.nav2d:Nav2dEnv",
    "cartpole": "torchrl_bpr.envs.cartpole:CartPoleForceEnv",
    "lunarlander": "torchrl_bpr.envs.lunarlander:LunarLanderPowerEnv",
    "ant": "torchrl_bpr.envs.ant:AntNavEnv",
    "humanoid": "torchrl_bpr.envs.humanoid:HumanoidNavEnv",
}


def register_envs() -> None:
    """Registers the five ids with gymnasium; calling it again is a no-op.

    Runs on ``import torchrl_bpr.envs``. Each id gets a ``TimeLimit`` of the domain's
    ``max_steps`` (the paper's ``M``).
    """
    for name, info in DOMAINS.items():
        if info.env_id in gym.registry:
            continue
        gym.register(
            id=info.env_id,
            entry_point=ENTRY_POINTS[name],
            max_episode_steps=info.max_steps,
        )


def _task_kwargs(domain: str, task_params: dict[str, Any]) -> dict[str, Any]:
    info = get_domain(domain)
    missing = [p for p in info.param_names if p not in task_params]
    if missing:
        raise TypeError(
            f"Domain {domain!r} needs the task parameters {info.param_names}; missing {missing}. "
            f"Example: {info.sources[0]}."
        )
    # Lists (e.g. from JSON) become tuples: the constructors accept both, tuples print better.
    return {k: tuple(v) if isinstance(v, list) else v for k, v in task_params.items()}


def make_gym(domain: str, **task_params: Any) -> gym.Env:
    """Builds the raw gymnasium env of a task (with gymnasium's usual wrappers).

    Args:
        domain: one of ``"nav2d"``, ``"cartpole"``, ``"lunarlander"``, ``"ant"``, ``"humanoid"``.
        **task_params: the domain's task parameters (all of ``DomainInfo.param_names``), plus
            any other constructor or ``gymnasium.make`` keyword (``render_mode``,
            ``max_episode_steps``, ...).

    Examples:
        >>> from torchrl_bpr.envs import make_gym
        >>> env = make_gym("cartpole", force=5.0)
        >>> env.unwrapped.extra_force, env.spec.max_episode_steps
        (5.0, 100)
    """
    info = get_domain(domain)
    return gym.make(info.env_id, **_task_kwargs(domain, task_params))


def make(
    domain: str,
    *,
    device: torch.device | str | None = None,
    seed: int | None = None,
    **task_params: Any,
) -> EnvBase:
    """Builds the TorchRL env of a task: ``GymEnv(id, **task_params)`` plus clean-up transforms.

    The result is a :class:`~torchrl.envs.TransformedEnv` whose ``"observation"`` is float32
    in every domain (:class:`~torchrl.envs.DoubleToFloat` for the MuJoCo domains, whose
    gymnasium observations are float64). CartPole's action is one-hot, torchrl's default for a
    ``Discrete`` space. Append further transforms with ``env.append_transform(...)``.

    Args:
        domain: one of ``"nav2d"``, ``"cartpole"``, ``"lunarlander"``, ``"ant"``, ``"humanoid"``.

    Keyword Args:
        device: device of the TorchRL env.
        seed: if given, ``env.set_seed(seed)``.
        **task_params: the domain's task parameters (all of ``DomainInfo.param_names``) and any
            other keyword for the env constructor or ``GymEnv``.

    Examples:
        >>> from torchrl_bpr.envs import make
        >>> env = make("nav2d", goal=(10.5, 10.0), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].dtype, td["next", "reward"].shape
        (torch.float32, torch.Size([3, 1]))
    """
    info = get_domain(domain)
    base = GymEnv(info.env_id, device=device, **_task_kwargs(domain, task_params))
    transforms = []
    if any(spec.dtype == torch.float64 for spec in base.observation_spec.values(True, True)):
        transforms.append(DoubleToFloat())
    env = TransformedEnv(base, *transforms)
    if seed is not None:
        env.set_seed(seed)
    return env
