"""The observation model of a reuse or sample-size run: the library's own, or the family's
``paper_model`` refitted from the library's stored transitions; and a refit on fewer samples.

:func:`run_observation_model` picks the model of a run and its record for ``results.json``
(``observation_model``); :func:`refit_likelihood` refits the library's model on the first N
stored transitions of every task (the paper's sample-size study).
"""

from __future__ import annotations

from dataclasses import replace

from ..likelihoods.base import TransitionLikelihood
from ..likelihoods.selection import candidate_summaries
from ..presets import get_family

__all__ = ["RUN_MODELS", "refit_likelihood", "run_observation_model"]


def refit_likelihood(library, num_samples: int, **config) -> TransitionLikelihood:
    """The library's observation model refitted on the first ``num_samples`` stored transitions
    of every source task (the paper's sample-size study, Tables 2 and 4).

    Uses the library's likelihood kind and settings (``config`` overrides them). Raises
    ``ValueError`` when a task stores fewer transitions, or none.

    Examples:
        >>> from torchrl_bpr.experiments import toy_library
        >>> lib = toy_library(samples=40)
        >>> refit_likelihood(lib, 20).num_tasks
        4
    """
    return library.fitted_likelihood(
        num_samples, likelihood_config=replace(library.likelihood_config, **config))


#: The observation models a reuse or sample-size run can use, the library's own (as
#: ``recipes/train_sources.py`` chose it on the sources' data), or the family's
#: ``paper_model`` refitted from the library's stored transitions.
RUN_MODELS = ("library", "paper")


def run_observation_model(domain: str, library, setting: str = "library", *,
                          gp_mode: str = "exact") -> tuple[TransitionLikelihood | None, dict]:
    """The observation model of a run and its record for ``results.json``.

    ``setting="library"`` keeps the library's model (returns ``None``: the selectors use
    ``library.likelihood()``); ``"paper"`` fits the family's ``paper_model`` on its
    ``samples`` stored transitions per task. ``gp_mode="fast"`` evaluates a GP with the
    certified fast mode (``variance_rank="auto"``, each log-likelihood within 0.01 nat of the
    exact one), for N in the thousands. The record names the setting, kind, settings, samples
    per task, the GP mode and, for the library's model, how it was chosen.

    Examples:
        >>> from torchrl_bpr.experiments import toy_library
        >>> model, record = run_observation_model("nav2d", toy_library(samples=40))
        >>> model is None, record["setting"], record["samples"]
        (True, 'library', 40)
    """
    if setting not in RUN_MODELS:
        raise ValueError(f"the run's observation model is one of {RUN_MODELS}, got {setting!r}")
    if gp_mode not in ("exact", "fast"):
        raise ValueError(f"gp_mode is 'exact' or 'fast', got {gp_mode!r}")
    if setting == "library":
        kind, config = library.likelihood_kind, library.likelihood_config.to_dict()
        samples = library.tasks[0].model["train_x"].shape[0] if kind == "gp" else \
            library.metadata.get("observation_model", {}).get("samples")
    else:
        paper = get_family(domain).paper_model
        if paper is None:
            raise ValueError(f"{domain} has no paper_model: the paper sets no observation "
                             "model for it")
        kind, config = paper.likelihood, dict(paper.config)
        light = [t.name for t in library.tasks if t.transitions is None]
        if light:
            raise ValueError(
                f"the paper's observation model is fitted on the library's stored transitions, "
                f"but tasks {light} store none (a library saved light): sample them with "
                f"python recipes/train_sources.py --domain {domain} --out <the library>")
        samples = paper.samples or min(t.transitions.shape[0] for t in library.tasks)
    if gp_mode == "fast" and kind == "gp":
        config.update(variance_rank="auto", variance_tolerance=0.01)
    elif gp_mode == "fast":
        raise ValueError("gp_mode='fast' is the GP's; this run's model is an MLP")
    model = None
    if setting == "paper" or gp_mode == "fast":
        model = library.fitted_likelihood(samples, likelihood=kind, likelihood_config=config)
        config = model.config().to_dict()
    record = {"setting": setting, "likelihood": kind, "config": config, "samples": samples,
              "gp_mode": gp_mode if kind == "gp" else None}
    chosen = library.metadata.get("observation_model")
    if setting == "library" and chosen:
        record["library_setting"] = chosen.get("setting")
        if chosen.get("setting") == "selected":
            record["selection"] = {k: chosen[k] for k in ("criterion", "chosen", "reason",
                                                          "fit_samples", "heldout_samples")
                                   if k in chosen}
            record["selection"]["candidates"] = candidate_summaries(chosen)
    return model, record
