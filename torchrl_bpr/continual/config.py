"""The continual agent's settings (:class:`ContinualConfig`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import InitVar, dataclass, field
from typing import Any

from .._config import Config
from ..belief import BeliefConfig
from .threshold import DEFAULT_WINDOW

#: ``ContinualConfig.novelty``'s tests
NOVELTY_TESTS = ("performance", "threshold", "likelihood", "combined")


@dataclass(frozen=True)
class ContinualConfig(Config):
    """Settings of :class:`~torchrl_bpr.continual.ContinualAgent` (the paper's Algorithm 1 and its
    departures).

    Examples:
        >>> config = ContinualConfig(threshold=-316.0, window=3)
        >>> ContinualConfig.from_dict(config.to_dict()) == config
        True
        >>> config.to_dict()["max_learning_phases"]
        1
    """

    novelty: str | None = None
    """The novelty test, ``"performance"``
    (:class:`~torchrl_bpr.continual.PerformanceNoveltyDetector`, the reused source's own-task
    performance model), ``"threshold"`` (:class:`~torchrl_bpr.continual.NoveltyDetector`,
    ``U_min - margin``), ``"likelihood"``
    (:class:`~torchrl_bpr.continual.LikelihoodNoveltyDetector`, the settled source's model on the
    target's transitions) or ``"combined"``
    (:class:`~torchrl_bpr.continual.CombinedNoveltyDetector`: the performance or the likelihood
    test); ``None``: ``"threshold"`` when ``threshold`` or ``margin`` is given, else
    ``"performance"``."""
    threshold: float | None = None
    """``novelty="threshold"``'s threshold; ``None``:
    :func:`~torchrl_bpr.continual.novelty_threshold` of the library's own-task returns
    (:func:`~torchrl_bpr.continual.own_task_returns`) with ``margin``."""
    margin: float | None = None
    """How far below the worst own-task return the threshold lies, in return units; ``None``:
    :func:`~torchrl_bpr.continual.default_margin` (``TaskFamily.novelty_margin``). Unused when
    ``threshold`` is given."""
    window: int = DEFAULT_WINDOW
    """k, the episodes whose mean return the :class:`~torchrl_bpr.continual.NoveltyDetector`
    compares."""
    episodes: int = 10
    """K, the reuse episodes per target (:meth:`~torchrl_bpr.continual.ContinualAgent.run`; the
    paper's 10)."""
    samples: int = 2000
    """N, transitions of the new task collected for its model (and kept in the library)."""
    model_samples: int | None = None
    """How many of them (the first) the model is fitted on; ``None``: all."""
    exploration_sigma: float = 0.1
    """Exploration while collecting them (Gaussian std in action units, or epsilon for discrete
    actions; see :func:`~torchrl_bpr.trainers.collect_transitions`)."""
    max_learning_phases: int = 1
    """Learning phases allowed per target (0 is reuse only)."""
    admit_worse: bool = False
    """Expand the library with a new policy even when its evaluation return is below the window
    mean that started its learning phase (the paper's Algorithm 1); ``False``: such a policy is
    discarded (:mod:`torchrl_bpr.continual`). A learner that reports a NaN ``eval_return`` (no
    evaluation) is always admitted."""
    gamma: float = 0.99
    """Discount of the recorded discounted returns."""
    seed: int = 0
    """Seeds every env, training run and sample collection (derived per target)."""
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    """The belief's settings (:class:`~torchrl_bpr.BeliefConfig`; a mapping of its fields is
    converted)."""
    belief_kwargs: InitVar[Mapping[str, Any] | None] = None
    """The belief's settings as keywords, the former form of ``belief`` (not both)."""
    threshold_episodes: int = 5
    """Episodes per policy of :func:`~torchrl_bpr.continual.own_task_returns`, when the threshold
    is derived."""
    hindsight_episodes: int = 1
    """Episodes per policy to find the best library policy of a target that was reused without
    learning (``correct_source``; 0 skips it)."""
    burn_in: int = 1
    """The first episodes of each reuse phase, which the tests of the sources' own data
    (performance, likelihood, combined) do not test."""
    novelty_quantile: float = 0.05
    """q, the share of the sources' own-task episodes (for the likelihood test, windows of them)
    below the bound of the tests of the sources' own data (it sets z, and the likelihood
    test's ``low``)."""
    novelty_spread: float = 0.1
    """``novelty="performance"``: the spread floor as a fraction of the source performance
    table's range (BPR's ``auto_eps_u``)."""
    novelty_episodes: int = 20
    """Episodes of the tests of the sources' own data, per (source task, policy) of the
    performance model, per source of the likelihood test's own-task statistic, and of a new
    entry's."""
    beat_episodes: int = 3
    """Episodes per library policy on the target that measure the return a new policy must
    beat (the learning phase's bar, :meth:`~torchrl_bpr.continual.ContinualAgent.learn`); 0: the
    window mean alone."""

    def __post_init__(self, belief_kwargs: Mapping[str, Any] | None = None) -> None:
        belief = self.belief
        if isinstance(belief, Mapping):
            belief = BeliefConfig.from_dict(belief)
        if belief_kwargs:
            if belief != BeliefConfig():
                raise TypeError("give the belief's settings as belief= or as belief_kwargs=, "
                                "not both")
            belief = BeliefConfig.from_dict(dict(belief_kwargs))
        if not isinstance(belief, BeliefConfig):
            raise TypeError(f"belief must be a BeliefConfig, got {type(belief).__name__}")
        object.__setattr__(self, "belief", belief)
        if self.samples < 1 or (self.model_samples is not None and self.model_samples < 1):
            raise ValueError("samples and model_samples must be positive")
        if self.episodes < 1:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"window must be a positive integer, got {self.window}")
        novelty = self.novelty
        if novelty is None:
            given = self.threshold is not None or self.margin is not None
            novelty = "threshold" if given else "performance"
        if novelty not in NOVELTY_TESTS:
            raise ValueError(f"novelty must be one of {NOVELTY_TESTS}, got {novelty!r}")
        if novelty != "threshold" and (self.threshold is not None or self.margin is not None):
            raise ValueError(f"threshold and margin are settings of novelty='threshold'; the "
                             f"{novelty} test derives its bounds from the sources")
        if int(self.burn_in) != self.burn_in or self.burn_in < 0:
            raise ValueError(f"burn_in must be a non-negative integer, got {self.burn_in}")
        if not 0.0 < self.novelty_quantile < 0.5:
            raise ValueError(f"novelty_quantile must be in (0, 0.5), got {self.novelty_quantile}")
        if not (math.isfinite(self.novelty_spread) and self.novelty_spread >= 0):
            raise ValueError(f"novelty_spread must be >= 0, got {self.novelty_spread}")
        if self.novelty_episodes < 2:
            raise ValueError(f"novelty_episodes must be >= 2, got {self.novelty_episodes}")
        if int(self.beat_episodes) != self.beat_episodes or self.beat_episodes < 0:
            raise ValueError(f"beat_episodes must be a non-negative integer, got "
                             f"{self.beat_episodes}")
        # Plain Python values (as the agent held them before).
        normal = dict(
            threshold=None if self.threshold is None else float(self.threshold),
            margin=None if self.margin is None else float(self.margin),
            window=int(self.window), episodes=int(self.episodes), samples=int(self.samples),
            model_samples=None if self.model_samples is None else int(self.model_samples),
            exploration_sigma=float(self.exploration_sigma),
            max_learning_phases=int(self.max_learning_phases), admit_worse=bool(self.admit_worse),
            gamma=float(self.gamma), seed=int(self.seed),
            threshold_episodes=int(self.threshold_episodes),
            hindsight_episodes=int(self.hindsight_episodes), novelty=novelty,
            burn_in=int(self.burn_in), novelty_quantile=float(self.novelty_quantile),
            novelty_spread=float(self.novelty_spread),
            novelty_episodes=int(self.novelty_episodes), beat_episodes=int(self.beat_episodes),
        )
        for name, value in normal.items():
            object.__setattr__(self, name, value)

    def to_dict(self) -> dict[str, Any]:
        return {**super().to_dict(), "belief": self.belief.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ContinualConfig:
        """As :meth:`Config.from_dict`; a record of the former form, ``belief_kwargs`` (the
        belief's settings as keywords), is read too."""
        if isinstance(data, Mapping) and "belief_kwargs" in data:
            data = dict(data)
            belief_kwargs = data.pop("belief_kwargs")
            return dataclasses.replace(super().from_dict(data), belief_kwargs=belief_kwargs)
        return super().from_dict(data)
