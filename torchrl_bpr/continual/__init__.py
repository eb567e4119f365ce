"""Continual learning with a growing policy library (paper Section III-C, Algorithm 1, Section V-C).

The :class:`ContinualAgent` faces target tasks one after the other with one library that grows:

1. **Reuse phase.** Fresh uniform belief over the library's tasks; the method itself
   (:class:`~torchrl_bpr.baselines.BeliefSelector`: a :class:`~torchrl_bpr.BeliefTransform`
   with ``carry_over=True`` on the target env and :class:`~torchrl_bpr.BPRActorSelector` as the
   policy) plays episodes inside a torchrl :class:`~torchrl.collectors.Collector`.
2. **Novelty check** after every episode (:class:`PerformanceNoveltyDetector`, the default,
   :class:`NoveltyDetector`, ``ContinualConfig.novelty="threshold"``,
   :class:`LikelihoodNoveltyDetector`, ``"likelihood"``, or :class:`CombinedNoveltyDetector`,
   ``"combined"``): the mean undiscounted return (or, for the likelihood test, the settled
   source's per-step log-likelihood) of the last ``window`` (k) episodes of the phase is
   compared with a bound.
3. **Learning phase** when it is below. First the return the new policy must beat is
   measured on the target: each library policy plays ``beat_episodes`` episodes there, and the
   bar is the best policy's mean return (or the window mean, if that is higher). A new policy
   is trained on the target task with the project's trainer (:class:`TrainerLearner`: TD3, or
   DQN for CartPole) until its deterministic evaluation is above the bar and satisfies the
   trainer's own rule (the family's ``solved``, or the novelty threshold), or its frame cap
   is reached (then its best-evaluated checkpoint is taken). N transitions of the target task
   are collected under every library policy plus the new one
   (:func:`~torchrl_bpr.trainers.collect_mixed_transitions`): the new model must tell the new
   task from the others on the states *their* policies visit too, since the belief is updated
   while those act. The library's likelihood fits the new task's model on them
   (:meth:`~torchrl_bpr.PolicyLibrary.fit_model`) and the task is appended with
   :meth:`~torchrl_bpr.PolicyLibrary.expand` (plug-and-play: nothing about the existing
   entries changes, bit for bit). The library is saved (atomically) right after.
4. **Back to reuse** for the rest of the target's episodes, with a fresh uniform belief over
   the expanded library (Algorithm 1 starts every reuse phase from the uniform prior), and on
   to the next target with the expanded library.

Episode accounting: a target gets ``episodes`` (K) *reuse* episodes. The learning phase runs
between two of them; its training frames and the bar's evaluation episodes are reported
(``TargetRun.learning``), not counted as episodes. At most ``max_learning_phases`` (default 1)
learning phases run per target: a new policy that still scores below the threshold is reused,
not retrained forever.

A new policy that does not beat the bar does not enter the library (``admit_worse=False``, the
default): the library already does as well on this target, so the policy is discarded (the
phase is recorded with ``"learned": False, "rejected": True``) and reuse goes on with the
library as it was. Algorithm 1 expands the library unconditionally, as it assumes the learning
phase finds an optimal policy; a TD3 run that never learns to stand (seen on Humanoid) would
otherwise be added, and, its transition model being the one that fits the target best, chosen
on that target and its neighbours ever after: the negative transfer the method is meant to
avoid. ``admit_worse=True`` is the paper's unconditional expansion. Whether a learned entry is
then identified in the reuse phase after it (``TargetRun.identification_steps``) and in the
replay of the grown library is reported by the continual experiment
(:mod:`torchrl_bpr.experiments.continual_trials`).

The performance test (:class:`PerformanceNoveltyDetector`, ``novelty="performance"``), in the
spirit of BPR+ (Hernandez-Leal et al. 2016): a reused policy on a task it knows should do about
as well as at home, where the library measured it. For source j let ``m_j`` and ``s_j`` be the
mean and standard deviation of policy j's undiscounted return in its own task j (the diagonal
of BPR's performance model, :func:`torchrl_bpr.experiments.performance_model`, ``novelty_episodes``
episodes per pair), ``j_e`` the source the belief settled on in episode e (its argmax at the
episode's last step, :func:`settled_source`) and ``U_e`` the episode's return. The first
``burn_in`` (b = 1) episodes of each reuse phase are not tested: the belief settles in them, and
a near target's first episode can be poor. After them, a learning phase starts when::

    (1/k) sum_{e in last k} U_e  <  (1/k) sum_{e in last k} [ m_{j_e} - z * sigma_{j_e} ],
    sigma_j = sqrt(s_j^2 + c^2),

with, from the source tasks only (no target return enters):

- ``c = novelty_spread * (max - min of the [n, n] table of mean returns of every source policy
  in every source task)`` (``novelty_spread`` = 0.1: BPR's ``auto_eps_u``): how far returns move
  when the task changes, so that the bound stays below ``m_j`` where the env is deterministic
  and ``s_j = 0`` (nav2d);
- ``z = max(-Q_q({(U - m_j) / sigma_j : U an own-task episode of source j, all j}),
  Phi^{-1}(1 - q))``, ``q = novelty_quantile`` = 0.05: at most a share q of the sources' own
  episodes lies below its bound, and never fewer standard deviations than a Gaussian's q-point.

A learned entry gets its ``m`` and ``s`` from ``novelty_episodes`` episodes of its policy in its
task. ``PerformanceNoveltyDetector.record()`` (``results.json``'s ``novelty``) holds the bounds,
z, c and how they were set.

The likelihood test (:class:`LikelihoodNoveltyDetector`, ``novelty="likelihood"``): the
observation model's own evidence. A reused source on a task it knows should explain the
transitions about as well as it explains its own task's. Per episode e, ``l_e`` is the mean
per-step log-likelihood (nats per transition) of its transitions under model ``j_e``: the
``log P_j`` the belief's update computed at each step
(:func:`~torchrl_bpr.rollout.play_episodes`'s ``record_log_likelihood``, not computed again).
After the burn-in, a learning phase starts when::

    (1/k) sum_{e in last k} l_e  <  (1/k) sum_{e in last k} [ low_{j_e} - margin ],

from the source tasks only (:func:`own_task_log_likelihoods`: ``novelty_episodes`` episodes of
each source policy j in its own task j, every model scoring them):

- ``low_j`` = the q-quantile of the means of k consecutive own-task episodes of source j under
  model j (the test's statistic as source j's own task gives it);
- ``margin = f * min_j gap_j``, ``gap_j = L[j, j] - max_{i != j} L[j, i]``, ``L[j, i]`` the
  mean statistic of source j's own episodes under model i: the least drop that moving a known
  task to its nearest known neighbour costs, and f = :data:`LIKELIHOOD_MARGIN_FRACTION` = 0.5:
  a target the settled model explains closer to its own level than halfway to its nearest
  neighbour's is known. It is the floor where a source's own statistic has no spread (nav2d is
  deterministic). The nearest gap, not the table's range, because the log-likelihoods of far
  pairs of models lie 10^5 nats a step apart on CartPole. Half, as measured on source data
  (``benchmarks/novelty_sources.py``, below): on nav2d every left-out source is still detected
  with f up to 0.5 and one in four is missed from 0.6; a tenth (BPR's ``auto_eps_u`` fraction)
  would flag the goals half a unit off a source as new (the per-step log-likelihood of nav2d's
  GP models drops 4 to 6 nats there).

A learned entry gets its ``low`` from ``novelty_episodes`` episodes of its policy in its task
under its model (the margin stays). The combined test (:class:`CombinedNoveltyDetector`,
``novelty="combined"``) starts a learning phase when either test does; its bar and stopping
rule are the return test's. On the sources' own data (``benchmarks/novelty_sources.py``: each
source task as the target of the full library, where a learning phase is a false alarm, and of
the library without that source, where it is a detection) the likelihood test, the return test
and their combination under either rule made no false alarm and detected every left-out
source on nav2d and CartPole, so the rule that detects more, "either", was kept and the return
test stays the default (``docs/results.md`` has the near and far targets).

Choice of the threshold test's threshold (``novelty="threshold"``, :class:`NoveltyDetector`,
:func:`novelty_threshold`, ``TaskFamily.novelty_margin``), kept for comparison. The
reference is ``U_min``, the worst own-task return of the source policies (each policy evaluated
on the task it was trained for, :func:`own_task_returns`): a reused policy on a target close to
one of the sources should do about as well as that source's policy does at home, and the least
good of them bounds what "about as well" can mean. The threshold is ``U_min - margin``, the
margin in the domain's return units (as BPR's ``eps_U``): what a near target may cost beyond
``U_min`` is an absolute amount (steps off the goal, steps not balanced), not a fraction of
``U_min``. The built-in families' margins (:mod:`torchrl_bpr.presets`) sit in the gap between
what near and far targets cost their libraries' policies (``docs/settings.md``: how they were
measured).

Choice of ``window`` (k = :data:`DEFAULT_WINDOW` = 2): one episode can be poor on a near target
(the belief settles during it), and a learning phase is expensive, so one episode alone should
not trigger it; two episodes of K = 10 still leave eight for reusing the new entry.

Warm start of the new policy from the most probable source is not done: the trainers
(:func:`~torchrl_bpr.trainers.train_td3`, :func:`~torchrl_bpr.trainers.train_dqn`) build their
actor from scratch and take no initial weights.

Examples:
    >>> from torchrl_bpr.continual import NoveltyDetector, novelty_threshold
    >>> novelty_threshold([-62.0, -70.0], margin=250.0)
    -320.0
    >>> detector = NoveltyDetector(threshold=-320.0, window=2)
    >>> [detector.update(r) for r in (-60.0, -900.0, -880.0)]
    [False, True, True]
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import inspect
import json
import logging
import math
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase
from torchrl.record.loggers import CSVLogger, Logger

from .. import envs
from .._config import Config
from ..baselines.bpr import auto_eps_u, performance_model
from ..belief import BeliefTransform
from ..library import PolicyLibrary, SourceTask
from ..reuse_selector import BeliefSelector, FixedSelector, ReuseSelector
from ..rollout import evaluate_policies, identification_steps, make_batched_env, play_episodes
from ..trainers import (
    DQNConfig,
    OffPolicyConfig,
    collect_mixed_transitions,
    evaluate_policy,
    train_until_solved,
)
from ..trainers._common import derive_seed

__all__ = [
    "DEFAULT_WINDOW",
    "LIKELIHOOD_MARGIN_FRACTION",
    "ContinualAgent",
    "CombinedNoveltyDetector",
    "ContinualConfig",
    "Detector",
    "EpisodeRecord",
    "LearnedPolicy",
    "LikelihoodNoveltyDetector",
    "NOVELTY_TESTS",
    "NoveltyDetector",
    "PerformanceNoveltyDetector",
    "TargetRun",
    "TrainerLearner",
    "default_margin",
    "episode_log_likelihood",
    "evaluate_policy",
    "novelty_threshold",
    "likelihood_detector",
    "own_task_log_likelihoods",
    "own_task_returns",
    "performance_detector",
    "settled_source",
    "source_detector",
]

log = logging.getLogger(__name__)

#: k, the number of episodes whose mean return is compared with the threshold.
DEFAULT_WINDOW = 2
#: The likelihood test's margin as a fraction of the least gap between a source's own level and
#: its episodes' level under the nearest other source's model: halfway (module docstring).
LIKELIHOOD_MARGIN_FRACTION = 0.5


# -- novelty detection ---------------------------------------------------------------------------
def novelty_threshold(own_returns: Sequence[float] | torch.Tensor, margin: float) -> float:
    """``U_min - margin``, ``U_min`` the worst of the source policies' own-task returns.

    Args:
        own_returns: the mean return of each source policy on its own source task.
        margin: how far below ``U_min`` the threshold lies, in return units
            (``TaskFamily.novelty_margin``).

    Examples:
        >>> novelty_threshold([95.5, 100.0], margin=25.0)
        70.5
    """
    own = torch.as_tensor(own_returns, dtype=torch.float64).reshape(-1)
    if own.numel() == 0 or not torch.isfinite(own).all():
        raise ValueError(f"own_returns must be finite numbers, got {own_returns}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    worst = float(own.min())
    return worst - float(margin)


def default_margin(domain, own_returns=None, margin: float | None = None) -> float:
    """``margin`` if given, else the family's ``novelty_margin`` (``domain``: a name,
    ``"module:ATTR"`` or a :class:`~torchrl_bpr.presets.TaskFamily`), else a quarter of the
    largest own-task return's size (at least 1), for a family without a measured margin.

    Examples:
        >>> default_margin("nav2d"), default_margin(None, [40.0, 80.0])
        (250.0, 20.0)
    """
    if margin is not None:
        return float(margin)
    family_margin = None if domain is None else envs.get_domain(domain).novelty_margin
    if family_margin is not None:
        return float(family_margin)
    if own_returns is None:
        raise ValueError(f"no novelty margin for domain {domain!r}: pass margin or own returns")
    own = torch.as_tensor(own_returns, dtype=torch.float64)
    return max(0.25 * float(own.abs().max()), 1.0)


def own_task_returns(
    domain: str, library: PolicyLibrary, *, episodes: int = 5, seed: int = 0
) -> torch.Tensor:
    """``[n]`` mean undiscounted return of each library policy on its own task (the harness's
    episodes: torchrl ``Collector``, deterministic policy)."""
    out = []
    for j, task in enumerate(library.tasks):
        r = evaluate_policies(domain, [dict(task.params)], [task.policy], episodes=episodes,
                              seed=derive_seed(seed, "own", j))["returns"]
        out.append(r.mean())
    return torch.stack(out).to(torch.float64)


class NoveltyDetector:
    """Flags a task as new when the mean return of the last ``window`` episodes is below ``threshold``.

    Args:
        threshold: the return below which the task counts as unknown (:func:`novelty_threshold`).
        window: k, the number of episodes averaged; no decision before k episodes.

    Examples:
        >>> d = NoveltyDetector(threshold=50.0, window=3)
        >>> [d.update(r) for r in (90.0, 10.0, 60.0, 30.0)], d.window_mean
        ([False, False, False, True], 33.333333333333336)
    """

    kind = "threshold"

    def __init__(self, threshold: float, window: int = DEFAULT_WINDOW):
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        self.threshold = float(threshold)
        self.window = int(window)
        self.returns: list[float] = []

    def reset(self) -> None:
        """Forget the returns (a new reuse phase)."""
        self.returns = []

    @property
    def window_mean(self) -> float | None:
        """Mean of the last ``window`` returns (``None`` before ``window`` episodes)."""
        if len(self.returns) < self.window:
            return None
        return sum(self.returns[-self.window:]) / self.window

    #: None, since the threshold is one for all sources
    num_sources = None

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode's return; ``True`` when the window mean is below the threshold
        (``source``, the settled source, and ``log_likelihood`` are not used)."""
        self.returns.append(float(episode_return))
        mean = self.window_mean
        return mean is not None and mean < self.threshold

    def reason(self) -> str:
        """Why the last decision was novel, in words."""
        return f"mean return {self.window_mean:.2f} of the last episodes < threshold " \
               f"{self.threshold:.2f}"

    def record(self) -> dict:
        """The threshold and its window (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": 0,
                "threshold": self.threshold}


def gaussian_quantile(quantile: float) -> float:
    """``Phi^{-1}(1 - quantile)``, the standard normal's upper ``quantile`` point (1.645 for 5%).

    Examples:
        >>> round(gaussian_quantile(0.05), 3)
        1.645
    """
    if not 0.0 < quantile < 0.5:
        raise ValueError(f"quantile must be in (0, 0.5), got {quantile}")
    return math.sqrt(2.0) * float(torch.special.erfinv(torch.tensor(1.0 - 2.0 * quantile,
                                                                     dtype=torch.float64)))


def settled_source(belief: torch.Tensor | None, policy_index: torch.Tensor) -> int:
    """The library entry an episode ended on: the belief's argmax at its last step (``belief``
    ``[L, n]``: the source whose policy the method reuses from then on), or, without a belief,
    the policy it acted with most (``policy_index`` ``[L]``).

    Examples:
        >>> settled_source(torch.tensor([[0.5, 0.5], [0.1, 0.9]]), torch.tensor([0, 1]))
        1
        >>> settled_source(None, torch.tensor([2, 2, 0]))
        2
    """
    if belief is not None and belief.numel():
        return int(belief[-1].argmax())
    return int(torch.as_tensor(policy_index).reshape(-1).mode().values)


def performance_detector(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                         seed: int = 0, gamma: float = 0.99, quantile: float = 0.05,
                         spread_fraction: float = 0.1, window: int = DEFAULT_WINDOW,
                         burn_in: int = 1) -> PerformanceNoveltyDetector:
    """:meth:`PerformanceNoveltyDetector.from_source_returns` of the library's sources: BPR's
    performance model (:func:`torchrl_bpr.experiments.performance_model`, ``episodes`` per source
    task and policy), its undiscounted returns' diagonal and mean table. Source tasks only."""
    perf = performance_model(domain, library, episodes=episodes, gamma=gamma, seed=seed)
    own = torch.stack([perf["returns"][j, j] for j in range(len(library))])
    detector = PerformanceNoveltyDetector.from_source_returns(
        own, perf["undiscounted_mean"], quantile=quantile, spread_fraction=spread_fraction,
        window=window, burn_in=burn_in)
    detector.derivation.update(performance_episodes=int(episodes),
                               performance_table=perf["undiscounted_mean"].tolist())
    return detector


