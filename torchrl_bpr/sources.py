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

import dataclasses
import functools
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from . import envs
from ._io import atomic_write_text
from ._machine import host_info
from .continual import TrainerLearner
from .executor import Executor, SerialExecutor
from .library import PolicyLibrary
from .likelihoods import (
    ModelCandidate,
    ModelSelection,
    TransitionSignal,
    default_candidates,
    select_model,
)
from .presets import SourceTraining, TaskFamily, get_family, same_family
from .trainers import (
    DQNConfig,
    OffPolicyConfig,
    TD3Config,
    TrainResult,
    collect_mixed_transitions,
    evaluate_policy,
    train_until_solved,
)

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

#: The observation-model settings of a library (``recipes/train_sources.py
#: --observation-model``): chosen on the sources' stored transitions (the default), the
#: paper's, or the family's ``likelihood_config``.
OBSERVATION_MODELS = ("selected", "paper", "family")
#: Held-out transitions per task that score each candidate model.
SELECTION_HELDOUT = 1000

#: The settings every run refits each task's observation model with
#: (:func:`fit_observation_model` on the first ``model_samples`` of every task), so tasks first
#: fitted with other values of them are still alike.
REFIT_SETTINGS = ("model_samples",)

#: What the trainers take from :class:`~torchrl_bpr.presets.SourceTraining` where it sets them.
_TRAINER_KEYS = {"lr": "lr", "gamma": "gamma", "init_random_frames": "init_random_frames",
                 "batch_size": "batch_size", "trainer_eval_episodes": "eval_episodes"}


def source_name(domain: str | TaskFamily, index: int) -> str:
    """The library name of source ``index``: ``"<family name>-<index>"``."""
    return f"{get_family(domain).name}-{index}"


def transition_signal(domain: str | TaskFamily) -> TransitionSignal:
    """The family's :class:`~torchrl_bpr.TransitionSignal`: its dims and signal targets."""
    family = get_family(domain)
    return TransitionSignal(family.observation_dim, family.action_dim, targets=family.signal,
                            discrete=family.discrete_actions)


def task_seed(training: SourceTraining, seed: int, index: int) -> int:
    """The training seed of source ``index``: ``seed + 1000 * index`` plus its offset."""
    return seed + 1000 * index + training.seed_offsets.get(index, 0)


def run_dir(work: Path, training: SourceTraining, seed: int, name: str, index: int) -> Path:
    """Checkpoints of source ``index``; a reseeded source gets its own (its seed is in the
    name), so it never resumes the checkpoints of the seed it replaces."""
    actual = task_seed(training, seed, index)
    return work / name if actual == seed + 1000 * index else work / f"{name}-seed{actual}"


