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

The novelty tests (step 2), each in its module with its derivation from the sources' own data:
the performance test (:mod:`torchrl_bpr.continual.performance`, the default: the reused
source's return against its own-task returns), the likelihood test
(:mod:`torchrl_bpr.continual.likelihood`: the settled source's model on the target's
transitions), their combination (:mod:`torchrl_bpr.continual.novelty`) and the threshold test
with the choice of the window k (:mod:`torchrl_bpr.continual.threshold`). The learner is in
:mod:`torchrl_bpr.continual.learner`, the settings in :mod:`torchrl_bpr.continual.config`, the
records in :mod:`torchrl_bpr.continual.records` and the loop in
:mod:`torchrl_bpr.continual.agent`.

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

import logging

from ..trainers import evaluate_policy
from .agent import ContinualAgent
from .config import NOVELTY_TESTS, ContinualConfig
from .learner import LearnedPolicy, Learner, TrainerLearner
from .likelihood import (
    LIKELIHOOD_MARGIN_FRACTION,
    LikelihoodNoveltyDetector,
    episode_log_likelihood,
    likelihood_detector,
    own_task_log_likelihoods,
)
from .novelty import CombinedNoveltyDetector, Detector, settled_source, source_detector
from .performance import PerformanceNoveltyDetector, gaussian_quantile, performance_detector
from .records import EpisodeRecord, TargetRun
from .threshold import (
    DEFAULT_WINDOW,
    NoveltyDetector,
    default_margin,
    novelty_threshold,
    own_task_returns,
)

__all__ = [
    "DEFAULT_WINDOW",
    "LIKELIHOOD_MARGIN_FRACTION",
    "ContinualAgent",
    "CombinedNoveltyDetector",
    "ContinualConfig",
    "Detector",
    "EpisodeRecord",
    "LearnedPolicy",
    "Learner",
    "LikelihoodNoveltyDetector",
    "NOVELTY_TESTS",
    "NoveltyDetector",
    "PerformanceNoveltyDetector",
    "TargetRun",
    "TrainerLearner",
    "default_margin",
    "episode_log_likelihood",
    "gaussian_quantile",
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