def episode_log_likelihood(log_likelihood: torch.Tensor | None, source: int) -> float | None:
    """The mean per-step ``log P_source`` of an episode (nats per transition) from its
    ``[L, n]`` per-step log-likelihoods (``None`` without them).

    Examples:
        >>> episode_log_likelihood(torch.tensor([[-1.0, -9.0], [-3.0, -7.0]]), 1)
        -8.0
    """
    if log_likelihood is None:
        return None
    return float(torch.as_tensor(log_likelihood, dtype=torch.float64)[:, int(source)].mean())


class _ScoredFixedSelector(FixedSelector):
    """A :class:`~torchrl_bpr.baselines.FixedSelector` whose transitions the library's models
    score as it plays (a :class:`~torchrl_bpr.BeliefTransform` that only observes: the policy
    does not read its belief)."""

    def __init__(self, policies, likelihood, *, index):
        super().__init__(policies, index=index)
        self.likelihood = likelihood

    def make_transform(self) -> BeliefTransform:
        return BeliefTransform(self.likelihood)


def own_task_log_likelihoods(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                             seed: int = 0, sources: Sequence[int] | None = None) -> dict:
    """Each source policy j on its own task j, ``episodes`` episodes, its transitions scored by
    every model of the library (the per-step ``log P_i`` the belief would use).

    Returns ``{"log_likelihood": [s, episodes, n], "returns": [s, episodes]}`` for the
    ``s`` sources (default all): entry ``[j, e, i]`` is the mean per-step log-likelihood
    (nats per transition) of episode e of source j under model i. One env per episode (env
    ``e`` of source j seeded ``derive_seed(seed, "own-likelihood", j) + e``). Source tasks
    only.
    """
    sources = list(range(len(library))) if sources is None else [int(j) for j in sources]
    if int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes}")
    if not sources or any(not 0 <= j < len(library) for j in sources):
        raise ValueError(f"sources must be library indices in [0, {len(library)}), got "
                         f"{sources}")
    out = torch.zeros(len(sources), int(episodes), len(library), dtype=torch.float64)
    returns = torch.zeros(len(sources), int(episodes), dtype=torch.float64)
    for s, j in enumerate(sources):
        seed_j = derive_seed(seed, "own-likelihood", j)
        env = make_batched_env(domain, [dict(library.tasks[j].params)] * int(episodes),
                               seed=seed_j)
        selector = _ScoredFixedSelector(library.policies, library.likelihood(), index=j)
        with contextlib.closing(play_episodes(env, selector, 1, seed=seed_j,
                                              record_log_likelihood=True)) as loop:
            for finished in loop:
                for e in finished:
                    out[s, e.env] = e.log_likelihood.mean(0)
                    returns[s, e.env] = e.ret
    return {"log_likelihood": out, "returns": returns}