def trainer_config(domain: str | TaskFamily, training: SourceTraining, *, seed: int,
                   threads: int | None = None) -> OffPolicyConfig:
    """The :class:`~torchrl_bpr.trainers.TD3Config` (or ``DQNConfig``) of ``training``: a
    first run of ``frames``, logged evaluations every ``eval_every`` (default a quarter of the
    run) and checkpoints every quarter run, in whole collector batches."""
    family = get_family(domain)
    cls = DQNConfig if training.algo == "dqn" else TD3Config
    fpb = cls.frames_per_batch
    extra = {out: getattr(training, key) for key, out in _TRAINER_KEYS.items()
             if getattr(training, key) is not None}
    if training.td3_update is not None:
        extra["update"] = training.td3_update
    return cls(
        total_frames=training.frames,
        num_cells=tuple(training.num_cells),
        eval_max_steps=training.eval_max_steps or family.max_steps,
        seed=seed,
        num_threads=threads,
        eval_every=max(fpb, training.eval_every or training.frames // 4),
        checkpoint_every=_multiple(training.frames // 4, fpb),
        **extra,
    )


def train_source(domain: str | TaskFamily, training: SourceTraining, index: int, *,
                 seed: int = 0, out_dir: Path, threads: int | None = None,
                 progress: bool = True, logger: str | None = None) -> tuple[TrainResult, dict]:
    """Source ``index`` of the family trained for ``frames``, then on in steps of
    ``extend_frames`` (default ``frames // 2``) until the family's ``solved`` rule holds or
    ``max_frames`` (with ``keep_best``, an unsolved source is its best-evaluated policy).
    Returns the trainer's result and the selection evaluation (episode seeds
    ``10_000 + index``); checkpoints in ``out_dir`` make an interrupted run resume.
    ``logger``: the trainer's, a torchrl ``get_logger`` type (``None``: its CSV logger in
    ``out_dir``)."""
    family = get_family(domain)
    make_env = functools.partial(envs.make, domain, **family.sources[index])
    return train_until_solved(
        make_env, trainer_config(domain, training, seed=task_seed(training, seed, index),
                                 threads=threads),
        solved=family.solved, max_frames=training.max_frames,
        extend_frames=training.extend_frames or training.frames // 2,
        eval_episodes=training.eval_episodes, eval_seed=10_000 + index, out_dir=out_dir,
        progress=progress, success_key=family.success_key, keep_best=training.keep_best,
        confirm_seed=heldout_seed(index) if training.confirm_heldout else None, logger=logger,
    )


def heldout_seed(index: int) -> int:
    """The first episode seed of source ``index``'s held-out evaluation."""
    return 20_000 + index


def heldout_evaluation(domain: str | TaskFamily, params: dict, policy, training: SourceTraining,
                       index: int) -> dict:
    """The policy's evaluation in the task ``params`` on the held-out episode seeds
    (``20_000 + index``): the selection evaluation (seeds ``10_000 + index``) decided when
    training stopped and, with ``keep_best``, which policy was kept, so its return is biased
    upwards; these seeds chose nothing, except that with ``confirm_heldout`` training went on
    until the policy solved on them too."""
    family = get_family(domain)
    make_env = functools.partial(envs.make, domain, **params)
    ev = evaluate_policy(make_env, policy, training.eval_episodes, seed=heldout_seed(index),
                         success_key=family.success_key)
    ev["solved"] = None if family.solved is None else bool(family.solved(ev))
    return {k: ev[k] for k in ("mean_return", "returns", "terminated_rate", "mean_length",
                               "success_rate", "solved") if k in ev}


def cross_task_returns(domain: str | TaskFamily, library: PolicyLibrary, episodes: int) -> dict:
    """Mean deterministic return (and, where the family has a ``success_key``, the share of
    episodes reaching the goal) of policy i (rows) in task j (columns), on the selection
    evaluation's seeds, so the diagonal is each source's own evaluation."""
    success_key = get_family(domain).success_key
    returns, success = [], []
    for policy in library.policies:
        returns.append([])
        success.append([])
        for j, task in enumerate(library.tasks):
            make_env = functools.partial(envs.make, domain, **task.params)
            ev = evaluate_policy(make_env, policy, episodes, seed=10_000 + j,
                                 success_key=success_key)
            returns[-1].append(ev["mean_return"])
            success[-1].append(ev.get("success_rate"))
    out = {"policies": library.names, "tasks": library.names, "episodes": episodes,
           "mean_return": returns}
    if success_key is not None:
        out["success_rate"] = success
    return out


def source_learner(domain: str | TaskFamily, training: SourceTraining,
                   threads: int | None = None) -> TrainerLearner:
    """The source policies' trainer as a continual learner
    (:class:`~torchrl_bpr.continual.TrainerLearner`): frames and random frames in whole
    collector batches, trained on in steps of ``frames // 2`` until the family's ``solved``
    rule holds or ``max_frames`` (``solved=None``: the caller sets the rule)."""
    family = get_family(domain)
    fpb = (DQNConfig if training.algo == "dqn" else TD3Config).frames_per_batch
    frames = max(fpb, round(training.frames / fpb) * fpb)
    rounded = {"frames": frames,
               "max_frames": max(frames, round(training.max_frames / fpb) * fpb)}
    if training.init_random_frames is not None:
        rounded["init_random_frames"] = max(fpb, round(training.init_random_frames / fpb) * fpb)
    training = dataclasses.replace(training, **rounded)
    # extend_frames is frames // 2 here whatever the sources used: the recorded continual
    # runs were made so.
    return TrainerLearner(trainer_config(domain, training, seed=0, threads=threads),
                          solved=family.solved, max_frames=training.max_frames,
                          extend_frames=training.frames // 2,
                          eval_episodes=training.eval_episodes, keep_best=training.keep_best)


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


def training_differences(recorded: Mapping[str, dict | None], training: SourceTraining
                         ) -> dict[str, tuple[dict[str, Any], Any]]:
    """Where ``training`` differs from the settings the library's tasks were trained with
    (``{task name: recorded_training(...)}``; ``None``: unknown, not compared):
    ``{setting: ({task name: its value}, the value of training)}``, over every
    :class:`~torchrl_bpr.presets.SourceTraining` field but :data:`REFIT_SETTINGS`. A setting a
    record leaves out is its default (``to_dict`` leaves out the unset ones).

    Examples:
        >>> t = SourceTraining(frames=8_000, lr=1e-3)
        >>> recorded = {"nav2d-0": t.to_dict(), "nav2d-1": None}
        >>> training_differences(recorded, dataclasses.replace(t, lr=3e-4, model_samples=50))
        {'lr': ({'nav2d-0': 0.001}, 0.0003)}
    """
    def values(t: SourceTraining) -> dict[str, Any]:
        return {f.name: getattr(t, f.name) for f in dataclasses.fields(SourceTraining)
                if f.name not in REFIT_SETTINGS}

    new = values(training)
    out: dict[str, tuple[dict[str, Any], Any]] = {}
    for name, record in recorded.items():
        if record is None:
            continue
        for key, value in values(SourceTraining(**record)).items():
            if value != new[key]:
                out.setdefault(key, ({}, new[key]))[0][name] = value
    return out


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
    names = {source_name(family, i): i for i in range(len(family.sources))}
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


@dataclasses.dataclass(frozen=True)
class SourceJob:
    """One source policy to train (:func:`train_source_job`): what a worker process or a Ray
    task needs, its checkpoints in ``out_dir``."""

    domain: str
    training: SourceTraining
    index: int
    seed: int
    out_dir: Path
    threads: int | None = None
    progress: bool = False
    logger: str | None = None  # the trainer's: a torchrl get_logger type, None its CSV logger

    @property
    def unit_name(self) -> str:
        return f"source {source_name(self.domain, self.index)}"


def train_source_job(job: SourceJob) -> tuple[TrainResult, dict, float]:
    """:func:`train_source` of ``job``: ``(trainer result, selection evaluation, wall
    seconds)``. Run again (a retry, a restarted driver), it resumes from the newest checkpoint
    in ``job.out_dir``, which replays the uninterrupted run bit for bit."""
    family = get_family(job.domain)
    name, params = source_name(family, job.index), family.sources[job.index]
    t0 = time.time()
    result, evaluation = train_source(job.domain, job.training, job.index, seed=job.seed,
                                      out_dir=job.out_dir, threads=job.threads,
                                      progress=job.progress, logger=job.logger)
    seconds = time.time() - t0
    print(
        f"[{name}] {params}: eval return {evaluation['mean_return']:.1f}, terminated "
        f"{evaluation['terminated_rate']:.1f}, solved {evaluation['solved']}, "
        f"{result.frames} frames, {result.wall_seconds:.0f} s", flush=True
    )
    return result, evaluation, seconds


def train_sources(domain: str, training: SourceTraining, indices: Sequence[int], *,
                  seed: int, work: Path, threads: int | None = None,
                  progress: bool = True, executor: Executor | None = None,
                  logger: str | None = None) -> dict[int, tuple[TrainResult, dict, float]]:
    """A policy per source index (:func:`train_source`, checkpoints under ``work``):
    ``{index: (trainer result, selection evaluation, wall seconds)}``, in the order of
    ``indices``.

    ``executor`` (:mod:`torchrl_bpr.executor`; default: one after another in this
    process): each source is a unit of its own (:func:`train_source_job`), trained from its own
    seed into its own checkpoint folder, so the policies are the same wherever they train
    (progress bars only in this process). ``work`` must then be a folder every worker sees at
    the same path (shared storage on a cluster); an interrupted unit, run again, resumes from
    its checkpoint. ``logger``: the trainers' (:func:`train_source`)."""
    family = get_family(domain)
    serial = executor is None or isinstance(executor, SerialExecutor)
    work = Path(work).absolute()
    jobs = [SourceJob(domain, training, i, seed, run_dir(work, training, seed,
                                                         source_name(family, i), i),
                      threads=threads, progress=progress and serial, logger=logger)
            for i in indices]
    done = (executor or SerialExecutor()).map(train_source_job, jobs)
    return dict(zip(indices, done))


def add_sources(domain: str, library: PolicyLibrary,
                trained: dict[int, tuple[TrainResult, dict, float]], training: SourceTraining,
                results: dict, *, seed: int, out: Path, command: str,
                run_config: dict | None = None) -> None:
    """Each trained source into the library, in order: ``samples`` transitions of its task
    under every policy (the library's and all the new ones, with exploration noise), its model
    fitted on the first ``model_samples``, its held-out evaluation; the library is saved and
    ``results`` (its ``sources`` entry, with the ``training`` settings it was trained with, in
    the task's ``info`` too; ``domain``, ``recipe``, ``command``, ``config``: the
    library's with ``run_config``, e.g. the executor) written after every task, so a crash
    loses no finished task."""
    family = get_family(domain)
    policies = library.policies + [result.policy for result, _, _ in trained.values()]
    for i, (result, evaluation, seconds) in trained.items():
        name, params = source_name(family, i), family.sources[i]
        data = sample_task(domain, params, policies, training, seed=seed + i)
        model = library.fit_model(data[: training.model_samples])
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
    model record is dropped, so that :func:`fit_observation_model` refits on the new data.
    Returns the names of the tasks sampled."""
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
                          progress=print) -> dict | None:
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
    holds that setting for these tasks (nothing is refitted).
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
            library.signal, [t.transitions for t in library.tasks], pool,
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
        library.use_likelihood(selection.model)  # fitted on these samples already
    else:
        library.refit_models(kind, config, samples=samples)
    record.update(likelihood=kind, config=library.likelihood_config.to_dict(), samples=samples)
    library.metadata["observation_model"] = record
    if "config" in library.metadata:  # the library's recorded settings stay true
        library.metadata["config"].update(likelihood=kind,
                                          likelihood_config=record["config"])
    return record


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


def _multiple(value: int, base: int) -> int:
    return max(base, value // base * base)
