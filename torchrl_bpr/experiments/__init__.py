"""The experiments: run every reuse method on the target tasks of a domain, and write the results.

- :func:`make_batched_env`, :func:`run_episodes`, :func:`evaluate_policies` (from
  :mod:`torchrl_bpr.rollout`): many tasks in one torchrl env, and K episodes of one method on
  every env in a torchrl ``Collector``.
- :func:`reuse_experiment` / :func:`summarise` (:mod:`.reuse`): the paper's protocol over all
  methods, and the ``methods`` block of ``results.json``; :class:`ReuseProtocol`
  (:mod:`.protocol_config`): its settings, beside "ours"'s :class:`~torchrl_bpr.BeliefConfig`.
- :func:`sample_size_experiment` (:mod:`.sample_size`): the protocol once per sample size of the
  observation model; :func:`run_observation_model` (:mod:`.observation_model`): a run's model.
- :mod:`.units`: the independent units a run is cut into, which an executor runs anywhere;
  :mod:`.protocol`: the names above, where they were imported from before.
- :mod:`.continual_trials`: the continual-learning experiment; :mod:`.results`: the results
  files; :mod:`.plots`: the figures; :mod:`.stats`: the statistics over trials;
  :mod:`.cli`: the recipes' flags; :mod:`.trial_store`: finished trials on disk;
  :mod:`.benchmark_record`: the benchmarks' JSON files.
- :func:`toy_library` (from :mod:`torchrl_bpr.testing`): a hand-made nav2d library for tests
  and smoke runs.
"""

from __future__ import annotations

from ..baselines import performance_model
from ..rollout import (
    EpisodeLog,
    evaluate_policies,
    identification_steps,
    make_batched_env,
    run_episodes,
)
from ..testing.toy import goal_policy, goal_policy_config, toy_library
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
from .stats import compare_runs, selection_rates, summarise_returns
from .units import METHODS, make_selector

__all__ = [
    "METHODS",
    "EpisodeLog",
    "ReuseProtocol",
    "ReuseRun",
    "compare_runs",
    "evaluate_policies",
    "identification_steps",
    "make_selector",
    "nearest_source",
    "performance_model",
    "RUN_MODELS",
    "refit_likelihood",
    "reuse_experiment",
    "run_info",
    "run_observation_model",
    "sample_size_experiment",
    "source_identification",
    "selection_rates",
    "summarise",
    "summarise_returns",
    "goal_policy",
    "goal_policy_config",
    "make_batched_env",
    "run_episodes",
    "toy_library",
]