class PerformanceNoveltyDetector:
    """Flags a task as new when the reused source policy does clearly worse than at home.

    The test of the module docstring ("The performance test"): after ``burn_in`` episodes of a
    reuse phase, the mean return of the last ``window`` episodes is compared with the mean of
    their settled sources' bounds ``mean[j] - z * sqrt(std[j]^2 + spread^2)``.

    Args:
        mean: ``[n]`` mean undiscounted return of source policy j on its own task j.
        std: ``[n]`` its standard deviation over those episodes.

    Keyword Args:
        z: how many (floored) standard deviations below the mean the bound lies.
        spread: the floor of the spread, in return units (:meth:`from_source_returns`).
        window: k, episodes averaged per decision.
        burn_in: the first episodes of each reuse phase, not tested (the belief settles in them).
        derivation: how ``z`` and ``spread`` were set (recorded in ``results.json``).

    Examples:
        >>> d = PerformanceNoveltyDetector([-60.0, -40.0], [0.0, 0.0], z=2.0, spread=10.0)
        >>> d.bounds.tolist()
        [-80.0, -60.0]
        >>> [d.update(r, source=0) for r in (-500.0, -70.0, -90.0, -95.0)]
        [False, False, False, True]
    """

    kind = "performance"

    def __init__(self, mean, std, *, z: float, spread: float = 0.0,
                 window: int = DEFAULT_WINDOW, burn_in: int = 1,
                 derivation: dict | None = None):
        mean = torch.as_tensor(mean, dtype=torch.float64).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float64).reshape(-1)
        if mean.numel() == 0 or mean.shape != std.shape:
            raise ValueError(f"mean and std must be [n] with n >= 1 and the same n, got "
                             f"{tuple(mean.shape)} and {tuple(std.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()) or (std < 0).any():
            raise ValueError(f"mean and std must be finite, std >= 0: got {mean.tolist()}, "
                             f"{std.tolist()}")
        if not (math.isfinite(z) and z >= 0):
            raise ValueError(f"z must be a finite number >= 0, got {z}")
        if not (math.isfinite(spread) and spread >= 0):
            raise ValueError(f"spread must be a finite number >= 0, got {spread}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if int(burn_in) != burn_in or burn_in < 0:
            raise ValueError(f"burn_in must be a non-negative integer, got {burn_in}")
        self.mean, self.std = mean, std
        self.z, self.spread = float(z), float(spread)
        self.window, self.burn_in = int(window), int(burn_in)
        self.derivation = dict(derivation or {})
        self.returns: list[float] = []
        self.sources: list[int] = []

    @classmethod
    def from_source_returns(cls, own_returns, performance, *, quantile: float = 0.05,
                            spread_fraction: float = 0.1, window: int = DEFAULT_WINDOW,
                            burn_in: int = 1) -> PerformanceNoveltyDetector:
        """The detector of the library's own data (module docstring, "The performance test").

        Args:
            own_returns: ``[n, E]`` undiscounted return of source policy j in its own task j,
                E episodes each (the diagonal of BPR's performance model).
            performance: ``[n, n]`` mean undiscounted return of every source policy in every
                source task (BPR's performance model); sets ``spread``.

        Keyword Args:
            quantile: q, the share of own-task episodes allowed below the bound.
            spread_fraction: ``spread = spread_fraction * (max - min of performance)``
                (:func:`~torchrl_bpr.baselines.auto_eps_u`, BPR's eps_U of source data).
        """
        own = torch.as_tensor(own_returns, dtype=torch.float64)
        table = torch.as_tensor(performance, dtype=torch.float64)
        if own.ndim != 2 or own.shape[1] < 2:
            raise ValueError(f"own_returns must be [n_sources, episodes >= 2], got "
                             f"{tuple(own.shape)}")
        n = own.shape[0]
        if table.shape != (n, n):
            raise ValueError(f"performance must be [{n}, {n}] (source task x source policy), "
                             f"got {tuple(table.shape)}")
        if not (torch.isfinite(own).all() and torch.isfinite(table).all()):
            raise ValueError("own_returns and performance must be finite")
        spread = auto_eps_u(table, spread_fraction) if n > 1 else 0.0
        mean, std = own.mean(-1), own.std(-1, unbiased=False)
        scale = (std.square() + spread ** 2).sqrt().clamp_min(1e-12)[:, None]
        standardised = ((own - mean[:, None]) / scale).reshape(-1)
        z_empirical = -float(standardised.quantile(quantile))
        z_gaussian = gaussian_quantile(quantile)
        z = max(z_empirical, z_gaussian)
        derivation = {
            "quantile": float(quantile), "spread_fraction": float(spread_fraction),
            "source_episodes": int(own.shape[1]), "z_empirical": z_empirical,
            "z_gaussian": z_gaussian,
            "z_from": "empirical" if z_empirical >= z_gaussian else "gaussian",
            "how": (f"z = max(-q{quantile:g} of the sources' own-task returns standardised by "
                    "sqrt(std^2 + spread^2), Phi^-1(1 - q)); spread = "
                    f"{spread_fraction:g} x (max - min) of the source performance table; "
                    "source data only"),
        }
        return cls(mean, std, z=z, spread=spread, window=window, burn_in=burn_in,
                   derivation=derivation)

    @property
    def bounds(self) -> torch.Tensor:
        """``[n]`` per source: ``mean - z * sqrt(std^2 + spread^2)``."""
        return self.mean - self.z * (self.std.square() + self.spread ** 2).sqrt()

    def add_source(self, returns) -> None:
        """A new library entry's own-task returns (``[E]``, its policy in its task)."""
        r = torch.as_tensor(returns, dtype=torch.float64).reshape(-1)
        if r.numel() == 0 or not torch.isfinite(r).all():
            raise ValueError(f"returns must be finite numbers, got {returns}")
        self.mean = torch.cat([self.mean, r.mean()[None]])
        self.std = torch.cat([self.std, r.std(unbiased=False)[None]])

    def reset(self) -> None:
        """Forget the returns (a new reuse phase; its first ``burn_in`` are skipped again)."""
        self.returns, self.sources = [], []

    def _tested(self) -> tuple[list[float], list[int]]:
        r, s = self.returns[self.burn_in:], self.sources[self.burn_in:]
        return r[-self.window:], s[-self.window:]

    @property
    def window_mean(self) -> float | None:
        """Mean of the last ``window`` returns after the burn-in (``None`` before)."""
        r, _ = self._tested()
        return None if len(r) < self.window else sum(r) / self.window

    @property
    def threshold(self) -> float:
        """The bound of the current window (the mean of its sources' bounds); before the first
        decision, the lowest source bound (the weakest source, as ``U_min - margin``)."""
        _, s = self._tested()
        bounds = self.bounds
        if len(s) < self.window:
            return float(bounds.min())
        return float(bounds[torch.tensor(s)].mean())

    @property
    def num_sources(self) -> int:
        return self.mean.numel()

    reason = NoveltyDetector.reason

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode (its return and the source the belief settled on); ``True`` when
        the window mean after the burn-in is below its sources' mean bound (``log_likelihood``
        is not used)."""
        if source is None or not 0 <= int(source) < self.mean.numel():
            raise ValueError(f"source must be a library index in [0, {self.mean.numel()}), "
                             f"got {source!r}")
        self.returns.append(float(episode_return))
        self.sources.append(int(source))
        mean = self.window_mean
        return mean is not None and mean < self.threshold

    def record(self) -> dict:
        """The thresholds and how they were set (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "z": self.z, "spread": self.spread, "own_mean": self.mean.tolist(),
                "own_std": self.std.tolist(), "bounds": self.bounds.tolist(),
                **self.derivation}


def likelihood_detector(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                        seed: int = 0, quantile: float = 0.05,
                        margin_fraction: float = LIKELIHOOD_MARGIN_FRACTION,
                        window: int = DEFAULT_WINDOW, burn_in: int = 1
                        ) -> LikelihoodNoveltyDetector:
    """:meth:`LikelihoodNoveltyDetector.from_source_log_likelihoods` of the library's sources:
    each source policy in its own task, ``episodes`` episodes
    (:func:`own_task_log_likelihoods`). Source tasks only."""
    own = own_task_log_likelihoods(domain, library, episodes=episodes, seed=seed)
    n = len(library)
    statistic = torch.stack([own["log_likelihood"][j, :, j] for j in range(n)])
    table = own["log_likelihood"].mean(1)
    detector = LikelihoodNoveltyDetector.from_source_log_likelihoods(
        statistic, table, quantile=quantile, margin_fraction=margin_fraction, window=window,
        burn_in=burn_in)
    detector.derivation.update(likelihood_episodes=int(episodes),
                               log_likelihood_table=table.tolist())
    return detector


class LikelihoodNoveltyDetector:
    """Flags a task as new when the settled source's model explains its transitions clearly
    worse than it explains the source's own task.

    The observation model's evidence beside the return test (module docstring, "The likelihood
    test"): per episode, the mean per-step log-likelihood ``l_e`` (nats per transition) of its
    transitions under the model of the source the belief settled on, ``j_e``
    (:func:`episode_log_likelihood`, the numbers the belief's update used). After ``burn_in``
    episodes of a reuse phase, the mean of the last ``window`` of them is compared with the
    mean of their sources' bounds ``low[j] - margin``.

    Args:
        low: ``[n]`` per source j, the q-quantile of the statistic over windows of its own-task
            episodes (:meth:`from_source_log_likelihoods`).

    Keyword Args:
        margin: nats per transition below ``low`` that still count as known (the floor for
            deterministic sources, whose own-task statistic has no spread).
        window: k, episodes averaged per decision.
        burn_in: the first episodes of each reuse phase, not tested (the belief settles in them).
        derivation: how ``low`` and ``margin`` were set (recorded in ``results.json``).

    ``window_mean`` is the mean *return* of the tested window (the learning phase's bar starts
    from it); the test itself is on ``window_log_likelihood`` and ``threshold`` (nats per
    transition).

    Examples:
        >>> d = LikelihoodNoveltyDetector([1.0, 30.0], margin=2.0, window=2, burn_in=1)
        >>> d.bounds.tolist()
        [-1.0, 28.0]
        >>> [d.update(-50.0, source=0, log_likelihood=x) for x in (-90.0, 0.5, -0.5, -4.0)]
        [False, False, False, True]
        >>> d.window_log_likelihood, d.threshold
        (-2.25, -1.0)
        >>> d = LikelihoodNoveltyDetector.from_source_log_likelihoods(
        ...     [[1.0, 1.0, 1.0], [3.0, 3.0, 3.0]], [[1.0, -39.0], [-97.0, 3.0]], window=2)
        >>> d.low.tolist(), d.margin  # deterministic sources: half the nearest gap, 40
        ([1.0, 3.0], 20.0)
    """

    kind = "likelihood"

    def __init__(self, low, *, margin: float, window: int = DEFAULT_WINDOW, burn_in: int = 1,
                 derivation: dict | None = None):
        low = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
        if low.numel() == 0 or not torch.isfinite(low).all():
            raise ValueError(f"low must be [n] finite numbers with n >= 1, got {low.tolist()}")
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {margin}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if int(burn_in) != burn_in or burn_in < 0:
            raise ValueError(f"burn_in must be a non-negative integer, got {burn_in}")
        self.low, self.margin = low, float(margin)
        self.window, self.burn_in = int(window), int(burn_in)
        self.derivation = dict(derivation or {})
        self.returns: list[float] = []
        self.sources: list[int] = []
        self.log_likelihoods: list[float] = []

    @staticmethod
    def window_statistics(statistic: torch.Tensor, window: int) -> torch.Tensor:
        """``[n, E - window + 1]``: the means of ``window`` consecutive own-task episodes (the
        test's statistic as the sources' own tasks give it)."""
        return statistic.unfold(-1, int(window), 1).mean(-1)

    @classmethod
    def from_source_log_likelihoods(cls, own_log_likelihoods, table=None, *,
                                    quantile: float = 0.05,
                                    margin_fraction: float = LIKELIHOOD_MARGIN_FRACTION,
                                    window: int = DEFAULT_WINDOW, burn_in: int = 1
                                    ) -> LikelihoodNoveltyDetector:
        """The detector of the library's own data (module docstring, "The likelihood test").

        Args:
            own_log_likelihoods: ``[n, E]`` per source j, the mean per-step log-likelihood under
                model j of each of E episodes of policy j in its own task j (E >= ``window``).
            table: ``[n, n]`` entry ``[j, i]``: the mean of that statistic over the same
                episodes of source j under model i (its diagonal is ``own``'s mean); sets the
                margin. ``None`` (or one source): no margin.

        Keyword Args:
            quantile: q: ``low[j]`` is the q-quantile of source j's window means.
            margin_fraction: ``margin = margin_fraction * min_j gap_j``, ``gap_j`` how far
                source j's own episodes fall under the best model of another source
                (``table[j, j] - max_{i != j} table[j, i]``).

        Why the nearest other source: a known task moved to its nearest known neighbour costs
        its statistic ``gap_j``, the least drop that marks another task; the bound lies
        halfway down the smallest such drop (:data:`LIKELIHOOD_MARGIN_FRACTION`), so a target
        that the settled model explains closer to its own level than to a neighbour's is one
        the library knows. The table's full range would be set by the farthest pair of
        sources, whose models differ by 10^5 nats a step on CartPole.
        """
        own = torch.as_tensor(own_log_likelihoods, dtype=torch.float64)
        if own.ndim != 2 or own.shape[1] < max(2, int(window)):
            raise ValueError(f"own_log_likelihoods must be [n_sources, episodes >= max(2, "
                             f"window={window})], got {tuple(own.shape)}")
        n = own.shape[0]
        if not torch.isfinite(own).all():
            raise ValueError("own_log_likelihoods must be finite")
        if not 0.0 < quantile < 0.5:
            raise ValueError(f"quantile must be in (0, 0.5), got {quantile}")
        if not (math.isfinite(margin_fraction) and margin_fraction >= 0):
            raise ValueError(f"margin_fraction must be a finite number >= 0, got "
                             f"{margin_fraction}")
        gaps = None
        if table is not None:
            table = torch.as_tensor(table, dtype=torch.float64)
            if table.shape != (n, n) or not torch.isfinite(table).all():
                raise ValueError(f"table must be [{n}, {n}] finite numbers (source task x "
                                 f"model), got {tuple(table.shape)}")
            if n > 1:
                others = table.masked_fill(torch.eye(n, dtype=torch.bool), -math.inf)
                gaps = table.diagonal() - others.max(-1).values
        margin = 0.0 if gaps is None else max(0.0, margin_fraction * float(gaps.min()))
        windows = cls.window_statistics(own, window)
        low = windows.quantile(quantile, dim=-1)
        derivation = {
            "quantile": float(quantile), "margin_fraction": float(margin_fraction),
            "source_episodes": int(own.shape[1]), "own_mean": own.mean(-1).tolist(),
            "own_std": own.std(-1, unbiased=False).tolist(),
            "nearest_gaps": None if gaps is None else gaps.tolist(),
            "how": (f"bound = q{quantile:g} of the means of {int(window)} consecutive own-task "
                    "episodes of each source (mean per-step log-likelihood under its own model, "
                    f"nats per transition) - margin; margin = {margin_fraction:g} x the least "
                    "drop of a source's own episodes under another source's best model; "
                    "source data only"),
        }
        return cls(low, margin=margin, window=window, burn_in=burn_in, derivation=derivation)

    @property
    def num_sources(self) -> int:
        return self.low.numel()

    @property
    def bounds(self) -> torch.Tensor:
        """``[n]`` per source: ``low - margin`` (nats per transition)."""
        return self.low - self.margin

    def add_source(self, log_likelihoods) -> None:
        """A new library entry's own-task statistic (``[E]``: its policy in its task, under its
        model), its bound the q-quantile of its window means (``derivation["quantile"]``, or
        the lowest window mean without one) less the margin."""
        x = torch.as_tensor(log_likelihoods, dtype=torch.float64).reshape(-1)
        if x.numel() < self.window or not torch.isfinite(x).all():
            raise ValueError(f"log_likelihoods must be at least window={self.window} finite "
                             f"numbers, got {log_likelihoods}")
        windows = self.window_statistics(x[None], self.window)[0]
        q = self.derivation.get("quantile")
        low = windows.min() if q is None else windows.quantile(q)
        self.low = torch.cat([self.low, low[None]])

    def reset(self) -> None:
        """Forget the episodes (a new reuse phase; its first ``burn_in`` are skipped again)."""
        self.returns, self.sources, self.log_likelihoods = [], [], []

    def _tested(self) -> tuple[list[float], list[int], list[float]]:
        b, k = self.burn_in, self.window
        return (self.returns[b:][-k:], self.sources[b:][-k:], self.log_likelihoods[b:][-k:])

    @property
    def window_mean(self) -> float | None:
        """Mean return of the last ``window`` episodes after the burn-in (``None`` before)."""
        r, _, _ = self._tested()
        return None if len(r) < self.window else sum(r) / self.window

    @property
    def window_log_likelihood(self) -> float | None:
        """Mean of the tested window's per-episode log-likelihoods (``None`` before k)."""
        _, _, x = self._tested()
        return None if len(x) < self.window else sum(x) / self.window

    @property
    def threshold(self) -> float:
        """The bound of the current window (the mean of its sources' bounds, nats per
        transition); before the first decision, the lowest source bound."""
        _, s, _ = self._tested()
        bounds = self.bounds
        if len(s) < self.window:
            return float(bounds.min())
        return float(bounds[torch.tensor(s)].mean())

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode (its return, settled source and mean per-step log-likelihood
        under that source's model); ``True`` when the window's log-likelihood after the burn-in
        is below its sources' mean bound."""
        if source is None or not 0 <= int(source) < self.num_sources:
            raise ValueError(f"source must be a library index in [0, {self.num_sources}), "
                             f"got {source!r}")
        if log_likelihood is None or not math.isfinite(log_likelihood):
            raise ValueError("the likelihood test needs the episode's mean log-likelihood under "
                             f"its settled source's model, got {log_likelihood!r}")
        self.returns.append(float(episode_return))
        self.sources.append(int(source))
        self.log_likelihoods.append(float(log_likelihood))
        x = self.window_log_likelihood
        return x is not None and x < self.threshold

    def reason(self) -> str:
        """Why the last decision was novel, in words."""
        return (f"mean log-likelihood {self.window_log_likelihood:.2f} nats per transition of "
                f"the last episodes < bound {self.threshold:.2f}")

    def record(self) -> dict:
        """The bounds and how they were set (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "margin": self.margin, "low": self.low.tolist(), "bounds": self.bounds.tolist(),
                **self.derivation}


class CombinedNoveltyDetector:
    """The return test and the likelihood test together: novel when ``rule="either"`` of them
    says so (or ``"both"``).

    Its ``window_mean`` and ``threshold`` are the return test's (the learning phase's bar and
    stopping rule are in return units).

    Examples:
        >>> p = PerformanceNoveltyDetector([-60.0], [0.0], z=2.0, spread=10.0, burn_in=0)
        >>> l = LikelihoodNoveltyDetector([1.0], margin=2.0, burn_in=0)
        >>> d = CombinedNoveltyDetector(p, l)
        >>> [d.update(-61.0, source=0, log_likelihood=x) for x in (0.0, -8.0)]
        [False, True]
        >>> d.reason()
        'likelihood: mean log-likelihood -4.00 nats per transition of the last episodes < bound -1.00'
    """

    kind = "combined"

    def __init__(self, performance: PerformanceNoveltyDetector,
                 likelihood: LikelihoodNoveltyDetector, *, rule: str = "either"):
        if rule not in ("either", "both"):
            raise ValueError(f"rule must be 'either' or 'both', got {rule!r}")
        if (performance.window, performance.burn_in) != (likelihood.window, likelihood.burn_in):
            raise ValueError("the two tests must share window and burn_in, got "
                             f"{(performance.window, performance.burn_in)} and "
                             f"{(likelihood.window, likelihood.burn_in)}")
        if performance.mean.numel() != likelihood.num_sources:
            raise ValueError(f"the return test knows {performance.mean.numel()} sources, the "
                             f"likelihood test {likelihood.num_sources}")
        self.performance, self.likelihood, self.rule = performance, likelihood, rule
        self.window, self.burn_in = performance.window, performance.burn_in
        self._fired: tuple[bool, bool] = (False, False)

    @property
    def num_sources(self) -> int:
        return self.likelihood.num_sources

    @property
    def window_mean(self) -> float | None:
        return self.performance.window_mean

    @property
    def threshold(self) -> float:
        return self.performance.threshold

    def reset(self) -> None:
        self.performance.reset()
        self.likelihood.reset()
        self._fired = (False, False)

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Both tests on the episode; the rule of their decisions."""
        self._fired = (self.performance.update(episode_return, source=source),
                       self.likelihood.update(episode_return, source=source,
                                              log_likelihood=log_likelihood))
        return any(self._fired) if self.rule == "either" else all(self._fired)

    def reason(self) -> str:
        parts = [f"{d.kind}: {d.reason()}" for d, fired in
                 zip((self.performance, self.likelihood), self._fired) if fired]
        return "; ".join(parts)

    def record(self) -> dict:
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "rule": self.rule, "performance": self.performance.record(),
                "likelihood": self.likelihood.record()}


