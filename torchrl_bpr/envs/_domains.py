"""The paper's five task families as data: ids, task parameters, task lists, observation signal.

Every number in the task lists is copied from the Experiments section of Liu et al., "Efficient
Bayesian Policy Reuse with a Scalable Observation Model" (TNNLS 2023). ``near_targets`` are the
reuse targets of Sections V-A / V-B (they include the source tasks themselves, as the paper
lists them), ``far_targets`` the continual-learning targets of Section V-C.

Examples:
    >>> from torchrl_bpr.envs import get_domain
    >>> info = get_domain("nav2d")
    >>> info.env_id, info.param_names, len(info.sources), info.signal
    ('torchrl_bpr/Nav2d-v0', ('goal',), 4, ('reward',))
    >>> info.as_vector(info.near_targets[0])
    (10.5, 10.0)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DOMAINS",
    "DomainInfo",
    "ENV_IDS",
    "get_domain",
]

#: Gymnasium ids of the five families, keyed by domain name.
ENV_IDS: dict[str, str] = {
    "nav2d": "torchrl_bpr/Nav2d-v0",
    "cartpole": "torchrl_bpr/CartPoleForce-v0",
    "lunarlander": "torchrl_bpr/LunarLanderPower-v0",
    "ant": "torchrl_bpr/AntNav-v0",
    "humanoid": "torchrl_bpr/HumanoidNav-v0",
}


@dataclass(frozen=True)
class DomainInfo:
    """Static description of one task family.

    Attributes:
        name: short domain name, the key in :data:`DOMAINS` (``"nav2d"``, ``"cartpole"``, ...).
        env_id: the registered gymnasium id.
        param_names: names of the constructor kwargs that define a task, in a fixed order.
        sources: source tasks, each a dict ``{param_name: value}``, in the paper's order.
        near_targets: the paper's policy-reuse target tasks (close to a source task).
        far_targets: the paper's continual-learning target tasks (far from every source).
        max_steps: episode length limit (gymnasium ``TimeLimit``), the paper's ``M``.
        signal: the part of the transition the observation model predicts, as TorchRL
            ``"next"`` entries: ``("reward",)`` for (s, a, r), ``("next_observation",)`` for
            (s, a, s'), ``("reward", "next_observation")`` for (s, a, r, s').
            The inputs are always (s, a).
        observation_dim: size of the flat observation with the default constructor options.
        action_dim: size of the action (the number of actions for a discrete domain).
        discrete_actions: ``True`` when the gymnasium action space is ``Discrete`` (TorchRL
            exposes it one-hot).
        success_key: the gymnasium ``info`` entry that says the step reached the goal (the
            navigation domains' ``"is_success"``), ``None`` where the task has no goal.

    Examples:
        >>> from torchrl_bpr.envs import DOMAINS
        >>> DOMAINS["ant"].sources[0]
        {'goal': (1.0, 1.0), 'gear': 50.0}
    """

    name: str
    env_id: str
    param_names: tuple[str, ...]
    sources: list[dict[str, Any]]
    near_targets: list[dict[str, Any]]
    far_targets: list[dict[str, Any]]
    max_steps: int
    signal: tuple[str, ...]
    observation_dim: int
    action_dim: int
    discrete_actions: bool = False
    success_key: str | None = None

    def check_task(self, task: Any) -> dict[str, Any]:
        """``task`` as a task dict of this domain: exactly the keys of ``param_names``.

        A key the domain does not have (a typo such as ``"gaol"``, or a constructor option
        such as ``"goal_tolerance"``) would reach the env constructor, or be dropped from the
        recorded target, so it is refused. Lists become tuples.

        Raises:
            ValueError: naming the missing and the unknown keys.

        Examples:
            >>> from torchrl_bpr.envs import DOMAINS
            >>> DOMAINS["nav2d"].check_task({"goal": [1, 2]})
            {'goal': (1, 2)}
        """
        if not isinstance(task, dict):
            raise ValueError(f"a {self.name} task is a dict of {self.param_names}, got {task!r}")
        missing = [n for n in self.param_names if n not in task]
        unknown = [k for k in task if k not in self.param_names]
        if missing or unknown:
            parts = ([f"missing {missing}"] if missing else []) + (
                [f"unknown {unknown}"] if unknown else [])
            raise ValueError(f"a {self.name} task has the parameters {self.param_names}; "
                             f"{', '.join(parts)} in {task!r}")
        for name in self.param_names:
            value, like = task[name], self.sources[0][name]
            if isinstance(like, (tuple, list)):
                ok = isinstance(value, (tuple, list)) and len(value) == len(like) and all(
                    _is_finite_number(v) for v in value)
                shape = f"{len(like)} finite numbers"
            else:
                ok, shape = _is_finite_number(value), "a finite number"
            if not ok:
                raise ValueError(f"{self.name} task parameter {name!r} must be {shape}, got "
                                 f"{value!r}")
        return {k: tuple(v) if isinstance(v, list) else v for k, v in task.items()}

    def as_vector(self, task: dict[str, Any]) -> tuple[float, ...]:
        """Flattens a task dict to a tuple of floats in ``param_names`` order.

        Useful for results files and plots (``{"goal": (1, 1), "gear": 50}`` -> ``(1, 1, 50)``).

        Examples:
            >>> from torchrl_bpr.envs import DOMAINS
            >>> DOMAINS["ant"].as_vector({"goal": (1.0, 1.0), "gear": 50.0})
            (1.0, 1.0, 50.0)
        """
        out: list[float] = []
        for name in self.param_names:
            value = task[name]
            if isinstance(value, (tuple, list)):
                out.extend(float(v) for v in value)
            else:
                out.append(float(value))
        return tuple(out)


def _is_finite_number(value: Any) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and math.isfinite(value))


def _goals(*goals: tuple[float, float]) -> list[dict[str, Any]]:
    return [{"goal": (float(x), float(y))} for x, y in goals]


def _goal_and(name: str, *rows: tuple[float, float, float]) -> list[dict[str, Any]]:
    return [{"goal": (float(x), float(y)), name: float(v)} for x, y, v in rows]


# The task lists keep the paper's row layout.
# fmt: off
DOMAINS: dict[str, DomainInfo] = {
    "nav2d": DomainInfo(
        name="nav2d",
        env_id=ENV_IDS["nav2d"],
        param_names=("goal",),
        sources=_goals((10, 10), (-9, 9), (-7, -7), (8, -8)),
        near_targets=_goals(
            (10.5, 10), (10, 9.5), (-8.5, 9), (-9, 9.5), (-6.5, -7), (-7, -7.5),
            (7.5, -8), (8, -7.5), (10, 10), (-9, 9), (-7, -7), (8, -8),
        ),
        far_targets=_goals((0, 10), (0, -9), (-8, 0), (9, 0)),
        max_steps=100,
        # Tasks differ only in the reward function: (s, a, r).
        signal=("reward",),
        observation_dim=2,
        action_dim=2,
        success_key="is_success",
    ),
    "cartpole": DomainInfo(
        name="cartpole",
        env_id=ENV_IDS["cartpole"],
        param_names=("force",),
        sources=[{"force": 5.0}, {"force": -5.0}],
        near_targets=[{"force": f} for f in (4.5, 5.0, 5.5, -5.5, -5.0, -4.5)],
        far_targets=[{"force": 8.0}, {"force": -8.0}],
        max_steps=100,
        signal=("next_observation",),
        observation_dim=4,
        action_dim=2,
        discrete_actions=True,
    ),
    "lunarlander": DomainInfo(
        name="lunarlander",
        env_id=ENV_IDS["lunarlander"],
        param_names=("power",),
        sources=[{"power": p} for p in ((0.5, 0.0), (-0.5, 0.0), (0.0, 0.5))],
        near_targets=[
            {"power": p}
            for p in (
                (0.45, 0.0), (-0.45, 0.0), (0.0, 0.45), (0.55, 0.0), (-0.55, 0.0),
                (0.0, 0.55), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5),
            )
        ],
        far_targets=[{"power": (0.5, 0.5)}, {"power": (-0.5, 0.5)}],
        max_steps=1000,
        signal=("next_observation",),
        observation_dim=8,
        action_dim=2,
    ),
    "ant": DomainInfo(
        name="ant",
        env_id=ENV_IDS["ant"],
        param_names=("goal", "gear"),
        # The paper's prose pairs goals (1,1), (-1,1), (-1,-1), (1,-1) with gears 50..200, but
        # its target list (below) is built around (1,1,50), (1,-1,100), (-1,1,150), (-1,-1,200):
        # e.g. targets (1.1,-1.1,90) and (0.9,-0.9,110), and the last four targets, which repeat
        # the sources as in every other domain. We follow the target list, so that every near
        # target has a close source task (see docs/envs.md).
        sources=_goal_and("gear", (1, 1, 50), (1, -1, 100), (-1, 1, 150), (-1, -1, 200)),
        near_targets=_goal_and(
            "gear",
            (1.1, 1.1, 60), (0.9, 0.9, 40), (1.1, -1.1, 90), (0.9, -0.9, 110),
            (-1.1, 1.1, 160), (-0.9, 0.9, 140), (-1.1, -1.1, 190), (-0.9, -0.9, 210),
            (1, 1, 50), (1, -1, 100), (-1, 1, 150), (-1, -1, 200),
        ),
        far_targets=_goal_and("gear", (1, 0, 50), (-0.9, 0, 100), (0, -0.8, 150), (0, 0.9, 200)),
        max_steps=100,
        signal=("reward", "next_observation"),
        observation_dim=109,
        action_dim=8,
        success_key="is_success",
    ),
    "humanoid": DomainInfo(
        name="humanoid",
        env_id=ENV_IDS["humanoid"],
        param_names=("goal", "radius"),
        sources=_goal_and(
            "radius", (0.6, 0.6, 0.4), (-0.55, 0.55, 0.35), (0.5, -0.5, 0.3), (-0.45, -0.45, 0.25)
        ),
        near_targets=_goal_and(
            "radius",
            (0.55, 0.55, 0.4), (0.65, 0.65, 0.4), (-0.5, 0.5, 0.35), (-0.6, 0.6, 0.35),
            # (0.55, -0.55, 0.35): radius 0.35 next to a 0.3 source, kept as printed.
            (0.45, -0.45, 0.3), (0.55, -0.55, 0.35), (-0.5, -0.5, 0.25), (-0.4, -0.4, 0.25),
            (0.6, 0.6, 0.4), (-0.55, 0.55, 0.35), (0.5, -0.5, 0.3), (-0.45, -0.45, 0.25),
        ),
        far_targets=_goal_and(
            "radius", (0.2, 0.7, 0.3), (-0.65, 0.2, 0.3), (0.25, -0.6, 0.3), (0, -0.8, 0.3)
        ),
        max_steps=1000,
        signal=("reward",),
        observation_dim=352,
        action_dim=17,
        success_key="is_success",
    ),
}
# fmt: on


def get_domain(name: str) -> DomainInfo:
    """Returns the :class:`DomainInfo` of a domain.

    Args:
        name: one of ``"nav2d"``, ``"cartpole"``, ``"lunarlander"``, ``"ant"``, ``"humanoid"``.

    Raises:
        ValueError: for an unknown name; the message lists the valid ones.

    Examples:
        >>> from torchrl_bpr.envs import get_domain
        >>> get_domain("cartpole").sources
        [{'force': 5.0}, {'force': -5.0}]
    """
    try:
        return DOMAINS[name]
    except (KeyError, TypeError):
        valid = ", ".join(repr(k) for k in DOMAINS)
        raise ValueError(f"Unknown domain {name!r}; valid domains are {valid}.") from None
