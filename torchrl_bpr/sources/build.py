"""The source library's steps, as ``recipes/train_sources.py`` runs them (see
:mod:`torchrl_bpr.sources`): its training settings and their records, the library opened or
resumed, its ``results.json``, and each trained source added to it with its samples, model and
evaluations."""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .. import envs
from .._io import atomic_write_text
from .._machine import host_info
from ..library import PolicyLibrary
from ..presets import SourceTraining, TaskFamily, get_family, same_family
from ..trainers import TrainResult, collect_mixed_transitions
from .observation_model import fit_task_model
from .training import (
    cross_task_returns,
    heldout_evaluation,
    source_name,
    task_seed,
    transition_signal,
)

#: The settings every run refits each task's observation model with
#: (:func:`~torchrl_bpr.sources.fit_observation_model` on the first ``model_samples`` of every
#: task), so tasks first fitted with other values of them are still alike.
REFIT_SETTINGS = ("model_samples",)


def training_settings(domain: str | TaskFamily, **overrides) -> SourceTraining:
    """The family's :class:`~torchrl_bpr.presets.SourceTraining` with ``overrides`` (field
    values; ``None`` keeps the family's), as the recipes' flags give them."""
    changes = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(get_family(domain).training, **changes)


def recorded_training(info: Mapping[str, Any], config: Mapping[str, Any] | None = None
                      ) -> dict | None:
    """The training settings (:meth:`~torchrl_bpr.presets.SourceTraining.to_dict`) a library
    task was trained with: its ``info["training"]``, else, for a task recorded before per-task
    settings existed, the library's ``config`` (``metadata["config"]``: the settings of the run
    that saved it); ``None`` where neither records any.

    Raises:
        ValueError: the record does not make a :class:`~torchrl_bpr.presets.SourceTraining`.

    Examples:
        >>> recorded_training({}, {"frames": 8000, "lr": 0.001, "likelihood": "gp"})["lr"]
        0.001
        >>> recorded_training({"training": {"frames": 400}}, {"frames": 8000})["frames"]
        400
    """
    record = info.get("training", config)
    if record is None:
        return None
    fields = {f.name for f in dataclasses.fields(SourceTraining)}
    try:
        return SourceTraining(**{k: v for k, v in record.items() if k in fields}).to_dict()
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(f"the recorded training settings {record!r} are not a SourceTraining: "
                         f"{err}") from None


def training_differences(recorded: Mapping[str, dict | None], training: SourceTraining, *,
                         domain: str | TaskFamily | None = None
                         ) -> dict[str, tuple[dict[str, Any], Any]]:
    """Where ``training`` differs from the settings the library's tasks were trained with
    (``{task name: recorded_training(...)}``; ``None``: unknown, not compared):
    ``{setting: ({task name: its value}, the value of training)}``, over every
    :class:`~torchrl_bpr.presets.SourceTraining` field but :data:`REFIT_SETTINGS`. A setting a
    record leaves out is its default (``to_dict`` leaves out the unset ones).

    ``seed_offsets`` is a choice per source: with ``domain`` given, a task's record differs
    only where its own source's offset does (a source reseeded later leaves the others as
    they were trained); a task that is not one of the family's sources is compared whole.

    Examples:
        >>> t = SourceTraining(frames=8_000, lr=1e-3)
        >>> recorded = {"nav2d-0": t.to_dict(), "nav2d-1": None}
        >>> training_differences(recorded, dataclasses.replace(t, lr=3e-4, model_samples=50))
        {'lr': ({'nav2d-0': 0.001}, 0.0003)}
    """
    def values(t: SourceTraining) -> dict[str, Any]:
        return {f.name: getattr(t, f.name) for f in dataclasses.fields(SourceTraining)
                if f.name not in REFIT_SETTINGS}

    def own_offset(offsets: Mapping[int, int], name: str) -> Mapping[int, int]:
        index = _source_indices(domain).get(name)
        return offsets if index is None else {index: offsets.get(index, 0)}

    new = values(training)
    out: dict[str, tuple[dict[str, Any], Any]] = {}
    for name, record in recorded.items():
        if record is None:
            continue
        for key, value in values(SourceTraining(**record)).items():
            mine = new[key]
            if key == "seed_offsets" and domain is not None:
                value, mine = own_offset(value, name), own_offset(mine, name)
            if value != mine:
                out.setdefault(key, ({}, new[key]))[0][name] = value
    return out


def _source_indices(domain: str | TaskFamily | None) -> dict[str, int]:
    if domain is None:
        return {}
    family = get_family(domain)
    return {source_name(family, i): i for i in range(len(family.sources))}