Detector = (NoveltyDetector | PerformanceNoveltyDetector | LikelihoodNoveltyDetector
            | CombinedNoveltyDetector)

#: ``ContinualConfig.novelty``'s tests
NOVELTY_TESTS = ("performance", "threshold", "likelihood", "combined")


def source_detector(domain: str, library: PolicyLibrary, config: ContinualConfig) -> Detector:
    """The novelty test of ``config.novelty`` whose bounds come from the library's sources
    (``"performance"``, ``"likelihood"`` or ``"combined"``), with ``config``'s window, burn-in,
    quantile, spread and episodes, seeded by ``derive_seed(config.seed, "novelty")``."""
    seed = derive_seed(config.seed, "novelty")
    if config.novelty not in ("performance", "likelihood", "combined"):
        raise ValueError(f"{config.novelty!r} is not a test of the sources' own data")
    performance = likelihood = None
    if config.novelty in ("performance", "combined"):
        performance = performance_detector(
            domain, library, episodes=config.novelty_episodes, seed=seed, gamma=config.gamma,
            quantile=config.novelty_quantile, spread_fraction=config.novelty_spread,
            window=config.window, burn_in=config.burn_in)
    if config.novelty in ("likelihood", "combined"):
        likelihood = likelihood_detector(
            domain, library, episodes=config.novelty_episodes, seed=seed,
            quantile=config.novelty_quantile, window=config.window, burn_in=config.burn_in)
    if config.novelty == "combined":
        return CombinedNoveltyDetector(performance, likelihood)
    return performance if likelihood is None else likelihood


