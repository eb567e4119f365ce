"""The settings of a reuse run: :class:`ReuseProtocol`, the protocol's, beside the belief's
:class:`~torchrl_bpr.BeliefConfig`; and the ``config`` of ``results.json`` they make.

:func:`~torchrl_bpr.experiments.reuse_experiment` and
:func:`~torchrl_bpr.experiments.sample_size_experiment` take both (``protocol=``, ``belief=``),
or their fields as the keywords they have always taken (``episodes=10``,
``belief_kwargs={"floor": 1e-6}``), which build them (:func:`run_settings`). A run records them
once each (:func:`run_config`): the protocol's fields at the top of ``config``, the belief's under
``config["belief"]``.

Examples:
    >>> protocol = ReuseProtocol(episodes=2, trials=3)
    >>> protocol.episodes, protocol.oracle_episodes, protocol.correct_source
    (2, 5, 'oracle')
    >>> ReuseProtocol.from_dict(protocol.to_dict()) == protocol
    True
    >>> ReuseProtocol(correct_source="closest")
    Traceback (most recent call last):
    ...
    ValueError: correct_source must be 'oracle' or 'nearest', got 'closest'
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Real
from typing import Any, Sequence, get_args

from .._config import Config
from ..baselines.bpr import Selection
from ..belief import BeliefConfig
from ..belief.config import belief_config

__all__ = ["ReuseProtocol", "run_config", "run_settings"]

#: The counts of episodes a protocol runs, each a positive integer.
_COUNTS = ("episodes", "trials", "bpr_model_episodes", "oracle_episodes")


@dataclass(frozen=True)
class ReuseProtocol(Config):
    """The paper's reuse protocol: what every method of a run plays, and how it is judged.

    Attributes:
        episodes: K, episodes per target task (paper: 10).
        trials: T, trials per target task, each with its own env seed (paper: 10).
        seed: seeds the envs and the methods' draws; the oracle's evaluation is seeded
            ``seed + 1`` and BPR's performance model ``seed + 2``.
        gamma: discount of the returns the episodic baselines learn from, in ``(0, 1]``.
        bpr_model_episodes: episodes per (source task, policy) for BPR's model (paper: 100).
        eps_u: BPR's eps_U; ``None``: the family's ``eps_u`` (``TaskFamily.eps_u``);
            ``"auto"``: 10% of the spread of the model's means; or a positive number.
        bpr_selection: BPR's policy choice (see :class:`~torchrl_bpr.baselines.BPRSelector`).
        oracle_episodes: episodes per (target, policy) in the oracle's evaluation.
        correct_source: ``"oracle"`` (the oracle's choice, default) or ``"nearest"`` (the
            source nearest in scaled parameter space), the source a method should end on.
        tie_break: ``"random"`` or ``"first"``, for the baselines' exact ties.
        compact: the episode loop of every stage (:func:`~torchrl_bpr.rollout.play_episodes`;
            ``None``: its default; ``False``: the full-batch loop, for comparisons; the results
            are the same).

    Raises:
        ValueError: a setting out of its range, named with the value given.
    """

    episodes: int = 10
    trials: int = 10
    seed: int = 0
    gamma: float = 0.99
    bpr_model_episodes: int = 100
    eps_u: float | str | None = None
    bpr_selection: str = "expected_return"
    oracle_episodes: int = 5
    correct_source: str = "oracle"
    tie_break: str = "random"
    compact: bool | None = None

    def __post_init__(self):
        for name in _COUNTS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Real) or int(value) != value \
                    or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if isinstance(self.seed, bool) or not isinstance(self.seed, Real) or \
                int(self.seed) != self.seed:
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        if not isinstance(self.gamma, Real) or not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be a number in (0, 1], got {self.gamma!r}")
        eps = self.eps_u
        if not (eps is None or eps == "auto" or (
                isinstance(eps, Real) and not isinstance(eps, bool) and math.isfinite(eps)
                and eps > 0)):
            raise ValueError(f"eps_u must be None, 'auto' or a finite number > 0, got {eps!r}")
        self._check_choice("bpr_selection", get_args(Selection))
        self._check_choice("correct_source", ("oracle", "nearest"))
        self._check_choice("tie_break", ("random", "first"))
        if self.compact not in (None, True, False):
            raise ValueError(f"compact must be None, True or False, got {self.compact!r}")

    def _check_choice(self, name: str, choices: Sequence[str]) -> None:
        value = getattr(self, name)
        if value not in choices:
            allowed = " or ".join(repr(c) for c in choices) if len(choices) == 2 else \
                ", ".join(repr(c) for c in choices[:-1]) + f" or {choices[-1]!r}"
            raise ValueError(f"{name} must be {allowed}, got {value!r}")


def run_settings(protocol: ReuseProtocol | None, belief: BeliefConfig | None,
                 settings: Mapping[str, Any], belief_kwargs: Mapping[str, Any] | None, *,
                 owner: str) -> tuple[ReuseProtocol, BeliefConfig]:
    """The protocol and the belief of a run given to ``owner``: ``protocol`` or the one built
    from the keyword ``settings`` (its fields), ``belief`` or the one built from
    ``belief_kwargs`` (its fields); a config and its keywords at once are refused."""
    unknown = sorted(set(settings) - set(ReuseProtocol.field_names()))
    if unknown:
        raise TypeError(f"{owner} got unexpected keyword arguments {unknown}; the protocol's are "
                        f"{list(ReuseProtocol.field_names())}")
    if protocol is not None and settings:
        raise TypeError(f"{owner}: pass the protocol's settings as protocol= or as keywords "
                        f"({', '.join(sorted(settings))}), not both")
    if belief is not None and belief_kwargs:
        raise TypeError(f"{owner}: pass the belief's settings as belief= or as belief_kwargs=, "
                        "not both")
    return (ReuseProtocol.resolve(protocol, settings),
            belief_config(belief, dict(belief_kwargs or {}), owner=f"{owner}'s belief_kwargs"))


def run_config(protocol: ReuseProtocol, belief: BeliefConfig, methods: Sequence[str],
               eps_u: float | None) -> dict[str, Any]:
    """The ``config`` of a :class:`~torchrl_bpr.experiments.ReuseRun` (``results.json``'s, before
    the recipe's keys): the protocol's fields (:meth:`ReuseProtocol.to_dict`, with ``eps_u`` the
    eps_U BPR used, ``None`` without BPR), the ``methods`` run, and the belief's settings under
    ``"belief"`` (:meth:`BeliefConfig.to_dict <torchrl_bpr.BeliefConfig.to_dict>`)."""
    settings = protocol.to_dict()
    return {"episodes": settings.pop("episodes"), "trials": settings.pop("trials"),
            "methods": list(methods), **settings, "eps_u": eps_u, "belief": belief.to_dict()}