def open_library(domain: str, out: Path, training: SourceTraining, *,
                 likelihood: str | None = None, command: str = "") -> PolicyLibrary:
    """The library of ``domain`` to grow: the one saved in ``out`` (an interrupted or partial
    run resumes it, keeping the tasks it has), else a new one with the family's observation
    model (``likelihood`` replaces its kind; the family's settings hold only for its own kind).
    Its metadata records ``command`` and ``config``: ``training`` with the likelihood, the
    settings of this run; each task's ``info["training"]`` keeps those it was trained with
    (:func:`recorded_training`: a library recorded before per-task settings existed gets its
    old ``config`` as every task's)."""
    family = get_family(domain)
    signal = transition_signal(domain)
    likelihood = likelihood or family.likelihood
    likelihood_config = dict(family.likelihood_config) if likelihood == family.likelihood else {}
    if (out / "manifest.json").exists():
        library = PolicyLibrary.load(out)
        if not same_family(library.domain, domain) or library.signal != signal:
            raise ValueError(f"{out} holds a library of another domain or signal: {library}")
        for task in library.tasks:
            try:
                recorded = recorded_training(task.info, library.metadata.get("config"))
            except ValueError as err:
                raise ValueError(f"{out}: library task {task.name!r}: {err}") from None
            if recorded is not None:
                task.info["training"] = recorded
    else:
        library = PolicyLibrary(signal, likelihood=likelihood,
                                likelihood_config=likelihood_config, domain=domain)
    config = {**training.to_dict(), "likelihood": likelihood,
              "likelihood_config": likelihood_config}
    library.metadata.update(command=command, config=config)
    return library


def read_source_results(out: Path, library: PolicyLibrary) -> dict:
    """The library's ``results.json`` so far (``{"sources": []}`` when there is none), with an
    entry for every task of ``library`` it lacks: a run stopped between a library save (which
    carries ``results.json`` over) and the results write leaves the newest task's entry in the
    task's ``info`` only. An entry without ``training`` gets the task's recorded one
    (:func:`open_library`)."""
    path = out / "results.json"
    try:
        results = json.loads(path.read_text()) if path.exists() else {"sources": []}
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path} is unreadable: {err}; move it away to rebuild it") from err
    if not isinstance(results, dict) or not isinstance(results.get("sources"), list) or not all(
            isinstance(s, dict) and "name" in s for s in results["sources"]):
        raise ValueError(f"{path} is not the library's training record (no 'sources' list of "
                         "named entries; another recipe's results.json?): move it away, and "
                         "this recipe rebuilds it from the library")
    recorded = {s["name"] for s in results["sources"]}
    results["sources"] += [{"name": t.name, "params": t.params, **t.info}
                           for t in library.tasks if t.name not in recorded]
    trained_with = {t.name: t.info["training"] for t in library.tasks if "training" in t.info}
    for entry in results["sources"]:
        if "training" not in entry and entry["name"] in trained_with:
            entry["training"] = trained_with[entry["name"]]
    return results


def write_source_results(out: Path, results: dict) -> Path:
    """Write the library's ``results.json`` atomically, with the ``host`` that writes it
    (:func:`~torchrl_bpr._machine.host_info`); returns its path."""
    path = out / "results.json"
    results["host"] = host_info()
    atomic_write_text(path, json.dumps(results, indent=1))
    return path


def source_index(domain: str | TaskFamily, name: str, purpose: str = "seed it") -> int:
    """The family source index of the library task ``name`` (``"<family>-<i>"``, as
    :func:`source_name` names it): what its seeds derive from.

    Raises:
        ValueError: ``name`` is not one of the family's source names (a task the continual
            agent learned, ``"<family>-learned-<k>"``, or a renamed one): there is no source
            seed to ``purpose`` with.
    """
    family = get_family(domain)
    names = _source_indices(family)
    if name not in names:
        raise ValueError(f"library task {name!r} is not one of the {family.name} family's source "
                         f"tasks ({', '.join(names)}), so there is no source seed to {purpose} "
                         "with; train_sources completes source libraries only")
    return names[name]


def pending_sources(domain: str | TaskFamily, library: PolicyLibrary,
                    indices: Sequence[int] | None = None) -> list[int]:
    """The source indices of ``indices`` (default: all) that ``library`` does not hold yet; the
    others are reported as skipped."""
    family = get_family(domain)
    indices = indices if indices is not None else range(len(family.sources))
    todo = [i for i in indices if source_name(family, i) not in library.names]
    for i in sorted(set(indices) - set(todo)):
        print(f"[{source_name(family, i)}] already in the library, skipped")
    return todo