# -- the learning phase's trainer ----------------------------------------------------------------
@dataclass
class LearnedPolicy:
    """What a learner returns: the new policy and how it was obtained.

    ``wall_seconds`` is the training wall time, summed over the runs that a resumed learning
    phase was split into (:attr:`torchrl_bpr.trainers.TrainResult.wall_seconds`), so that a
    continual run restarted from its checkpoints reports what its learning phases cost.
    """

    policy: Any
    policy_config: dict
    frames: int
    eval_return: float
    evaluation: dict = field(default_factory=dict)
    solved: bool | None = None
    wall_seconds: float = 0.0


@dataclass
class TrainerLearner:
    """Trains a new policy on a task with the project's trainers.

    ``config`` is a :class:`~torchrl_bpr.trainers.TD3Config` (continuous actions) or a
    :class:`~torchrl_bpr.trainers.DQNConfig` (CartPole); its ``seed`` is replaced by the one
    each call gets. With ``solved`` and ``max_frames``, training goes on in steps of
    ``extend_frames`` (default half of ``config.total_frames``) until the deterministic
    evaluation satisfies ``solved`` or ``max_frames`` is reached, as the source policies were
    trained (``recipes/train_sources.py``); it continues from the trainer's checkpoint (in
    ``out_dir``, or a temporary folder).

    Attributes:
        config: the trainer's hyperparameters.
        solved: ``evaluation dict -> bool`` (see :func:`evaluate_policy`), or ``None``.
        max_frames: the most frames to train for (default ``config.total_frames``).
        extend_frames: frames added per extension.
        eval_episodes: deterministic episodes of the evaluation.
        progress: the trainer's progress bar.
        keep_best: a policy that never satisfies the rule is its best-evaluated checkpoint,
            not its last (:func:`~torchrl_bpr.trainers.train_until_solved`).
        logger: the trainer's logger, a torchrl ``get_logger`` type (``"tensorboard"``,
            ``"wandb"``); ``None``: its CSV logger beside the checkpoints. It changes no result.
    """

    config: OffPolicyConfig
    solved: Callable[[dict], bool] | None = None
    max_frames: int | None = None
    extend_frames: int | None = None
    eval_episodes: int = 5
    progress: bool = False
    keep_best: bool = False
    logger: str | None = None

    @property
    def algo(self) -> str:
        return "dqn" if isinstance(self.config, DQNConfig) else "td3"

    def __call__(
        self,
        make_env: Callable[[], EnvBase],
        *,
        seed: int,
        out_dir: str | Path | None = None,
        beat: float | None = None,
    ) -> LearnedPolicy:
        """Train on ``make_env()``'s task with seed ``seed``; checkpoints go to ``out_dir``.

        ``beat``: training goes on (up to ``max_frames``) until the evaluation's mean return
        is above it as well as satisfying ``solved``, and a policy that never gets there is
        its best-evaluated checkpoint: a new entry must do better on its task than the
        library it joins (:meth:`ContinualAgent.learn` measures that return)."""
        config = dataclasses.replace(self.config, seed=int(seed))
        solved = self.solved if beat is None else functools.partial(
            _solves_and_beats, self.solved, float(beat))
        with contextlib.ExitStack() as stack:
            if out_dir is None:
                out_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="bpr-learn-"))
            result, evaluation = train_until_solved(
                make_env, config, solved=solved, max_frames=self.max_frames,
                extend_frames=self.extend_frames, eval_episodes=self.eval_episodes,
                eval_seed=derive_seed(seed, "evaluate"), out_dir=out_dir, progress=self.progress,
                keep_best=self.keep_best or beat is not None, logger=self.logger,
            )
        solved = evaluation["solved"]
        return LearnedPolicy(
            policy=result.policy, policy_config=result.policy_config, frames=result.frames,
            eval_return=float(evaluation["mean_return"]), evaluation=evaluation, solved=solved,
            wall_seconds=result.wall_seconds,
        )


