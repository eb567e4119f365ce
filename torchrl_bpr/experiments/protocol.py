"""The paper's protocols, by the names they have always been imported under.

They live in modules of their own now:

- :mod:`~torchrl_bpr.experiments.reuse`: :func:`reuse_experiment`, every method on the target
  tasks (K episodes, T trials), and :func:`summarise`, :func:`run_info`,
  :func:`nearest_source`, :func:`source_identification`;
- :mod:`~torchrl_bpr.experiments.sample_size`: :func:`sample_size_experiment`, the reuse
  protocol once per sample size of the observation model;
- :mod:`~torchrl_bpr.experiments.protocol_config`: :class:`ReuseProtocol`, the settings of a
  run (beside "ours"'s :class:`~torchrl_bpr.BeliefConfig`);
- :mod:`~torchrl_bpr.experiments.units`: the independent units an executor runs
  (:class:`ReuseUnit`, :func:`run_reuse_unit`) and each method's selector;
- :mod:`~torchrl_bpr.experiments.observation_model`: the observation model of a run
  (:func:`run_observation_model`, :func:`refit_likelihood`).

Examples:
    >>> from torchrl_bpr.experiments import reuse_experiment, summarise, toy_library
    >>> lib = toy_library(samples=60)
    >>> run = reuse_experiment("nav2d", lib, [{"goal": (10.5, 10.0)}, {"goal": (-7.0, -7.5)}],
    ...                        episodes=2, trials=2, bpr_model_episodes=2, oracle_episodes=1)
    >>> sorted(summarise(run)), run.correct_source.tolist()
    (['bpr', 'ops_drl', 'oracle', 'ours', 'pr_drl'], [0, 2])
"""

from __future__ import annotations

from ..baselines import performance_model
from ..rollout import evaluate_policies
from .observation_model import RUN_MODELS, refit_likelihood, run_observation_model
from .protocol_config import ReuseProtocol
from .reuse import (
    ReuseRun,
    nearest_source,
    reuse_experiment,
    run_info,
    source_identification,
    summarise,
)
from .sample_size import sample_size_experiment
from .units import METHODS, ReuseUnit, ReuseUnitResult, make_selector, run_reuse_unit

__all__ = [
    "METHODS",
    "ReuseProtocol",
    "ReuseRun",
    "evaluate_policies",
    "make_selector",
    "nearest_source",
    "performance_model",
    "RUN_MODELS",
    "ReuseUnit",
    "ReuseUnitResult",
    "refit_likelihood",
    "reuse_experiment",
    "run_reuse_unit",
    "run_info",
    "run_observation_model",
    "sample_size_experiment",
    "source_identification",
    "summarise",
]
