"""torchrl-bpr: Efficient Bayesian Policy Reuse with a Scalable Observation Model, in TorchRL.

The pieces (see ``docs/concepts.md``):

- :mod:`torchrl_bpr.likelihoods`: the observation model, ``log P_j(y | x)`` for all source tasks.
- :class:`BeliefTransform`: the belief over source tasks, a torchrl ``Transform``; its settings
  (prior, evidence cap, floor, ...) are a :class:`BeliefConfig`.
- :class:`BPRActorSelector`: acts with the policy of the most probable source task.
- :class:`PolicyLibrary`: the source tasks, their policies and models; save, load, expand.
- :mod:`torchrl_bpr.presets`: task families as data (:class:`TaskFamily`); the five built-ins
  and :func:`register_domain` for your own.
- :mod:`torchrl_bpr.envs`: the paper's task families as envs (imported on first use).
"""

from __future__ import annotations

import importlib

from .belief import BeliefConfig, BeliefTransform, TransformOrderWarning, bayes_update
from .library import PolicyLibrary, SourceTask
from .likelihoods import (
    GPConfig,
    GPTransitionLikelihood,
    MLPConfig,
    MLPTransitionLikelihood,
    TransitionLikelihood,
    TransitionSignal,
)
from .policies import make_policy
from .presets import SourceTraining, TaskFamily, register_domain
from .selector import BPRActorSelector

__version__ = "0.1.0"

__all__ = [
    "BPRActorSelector",
    "BeliefConfig",
    "BeliefTransform",
    "GPConfig",
    "GPTransitionLikelihood",
    "MLPConfig",
    "MLPTransitionLikelihood",
    "PolicyLibrary",
    "SourceTask",
    "SourceTraining",
    "TaskFamily",
    "TransformOrderWarning",
    "TransitionLikelihood",
    "TransitionSignal",
    "bayes_update",
    "make_policy",
    "register_domain",
]

_LAZY = ("envs", "trainers", "baselines", "experiments", "harness", "continual", "sources", "zoo",
         "rollout", "executor", "testing")


def __getattr__(name):
    # The env families pull in MuJoCo and Box2D: import them only when asked for.
    if name in _LAZY:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