def _takes_beat(learner: Callable) -> bool:
    """Whether ``learner`` accepts ``beat=`` (a plain ``(make_env, *, seed, out_dir)`` learner
    does not: it trains as it will, and the bar only decides whether its policy is kept)."""
    try:
        parameters = inspect.signature(learner).parameters
    except (TypeError, ValueError):
        return False
    return "beat" in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())


def _solves_and_beats(solved: Callable[[dict], bool] | None, bar: float,
                      evaluation: dict) -> bool:
    """:meth:`TrainerLearner.__call__`'s rule with ``beat``: above ``bar``, and ``solved``."""
    return evaluation["mean_return"] > bar and (solved is None or bool(solved(evaluation)))


# -- records -------------------------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """One reuse episode.

    Attributes:
        episode: index within the target (0-based).
        segment: the reuse phase it belongs to (0 before the first learning phase, 1 after...).
        library_size: tasks in the library during the episode.
        ret: undiscounted return.
        discounted: discounted return.
        length: steps.
        policy_index: ``[length]`` library policy acted with at each step.
        belief: ``[length, library_size]`` the belief after each step (``None`` without one).
        window_mean: the novelty detector's window mean after the episode (``None`` before k).
        log_likelihood: ``[length, library_size]`` each step's ``log P_j`` under every source
            model, as the belief's update computed it (``None`` without a belief).
    """

    episode: int
    segment: int
    library_size: int
    ret: float
    discounted: float
    length: int
    policy_index: torch.Tensor
    belief: torch.Tensor | None
    window_mean: float | None = None
    log_likelihood: torch.Tensor | None = None


@dataclass
class TargetRun:
    """Everything :meth:`ContinualAgent.run_target` did on one target task.

    Attributes:
        target_index: position of the target in the agent's sequence.
        params: the target task's parameters.
        episodes: the reuse episodes, in order.
        learning: one dict per learning phase (new entry, frames, evaluation, seconds).
        detected_after: reuse episodes played when the first learning phase started
            (``None``: the target was reused without learning).
        correct_source: the library entry the last reuse phase should identify: the new entry
            when one was learned, else the hindsight-best library policy on the target.
        identification_steps: steps of the last reuse phase until the belief's argmax is
            ``correct_source`` and stays there (NaN if it never settles there).
        library_size_before / library_size_after: library tasks at the start and at the end.
    """

    target_index: int
    params: dict
    episodes: list[EpisodeRecord] = field(default_factory=list)
    learning: list[dict] = field(default_factory=list)
    detected_after: int | None = None
    correct_source: int | None = None
    identification_steps: float = float("nan")
    library_size_before: int = 0
    library_size_after: int = 0
    seconds: float = 0.0

    @property
    def returns(self) -> torch.Tensor:
        """``[K]`` undiscounted return of each reuse episode."""
        return torch.tensor([e.ret for e in self.episodes], dtype=torch.float64)

    @property
    def learned(self) -> bool:
        """Whether a learning phase added an entry (a rejected one does not count)."""
        return any(x.get("learned", True) for x in self.learning)

    @property
    def rejected(self) -> int:
        """Learning phases whose policy was discarded (``ContinualAgent(admit_worse=False)``)."""
        return sum(bool(x.get("rejected")) for x in self.learning)

    @property
    def new_entry(self) -> int | None:
        """Library index of the last entry learned on this target (``None``: none)."""
        added = [x["index"] for x in self.learning if x.get("learned", True)]
        return added[-1] if added else None

    @property
    def settled_on(self) -> int | None:
        """The library entry the belief put most mass on at the last step (``None``: no
        belief was recorded)."""
        last = next((e for e in reversed(self.episodes) if e.belief is not None), None)
        return None if last is None or last.belief.numel() == 0 else int(last.belief[-1].argmax())

    def segment(self, index: int = -1) -> list[EpisodeRecord]:
        """The episodes of one reuse phase (default: the last)."""
        segments = sorted({e.segment for e in self.episodes})
        if not segments:
            return []
        return [e for e in self.episodes if e.segment == segments[index]]

    def summary(self) -> dict:
        """A JSON-friendly digest (no per-step logs)."""
        ident = self.identification_steps
        return {
            "target_index": self.target_index,
            "params": _jsonable(self.params),
            "returns": [e.ret for e in self.episodes],
            "segments": [e.segment for e in self.episodes],
            "library_sizes": [e.library_size for e in self.episodes],
            "window_means": [e.window_mean for e in self.episodes],
            "learned": self.learned,
            "rejected": self.rejected,
            "detected_after": self.detected_after,
            "learning": [_jsonable(x) for x in self.learning],
            "correct_source": self.correct_source,
            "identification_steps": None if math.isnan(ident) else ident,
            "settled_on": self.settled_on,
            "library_size_before": self.library_size_before,
            "library_size_after": self.library_size_after,
            "seconds": self.seconds,
        }


Learner = Callable[..., LearnedPolicy]


# -- the agent -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContinualConfig(Config):
    """Settings of :class:`ContinualAgent` (the paper's Algorithm 1 and its departures).

    Examples:
        >>> config = ContinualConfig(threshold=-316.0, window=3)
        >>> ContinualConfig.from_dict(config.to_dict()) == config
        True
        >>> config.to_dict()["max_learning_phases"]
        1
    """

    novelty: str | None = None
    """The novelty test, ``"performance"`` (:class:`PerformanceNoveltyDetector`, the reused
    source's own-task performance model), ``"threshold"`` (:class:`NoveltyDetector`,
    ``U_min - margin``), ``"likelihood"`` (:class:`LikelihoodNoveltyDetector`, the settled
    source's model on the target's transitions) or ``"combined"``
    (:class:`CombinedNoveltyDetector`: the performance or the likelihood test); ``None``:
    ``"threshold"`` when ``threshold`` or ``margin`` is given, else ``"performance"``."""
    threshold: float | None = None
    """``novelty="threshold"``'s threshold; ``None``: :func:`novelty_threshold` of the library's
    own-task returns (:func:`own_task_returns`) with ``margin``."""
    margin: float | None = None
    """How far below the worst own-task return the threshold lies, in return units; ``None``:
    :func:`default_margin` (``TaskFamily.novelty_margin``). Unused when ``threshold`` is given."""
    window: int = DEFAULT_WINDOW
    """k, the episodes whose mean return the :class:`NoveltyDetector` compares."""
    episodes: int = 10
    """K, the reuse episodes per target (:meth:`ContinualAgent.run`; the paper's 10)."""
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
    discarded (module docstring). A learner that reports a NaN ``eval_return`` (no evaluation)
    is always admitted."""
    gamma: float = 0.99
    """Discount of the recorded discounted returns."""
    seed: int = 0
    """Seeds every env, training run and sample collection (derived per target)."""
    belief_kwargs: dict = field(default_factory=dict)
    """More :class:`~torchrl_bpr.BeliefTransform` arguments (JSON values)."""
    threshold_episodes: int = 5
    """Episodes per policy of :func:`own_task_returns`, when the threshold is derived."""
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
    beat (the learning phase's bar, :meth:`ContinualAgent.learn`); 0: the window mean alone."""

    def __post_init__(self) -> None:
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
        # Plain Python values (as the agent held them before), and a copy of belief_kwargs:
        # the frozen config must not change through a dict its caller keeps.
        normal = dict(
            threshold=None if self.threshold is None else float(self.threshold),
            margin=None if self.margin is None else float(self.margin),
            window=int(self.window), episodes=int(self.episodes), samples=int(self.samples),
            model_samples=None if self.model_samples is None else int(self.model_samples),
            exploration_sigma=float(self.exploration_sigma),
            max_learning_phases=int(self.max_learning_phases), admit_worse=bool(self.admit_worse),
            gamma=float(self.gamma), seed=int(self.seed), belief_kwargs=dict(self.belief_kwargs),
            threshold_episodes=int(self.threshold_episodes),
            hindsight_episodes=int(self.hindsight_episodes), novelty=novelty,
            burn_in=int(self.burn_in), novelty_quantile=float(self.novelty_quantile),
            novelty_spread=float(self.novelty_spread),
            novelty_episodes=int(self.novelty_episodes), beat_episodes=int(self.beat_episodes),
        )
        for name, value in normal.items():
            object.__setattr__(self, name, value)


def _setting(name: str) -> property:
    """A read-only attribute of the agent that reads its config (``agent.gamma``)."""
    return property(lambda self: getattr(self._config, name), doc=f"``config().{name}``")


class ContinualAgent:
    """Reuse the library on each target, learn and add a new entry when the target is unknown.

    See the module docstring for the loop. The library is expanded **in place** (load a fresh
    copy per independent run).

    Args:
        domain: the task family (:mod:`torchrl_bpr.envs`).
        library: the :class:`~torchrl_bpr.PolicyLibrary` to reuse and grow.
        learner: ``learner(make_env, *, seed, out_dir) -> LearnedPolicy`` (a
            :class:`TrainerLearner`, or any callable with that signature).

    Keyword Args:
        config: the settings (:class:`ContinualConfig`). Its fields are also accepted as
            keywords instead (``window=3``), which build it.
        library_dir: where the library is saved after every expansion (``None``: not saved).
        work_dir: trainer checkpoints (``work_dir/learn-<target>-<m>``; ``None``: none kept).
        logger: a torchrl :class:`~torchrl.record.loggers.Logger`; ``None``: a
            :class:`~torchrl.record.loggers.CSVLogger` in ``log_dir`` if given.
        log_dir: folder of the default CSV logger and of ``events.jsonl``.
        progress: called with a line of text at each event (the recipe prints it).
    """

    def __init__(
        self,
        domain: str,
        library: PolicyLibrary,
        learner: Learner,
        *,
        config: ContinualConfig | None = None,
        library_dir: str | Path | None = None,
        work_dir: str | Path | None = None,
        logger: Logger | None = None,
        log_dir: str | Path | None = None,
        progress: Callable[[str], Any] | None = None,
        detector: Detector | None = None,
        **settings,
    ):
        config = ContinualConfig.resolve(config, settings)
        envs.get_domain(domain)  # a clear error for an unknown domain
        if len(library) == 0:
            raise ValueError("the continual agent needs a library with at least one task")
        if library.domain not in (None, domain):
            raise ValueError(f"the library is a {library.domain!r} library, not {domain!r}")
        self.domain = domain
        self.library = library
        self.learner = learner
        self.own_returns: torch.Tensor | None = None
        if detector is not None:  # built once for several agents (a copy: it grows)
            if detector.kind != config.novelty or detector.window != config.window:
                raise ValueError(f"the detector is a {detector.kind!r} one with window "
                                 f"{detector.window}, the config asks for {config.novelty!r} "
                                 f"with window {config.window}")
            if detector.num_sources not in (None, len(library)):
                raise ValueError(f"the detector knows {detector.num_sources} sources, the "
                                 f"library has {len(library)}")
            self.detector = copy.deepcopy(detector)
            self.detector.reset()
            self._config = (config if config.novelty != "threshold" else dataclasses.replace(
                config, threshold=self.detector.threshold))
        elif config.novelty == "threshold":
            threshold, margin = config.threshold, config.margin
            if threshold is None:
                self.own_returns = own_task_returns(
                    domain, library, episodes=config.threshold_episodes,
                    seed=derive_seed(config.seed, "threshold"))
                margin = default_margin(domain, self.own_returns, margin)
                threshold = novelty_threshold(self.own_returns, margin)
            self.detector = NoveltyDetector(threshold, config.window)
            # The config as the agent runs it: the derived threshold and margin filled in.
            self._config = dataclasses.replace(config, threshold=self.detector.threshold,
                                               margin=margin)
        else:
            self.detector = source_detector(domain, library, config)
            self._config = config
        self.library_dir = None if library_dir is None else Path(library_dir)
        self.work_dir = None if work_dir is None else Path(work_dir)
        self.log_dir = None if log_dir is None else Path(log_dir)
        if logger is None and self.log_dir is not None:
            logger = CSVLogger(exp_name="continual", log_dir=str(self.log_dir), video_format="pt")
        self.logger = logger
        self.say = progress or (lambda _msg: None)
        self.events: list[dict] = []
        self.runs: list[TargetRun] = []
        self.episode_count = 0  # reuse episodes over all targets: the loggers' step
        self._phases = 0  # learning phases so far (admitted or not): seeds, work dirs, names
        if self.logger is not None:  # flat scalars and strings: what every logger accepts
            self.logger.log_hparams({
                k: v if isinstance(v, (int, float, str, bool)) else json.dumps(_jsonable(v))
                for k, v in self.hparams().items()})

    @property
    def threshold(self) -> float:
        return self.detector.threshold

    @property
    def window(self) -> int:
        return self.detector.window

    margin = _setting("margin")
    samples = _setting("samples")
    model_samples = _setting("model_samples")
    exploration_sigma = _setting("exploration_sigma")
    max_learning_phases = _setting("max_learning_phases")
    admit_worse = _setting("admit_worse")
    gamma = _setting("gamma")
    seed = _setting("seed")
    belief_kwargs = _setting("belief_kwargs")
    hindsight_episodes = _setting("hindsight_episodes")

    def config(self) -> ContinualConfig:
        """The settings as the agent runs them (the threshold and margin it derived filled in):
        ``ContinualAgent(domain, library, learner, config=agent.config())`` runs the same."""
        return self._config

    def hparams(self) -> dict:
        """:meth:`config` as a dict, with the domain, the library and the learner (JSON-friendly;
        what the logger records)."""
        learner_cfg = getattr(self.learner, "config", None)
        return {
            "domain": self.domain, **self._config.to_dict(),
            "library_tasks": len(self.library),
            "own_task_returns": None if self.own_returns is None else self.own_returns.tolist(),
            "novelty_detector": self.detector.record(),
            "learner": type(self.learner).__name__,
            "learner_config": learner_cfg.to_dict() if hasattr(learner_cfg, "to_dict") else None,
        }

    # -- the loop ------------------------------------------------------------------------
    def run(self, targets: Sequence[dict], episodes: int | None = None) -> list[TargetRun]:
        """:meth:`run_target` on each target in turn, the library growing along the way
        (``episodes``: default ``config().episodes``)."""
        start = len(self.runs)
        info = envs.get_domain(self.domain)
        targets = [info.check_task(dict(t)) for t in targets]  # all of them, before the first runs
        return [self.run_target(t, episodes, target_index=start + i) for i, t in enumerate(targets)]

    def run_target(self, task: dict, episodes: int | None = None, *,
                   target_index: int | None = None) -> TargetRun:
        """Play ``episodes`` (default ``config().episodes``) reuse episodes on ``task``, with a
        learning phase if it is unknown."""
        episodes = self._config.episodes if episodes is None else episodes
        if episodes < 1:
            raise ValueError(f"episodes must be positive, got {episodes}")
        i = len(self.runs) if target_index is None else int(target_index)
        t0 = time.perf_counter()
        run = TargetRun(target_index=i, params=dict(task), library_size_before=len(self.library))
        self._event("target_start", target=i, params=_jsonable(task),
                    library_size=len(self.library))
        segment = 0
        while len(run.episodes) < episodes:
            self.detector.reset()
            novel = False
            selector = BeliefSelector(self.library, **self.belief_kwargs)
            seed = derive_seed(self.seed, "reuse", i, segment)
            self._event("reuse_phase", target=i, segment=segment, library_size=len(self.library),
                        episode=len(run.episodes))
            with contextlib.closing(self._play(task, selector, seed=seed,
                                               max_episodes=episodes - len(run.episodes))) as eps:
                for ret, disc, length, index, belief, log_lik in eps:
                    source = settled_source(belief, index)
                    flagged = self.detector.update(
                        ret, source=source, log_likelihood=episode_log_likelihood(log_lik, source))
                    record = EpisodeRecord(
                        episode=len(run.episodes), segment=segment, library_size=len(self.library),
                        ret=ret, discounted=disc, length=length, policy_index=index,
                        belief=belief, window_mean=self.detector.window_mean,
                        log_likelihood=log_lik)
                    run.episodes.append(record)
                    self._log_episode(i, record)
                    if flagged and len(run.learning) < self.max_learning_phases:
                        novel = True
                        break
            if not novel:
                break
            if run.detected_after is None:
                run.detected_after = len(run.episodes)
            self._event("phase_switch", to="learning", target=i, episode=len(run.episodes),
                        window_mean=self.detector.window_mean, threshold=self.threshold,
                        reason=self.detector.reason())
            run.learning.append(self.learn(task, target_index=i,
                                           window_mean=self.detector.window_mean,
                                           detected_after=len(run.episodes)))
            self._event("phase_switch", to="reuse", target=i, episode=len(run.episodes),
                        library_size=len(self.library))
            segment += 1
        self._finish(run, task)
        run.library_size_after = len(self.library)
        run.seconds = time.perf_counter() - t0
        self.runs.append(run)
        self._event("target_end", target=i, learned=run.learned,
                    final_return=run.episodes[-1].ret, library_size=len(self.library),
                    identification_steps=run.summary()["identification_steps"])
        return run

    def library_best(self, task: dict, *, target_index: int, phase: int = 0
                     ) -> tuple[float, int] | None:
        """``(mean return, policy index)`` of the library policy that does best on ``task``
        over ``beat_episodes`` episodes each (seeded by target and phase); ``None`` with
        ``beat_episodes=0``."""
        episodes = self._config.beat_episodes
        if episodes == 0:
            return None
        returns = evaluate_policies(self.domain, [dict(task)], self.library, episodes=episodes,
                                    gamma=self.gamma,
                                    seed=derive_seed(self.seed, "beat", target_index, phase)
                                    )["returns"][0].mean(-1)  # [n policies]
        best = int(returns.argmax())
        return float(returns[best]), best

    def learn(self, task: dict, *, target_index: int, window_mean: float | None = None,
              detected_after: int | None = None) -> dict:
        """The learning phase on ``task``: measure the bar, train, collect, fit, expand, save.
        Returns its record.

        The bar is the higher of ``window_mean`` and :meth:`library_best`. The learner trains
        until its policy beats it (when the learner takes ``beat``, as :class:`TrainerLearner`
        does); a policy that does not is discarded unless ``admit_worse`` (the record then has
        ``"learned": False, "rejected": True`` and no ``index``).
        """
        t0 = time.perf_counter()
        m = self._phases
        self._phases += 1
        make_env = functools.partial(envs.make, self.domain, **task)
        out_dir = None if self.work_dir is None else self.work_dir / f"learn-{target_index}-{m}"
        best = self.library_best(task, target_index=target_index, phase=m)
        candidates = [v for v in (window_mean, None if best is None else best[0]) if v is not None]
        bar = max(candidates) if candidates else None
        kwargs = {} if bar is None or not _takes_beat(self.learner) else {"beat": bar}
        learned = self.learner(make_env, seed=derive_seed(self.seed, "learn", target_index, m),
                               out_dir=out_dir, **kwargs)
        t_train = time.perf_counter() - t0
        info = {
            "learned": True, "target_index": target_index, "detected_after": detected_after,
            "window_mean": window_mean, "threshold": self.threshold,
            "library_best_return": None if best is None else best[0],
            "library_best_policy": None if best is None else best[1],
            "bar": bar, "beats_bar": None if bar is None else bool(learned.eval_return > bar),
            "frames": learned.frames,
            "trained_frames": learned.evaluation.get("trained_frames", learned.frames),
            "eval_return": learned.eval_return,
            "solved": learned.solved, "train_wall_seconds": round(learned.wall_seconds, 2),
        }
        if (not self.admit_worse and bar is not None
                and learned.eval_return <= bar):  # False for a NaN eval_return
            record = {**info, "learned": False, "rejected": True, "name": None, "index": None,
                      "library_size": len(self.library), "seconds": time.perf_counter() - t0,
                      "train_seconds": t_train, "saved_to": None,
                      "evaluation": learned.evaluation}
            self._event("rejected_entry", target=target_index,
                        **{k: v for k, v in record.items() if k != "evaluation"})
            if self.logger is not None:
                self.logger.log_scalar("continual/rejected_policy_eval_return",
                                       learned.eval_return, step=self.episode_count)
            return record
        data = collect_mixed_transitions(
            make_env, [*self.library.policies, learned.policy], self.samples,
            exploration_sigma=self.exploration_sigma,
            seed=derive_seed(self.seed, "samples", target_index, m))
        fit_on = data if self.model_samples is None else data[: self.model_samples]
        model = self.library.fit_model(fit_on)
        name = self._new_name(m)
        info.update(samples=self.samples, model_samples=int(fit_on.shape[0]))
        entry: SourceTask = self.library.expand(
            name, dict(task), learned.policy, learned.policy_config, data, model=model,
            info=_jsonable(info))
        index = len(self.library) - 1
        self._grow_detector(task, index, target_index=target_index, phase=m)
        saved = None
        if self.library_dir is not None:
            saved = str(self.library.save(self.library_dir))
        record = {**info, "name": entry.name, "index": index, "library_size": len(self.library),
                  "seconds": time.perf_counter() - t0, "train_seconds": t_train,
                  "saved_to": saved, "evaluation": learned.evaluation}
        self._event("new_entry", target=target_index,
                    **{k: v for k, v in record.items() if k != "evaluation"})
        if self.logger is not None:
            step = self.episode_count
            self.logger.log_scalar("continual/learning_phase", float(target_index), step=step)
            self.logger.log_scalar("continual/new_entry", float(index), step=step)
            self.logger.log_scalar("continual/new_policy_eval_return", learned.eval_return,
                                   step=step)
            self.logger.log_scalar("continual/learning_frames", float(learned.frames), step=step)
            self.logger.log_scalar("continual/learning_seconds", record["seconds"], step=step)
        return record

    # -- internals -----------------------------------------------------------------------
    def _grow_detector(self, task: dict, index: int, *, target_index: int, phase: int) -> None:
        """The new entry's own-task statistics, for the tests whose bounds are per source: its
        policy's returns in its task (the return test), and its episodes there under its model
        (the likelihood test)."""
        detector = self.detector
        parts = ((detector.performance, detector.likelihood)
                 if isinstance(detector, CombinedNoveltyDetector) else (detector,))
        for part in parts:
            if isinstance(part, PerformanceNoveltyDetector):
                own = evaluate_policies(self.domain, [dict(task)], [self.library.policies[index]],
                                        episodes=self._config.novelty_episodes,
                                        seed=derive_seed(self.seed, "novelty", target_index, phase))
                part.add_source(own["returns"][0, 0])
            elif isinstance(part, LikelihoodNoveltyDetector):
                own = own_task_log_likelihoods(
                    self.domain, self.library, episodes=self._config.novelty_episodes,
                    seed=derive_seed(self.seed, "novelty-likelihood", target_index, phase),
                    sources=[index])
                part.add_source(own["log_likelihood"][0, :, index])

    def _play(self, task: dict, selector: ReuseSelector, *, seed: int, max_episodes: int
              ) -> Iterator[tuple]:
        """Episodes of ``selector`` on ``task`` (:func:`~torchrl_bpr.rollout.play_episodes`,
        one env), one at a time.

        Yields ``(return, discounted return, length, policy_index [L], belief [L, n],
        log-likelihood [L, n])`` after each episode (the last two ``None`` without a belief):
        the per-step log-likelihoods are those the belief's update computed. The belief
        transform keeps the belief across episode ends.
        """
        env = make_batched_env(self.domain, [dict(task)], seed=seed)
        loop = play_episodes(env, selector, max_episodes, gamma=self.gamma, seed=seed,
                             max_iterations=1_000_000,
                             record_log_likelihood=isinstance(selector, BeliefSelector))
        with contextlib.closing(loop):
            for finished in loop:
                for e in finished:
                    yield (e.ret, e.discounted, e.length, e.policy_index, e.belief,
                           e.log_likelihood)

    def _finish(self, run: TargetRun, task: dict) -> None:
        """The correct source of the last reuse phase and its identification steps."""
        if run.new_entry is not None:
            correct = run.new_entry
        elif self.hindsight_episodes > 0:
            returns = evaluate_policies(self.domain, [dict(task)], self.library,
                                        episodes=self.hindsight_episodes,
                                        seed=derive_seed(self.seed, "hindsight", run.target_index)
                                        )["returns"]
            correct = int(returns.mean(-1).argmax(-1)[0])
        else:
            return
        run.correct_source = int(correct)
        last = run.segment(-1)
        beliefs = [e.belief for e in last if e.belief is not None]
        if not beliefs or beliefs[0].shape[-1] <= correct:
            return
        belief = torch.cat(beliefs)[None]
        steps = identification_steps(belief, torch.ones(belief.shape[:2], dtype=torch.bool),
                                     torch.tensor([correct]))
        run.identification_steps = float(steps[0])

    def _new_name(self, k: int) -> str:
        prefix = envs.get_domain(self.domain).name  # the family's name, not a module:ATTR spec
        while f"{prefix}-learned-{k}" in self.library.names:
            k += 1
        return f"{prefix}-learned-{k}"

    def _log_episode(self, target_index: int, record: EpisodeRecord) -> None:
        self.episode_count += 1
        if self.logger is None:
            return
        step = self.episode_count
        scalars = {
            "continual/return": record.ret, "continual/discounted_return": record.discounted,
            "continual/length": record.length, "continual/library_size": record.library_size,
            "continual/target": target_index, "continual/segment": record.segment,
            "continual/threshold": self.threshold,
        }
        if record.window_mean is not None:
            scalars["continual/window_mean"] = record.window_mean
        for name, value in scalars.items():
            self.logger.log_scalar(name, float(value), step=step)

    def _event(self, kind: str, **data) -> None:
        event = {"event": kind, "episode_count": self.episode_count, "time": time.time(),
                 **_jsonable(data)}
        self.events.append(event)
        line = json.dumps(event, allow_nan=False, default=str)
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            with open(self.log_dir / "events.jsonl", "a") as f:
                f.write(line + "\n")
        experiment = getattr(self.logger, "experiment", None) if self.logger is not None else None
        if kind in _LIBRARY_EVENTS and hasattr(experiment, "add_text"):
            experiment.add_text("continual_events", line + "\n", global_step=len(self.events))
        if kind in (*_LIBRARY_EVENTS, "target_end"):
            self.say(_describe(event))


#: the events that the TensorBoard text log gets and the progress line reports
_LIBRARY_EVENTS = ("phase_switch", "new_entry", "rejected_entry")


def _describe(event: dict) -> str:
    kind, t = event["event"], event.get("target")
    if kind == "phase_switch" and event["to"] == "learning":
        return f"[target {t}] episode {event['episode']}: {event['reason']}: learning phase"
    if kind == "phase_switch":
        return f"[target {t}] back to reuse with {event['library_size']} library tasks"
    if kind == "new_entry":
        saved = f", saved to {event['saved_to']}" if event.get("saved_to") else ""
        return (f"[target {t}] new entry {event['name']} (index {event['index']}): "
                f"{event['frames']} frames, eval return {_number(event['eval_return'])} "
                f"(the library's best on this target: {_number(event['bar'])}), "
                f"{event['train_wall_seconds']:.1f}s of training{saved}")
    if kind == "rejected_entry":
        return (f"[target {t}] new policy discarded: eval return {event['eval_return']:.2f} "
                f"does not beat the library's {_number(event['bar'])} on this target "
                f"({event['frames']} frames, {event['train_wall_seconds']:.1f}s of training)")
    return (f"[target {t}] done: learned {event['learned']}, final return "
            f"{event['final_return']:.2f}, identification steps {event['identification_steps']}")


def _number(value) -> str:
    """A logged float (``None`` where it was NaN: :func:`_jsonable`)."""
    return "nan" if value is None else f"{value:.2f}"


def _jsonable(obj):
    """Tuples to lists, tensors to numbers or lists, NaN/inf to None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj
