"""The observation model of a source library: the candidates a selection chooses from, and the
model of a setting (:data:`OBSERVATION_MODELS`) fitted on the sources' stored transitions."""

from __future__ import annotations

import copy
import dataclasses

import torch
from tensordict import TensorDictBase

from ..library import PolicyLibrary
from ..likelihoods import (
    ModelCandidate,
    ModelSelection,
    TransitionLikelihood,
    default_candidates,
    select_model,
)
from ..presets import SourceTraining, TaskFamily, get_family
from ..trainers.devices import check_device, is_cpu, on_cpu

#: The observation-model settings of a library (``recipes/train_sources.py
#: --observation-model``): chosen on the sources' stored transitions (the default), the
#: paper's, or the family's ``likelihood_config``.
OBSERVATION_MODELS = ("selected", "paper", "family")
#: Held-out transitions per task that score each candidate model.
SELECTION_HELDOUT = 1000


def model_candidates(domain: str | TaskFamily, likelihood: str | None = None
                     ) -> tuple[ModelCandidate, ...]:
    """The observation models the selection chooses from, of kind ``likelihood`` (default the
    family's): the family's ``model_candidates``, else the default candidates of that kind over
    the settings of the family's ``paper_model`` (when of the same kind; else over none)."""
    family = get_family(domain)
    likelihood = likelihood or family.likelihood
    if family.model_candidates is not None and likelihood == family.likelihood:
        return family.model_candidates
    paper = family.paper_model
    base = paper.config if paper is not None and paper.likelihood == likelihood else {}
    return default_candidates(likelihood, base)


def fit_observation_model(domain: str | TaskFamily, library: PolicyLibrary,
                          training: SourceTraining, setting: str = "selected", *,
                          progress=print, device: str = "cpu") -> dict | None:
    """Give the library the observation model of ``setting`` (:data:`OBSERVATION_MODELS`),
    refitting every task's model from its stored transitions; the policies are not touched.

    - ``"selected"``: :func:`~torchrl_bpr.likelihoods.select_model` over
      :func:`model_candidates`, fitted on the first ``training.model_samples`` transitions of
      each task and scored on the next :data:`SELECTION_HELDOUT`; no target task is used.
    - ``"paper"``: the family's ``paper_model`` on its ``samples``.
    - ``"family"``: the family's ``likelihood`` and ``likelihood_config`` on
      ``model_samples``.

    The record (the setting, the model, and for a selection every candidate's scores) goes to
    ``library.metadata["observation_model"]``; returns it, or ``None`` when the library already
    holds that setting for these tasks (nothing is refitted). ``device``: where the models are
    fitted (and, for a selection, scored); the library gets them on the CPU.
    """
    family = get_family(domain)
    if setting not in OBSERVATION_MODELS:
        raise ValueError(f"the observation model is one of {OBSERVATION_MODELS}, got "
                         f"{setting!r}")
    recorded = library.metadata.get("observation_model") or {}
    kind = library.likelihood_kind
    pool = model_candidates(family, kind) if setting == "selected" else ()
    candidates = [c.to_dict() for c in pool] if setting == "selected" else None
    if (recorded.get("setting") == setting and recorded.get("tasks") == library.names
            and recorded.get("candidate_settings") == candidates):
        return None
    if setting == "selected":
        selection: ModelSelection = select_model(
            library.signal, [on_device(t.transitions, device) for t in library.tasks], pool,
            fit_samples=training.model_samples, heldout_samples=SELECTION_HELDOUT,
            task_names=library.names, progress=progress)
        chosen = selection.chosen
        kind, config, samples = chosen.likelihood, chosen.config, training.model_samples
        record = {**selection.to_dict(), "candidate_settings": candidates}
        if progress:
            progress(f"observation model: {selection.reason()}")
    elif setting == "paper":
        if family.paper_model is None:
            raise ValueError(f"{family.name} has no paper_model: the paper sets no observation "
                             "model for it")
        paper = family.paper_model
        kind, config = paper.likelihood, paper.config
        samples = paper.samples or training.model_samples
        record = {"setting": "paper", "tasks": library.names, "candidate_settings": None}
    else:
        kind, config, samples = family.likelihood, family.likelihood_config, training.model_samples
        record = {"setting": "family", "tasks": library.names, "candidate_settings": None}
    if setting == "selected":
        library.use_likelihood(cpu_model(selection.model))  # fitted on these samples already
    elif is_cpu(device):
        library.refit_models(kind, config, samples=samples)
    else:
        library.use_likelihood(cpu_model(_fitted_on(library, device, samples, kind, config)))
    record.update(likelihood=kind, config=library.likelihood_config.to_dict(), samples=samples)
    library.metadata["observation_model"] = record
    if "config" in library.metadata:  # the library's recorded settings stay true
        library.metadata["config"].update(likelihood=kind,
                                          likelihood_config=record["config"])
    return record


def on_device(transitions: TensorDictBase, device: str | torch.device) -> TensorDictBase:
    """``transitions`` on ``device`` (the same object on the CPU), where a model fit on them
    runs (the likelihoods fit where their data is)."""
    return transitions if is_cpu(device) else transitions.to(check_device(device))


def cpu_model(model: TransitionLikelihood) -> TransitionLikelihood:
    """``model`` on the CPU, where a library keeps (and saves) its observation model."""
    return model if model.device.type == "cpu" else model.to("cpu")


def fit_task_model(library: PolicyLibrary, transitions: TensorDictBase,
                   device: str | torch.device = "cpu") -> dict:
    """:meth:`~torchrl_bpr.PolicyLibrary.fit_model` of ``transitions``, fitted on ``device``;
    the task state is on the CPU."""
    if is_cpu(device):
        return library.fit_model(transitions)
    return on_cpu(library.fit_model(on_device(transitions, device)))


def _fitted_on(library: PolicyLibrary, device, samples: int, kind: str, config
               ) -> TransitionLikelihood:
    """:meth:`~torchrl_bpr.PolicyLibrary.fitted_likelihood` (its checks and settings) fitted
    on ``device``: that of a copy of the library whose tasks hold their first ``samples``
    transitions there; the library is not changed."""
    view = copy.copy(library)
    view.tasks = [t if t.transitions is None else dataclasses.replace(
        t, transitions=on_device(t.transitions[:samples], device)) for t in library.tasks]
    return view.fitted_likelihood(samples, likelihood=kind, likelihood_config=config)
