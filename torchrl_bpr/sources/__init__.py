"""Training a family's policies from its :class:`~torchrl_bpr.presets.SourceTraining`: the source
policies of ``recipes/train_sources.py`` and the new policies of ``recipes/continual.py``'s
learning phases (and its scratch baseline) come from the same pieces.

- :func:`transition_signal`: what the family's observation models predict, from what.
- :func:`trainer_config`: the TD3 / DQN config of a family's training settings.
- :func:`train_source`: one source policy, trained until it solves its task (the family's
  ``solved`` rule) or reaches ``max_frames``, with its selection evaluation.
- :func:`heldout_evaluation`: that policy on episode seeds that selected nothing.
- :func:`cross_task_returns`: every library policy on every library task.
- :func:`source_learner`: the same trainer as a continual learner
  (:class:`~torchrl_bpr.continual.TrainerLearner`).

The source library's steps, as ``recipes/train_sources.py`` runs them:
:func:`training_settings` (the family's settings and the overrides), :func:`open_library`
(a new library, or the one in ``out`` to resume), :func:`read_source_results` (what
``results.json`` recorded so far), :func:`pending_sources` (with :func:`training_differences`:
new tasks train only with the settings of the tasks already there), :func:`train_sources` (a policy per
task), :func:`add_sources` (samples, model, ``expand``, ``save``),
:func:`fit_observation_model` (the observation model chosen on the sources' stored
transitions, :mod:`torchrl_bpr.likelihoods.selection`, or a fixed setting),
:func:`complete_heldout` and :func:`complete_cross_task_returns`.

The pieces are defined in :mod:`torchrl_bpr.sources.training`, the library's steps in
:mod:`torchrl_bpr.sources.build` and the observation model in
:mod:`torchrl_bpr.sources.observation_model`; every name is importable from here.

Devices: the trainers and the observation models' fits run on the ``device`` the steps are
given (default the CPU); what they hand back and save is on the CPU. A device is where a run
happens, not a training setting: it is not in :class:`~torchrl_bpr.presets.SourceTraining`.

Seeds: source ``i`` trains from ``seed + 1000 i`` (plus the family's ``seed_offsets``), is
selected on episode seeds ``10_000 + i`` and evaluated held-out on ``20_000 + i``.

Examples:
    >>> from torchrl_bpr.presets import get_family
    >>> from torchrl_bpr.sources import task_seed, trainer_config
    >>> family = get_family("lunarlander")
    >>> task_seed(family.training, 0, 2), task_seed(family.training, 0, 1)
    (2002, 1000)
    >>> config = trainer_config("lunarlander", family.training, seed=0)
    >>> type(config).__name__, config.total_frames, config.gamma, config.eval_every
    ('TD3Config', 200000, 0.98, 50000)
"""

from __future__ import annotations

from .build import (
    REFIT_SETTINGS,
    add_sources,
    complete_cross_task_returns,
    complete_heldout,
    complete_transitions,
    open_library,
    pending_sources,
    read_source_results,
    recorded_training,
    sample_task,
    training_differences,
    training_settings,
    write_source_results,
)
from .build import source_index as source_index
from .observation_model import OBSERVATION_MODELS, fit_observation_model, model_candidates
from .observation_model import SELECTION_HELDOUT as SELECTION_HELDOUT
from .training import (
    SourceJob,
    cross_task_returns,
    heldout_evaluation,
    run_dir,
    source_learner,
    source_name,
    task_seed,
    train_source,
    train_source_job,
    train_sources,
    trainer_config,
    transition_signal,
)
from .training import heldout_seed as heldout_seed

__all__ = [
    "OBSERVATION_MODELS",
    "REFIT_SETTINGS",
    "add_sources",
    "complete_transitions",
    "fit_observation_model",
    "model_candidates",
    "complete_cross_task_returns",
    "complete_heldout",
    "cross_task_returns",
    "heldout_evaluation",
    "open_library",
    "pending_sources",
    "read_source_results",
    "recorded_training",
    "run_dir",
    "sample_task",
    "source_learner",
    "SourceJob",
    "source_name",
    "task_seed",
    "train_source",
    "train_source_job",
    "train_sources",
    "trainer_config",
    "training_differences",
    "training_settings",
    "transition_signal",
    "write_source_results",
]