def add_sources(domain: str, library: PolicyLibrary,
                trained: dict[int, tuple[TrainResult, dict, float]], training: SourceTraining,
                results: dict, *, seed: int, out: Path, command: str,
                run_config: dict | None = None, device: str = "cpu") -> None:
    """Each trained source into the library, in order: ``samples`` transitions of its task
    under every policy (the library's and all the new ones, with exploration noise), its model
    fitted on the first ``model_samples``, its held-out evaluation; the library is saved and
    ``results`` (its ``sources`` entry, with the ``training`` settings it was trained with, in
    the task's ``info`` too; ``domain``, ``recipe``, ``command``, ``config``: the
    library's with ``run_config``, e.g. the executor) written after every task, so a crash
    loses no finished task. ``device``: where the models are fitted (they are saved from the
    CPU)."""
    family = get_family(domain)
    policies = library.policies + [result.policy for result, _, _ in trained.values()]
    for i, (result, evaluation, seconds) in trained.items():
        name, params = source_name(family, i), family.sources[i]
        data = sample_task(domain, params, policies, training, seed=seed + i)
        model = fit_task_model(library, data[: training.model_samples], device)
        entry = {
            "name": name,
            "params": params,
            "seed": task_seed(training, seed, i),
            "training": training.to_dict(),
            "frames": result.frames,
            "train_wall_seconds": round(result.wall_seconds, 1),
            "total_wall_seconds": round(seconds, 1),
            **evaluation,
            "heldout": heldout_evaluation(domain, params, result.policy, training, i),
        }
        library.expand(name, params, result.policy, result.policy_config, data, model=model,
                       info={k: v for k, v in entry.items() if k != "returns"})
        library.save(out)
        results["sources"] = [s for s in results["sources"] if s["name"] != name] + [entry]
        results.update(domain=domain, recipe="train_sources", command=command,
                       config={**library.metadata["config"], **(run_config or {})})
        write_source_results(out, results)


def sample_task(domain: str, params: dict, policies, training: SourceTraining, *, seed: int):
    """``training.samples`` transitions of the task ``params`` under every policy of
    ``policies`` with ``training.exploration`` noise
    (:func:`~torchrl_bpr.trainers.collect_mixed_transitions`): the data a task's model is
    fitted on."""
    make_env = functools.partial(envs.make, domain, **params)
    return collect_mixed_transitions(make_env, policies, training.samples,
                                     exploration_sigma=training.exploration, seed=seed)


def complete_transitions(domain: str, library: PolicyLibrary, training: SourceTraining, *,
                         seed: int) -> list[str]:
    """Sample the transitions of every task that stores none (a library saved with
    ``transitions=False``), as :func:`add_sources` samples them: ``training.samples`` steps of
    the task under every library policy with ``exploration`` noise, seed ``seed + source
    index``. A library made in one run gets its transitions back as they were. The observation
    model record is dropped, so that :func:`~torchrl_bpr.sources.fit_observation_model` refits
    on the new data. Returns the names of the tasks sampled."""
    missing = [t for t in library.tasks if t.transitions is None]
    indices = [source_index(domain, t.name, "resample its transitions") for t in missing]
    for task, index in zip(missing, indices):
        task.transitions = sample_task(domain, task.params, library.policies, training,
                                       seed=seed + index)
        print(f"[{task.name}] sampled {training.samples} transitions under the library's "
              f"{len(library)} policies")
    if missing:
        library.metadata.pop("observation_model", None)
    return [t.name for t in missing]


def complete_heldout(domain: str, library: PolicyLibrary, training: SourceTraining,
                     results: dict, out: Path) -> None:
    """The held-out evaluation (:func:`heldout_evaluation`) of every task whose ``results``
    entry lacks one (a library made before it existed: a few episodes each)."""
    missing = [j for j, t in enumerate(library.tasks)
               if not any(s["name"] == t.name and "heldout" in s for s in results["sources"])]
    indices = {j: source_index(domain, library.tasks[j].name, "evaluate it on held-out seeds")
               for j in missing}
    for j in missing:
        task, index = library.tasks[j], indices[j]
        heldout = heldout_evaluation(domain, task.params, task.policy, training, index)
        for s in results["sources"]:
            if s["name"] == task.name:
                s["heldout"] = heldout
        print(f"[{task.name}] held-out evaluation: mean return {heldout['mean_return']:.1f}")
    if missing:
        write_source_results(out, results)


def complete_cross_task_returns(domain: str, library: PolicyLibrary, training: SourceTraining,
                                results: dict, out: Path, *, remeasure: bool) -> None:
    """``results["cross_task_returns"]`` (:func:`cross_task_returns`), measured when
    ``remeasure`` (the library changed) or missing, so that "each policy solves its own task
    better than the others' policies do" is measured, not assumed."""
    if remeasure or "cross_task_returns" not in results:
        results["cross_task_returns"] = cross_task_returns(domain, library,
                                                           training.eval_episodes)
        write_source_results(out, results)
