"""One source policy of a family: its seeds, its trainer's config, its training until it solves
its task, its evaluations, and the same trainer as a continual learner (the pieces of
:mod:`torchrl_bpr.sources`)."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from pathlib import Path

from .. import envs
from ..continual import TrainerLearner
from ..executor import Executor, SerialExecutor
from ..library import PolicyLibrary
from ..likelihoods import TransitionSignal
from ..presets import SourceTraining, TaskFamily, get_family
from ..trainers import (
    DQNConfig,
    OffPolicyConfig,
    TD3Config,
    TrainResult,
    evaluate_policy,
    train_until_solved,
)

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
                   threads: int | None = None, device: str = "cpu") -> OffPolicyConfig:
    """The :class:`~torchrl_bpr.trainers.TD3Config` (or ``DQNConfig``) of ``training``: a
    first run of ``frames``, logged evaluations every ``eval_every`` (default a quarter of the
    run) and checkpoints every quarter run, in whole collector batches; it trains with
    ``threads`` torch threads on ``device`` (where the run happens, not a setting of the
    family)."""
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
        device=device,
        eval_every=max(fpb, training.eval_every or training.frames // 4),
        checkpoint_every=_multiple(training.frames // 4, fpb),
        **extra,
    )


def train_source(domain: str | TaskFamily, training: SourceTraining, index: int, *,
                 seed: int = 0, out_dir: Path, threads: int | None = None,
                 progress: bool = True, logger: str | None = None,
                 device: str = "cpu") -> tuple[TrainResult, dict]:
    """Source ``index`` of the family trained for ``frames``, then on in steps of
    ``extend_frames`` (default ``frames // 2``) until the family's ``solved`` rule holds or
    ``max_frames`` (with ``keep_best``, an unsolved source is its best-evaluated policy).
    Returns the trainer's result and the selection evaluation (episode seeds
    ``10_000 + index``); checkpoints in ``out_dir`` make an interrupted run resume.
    ``logger``: the trainer's, a torchrl ``get_logger`` type (``None``: its CSV logger in
    ``out_dir``). ``device``: the trainer's (the returned policy is on the CPU)."""
    family = get_family(domain)
    make_env = functools.partial(envs.make, domain, **family.sources[index])
    return train_until_solved(
        make_env, trainer_config(domain, training, seed=task_seed(training, seed, index),
                                 threads=threads, device=device),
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
                   threads: int | None = None, device: str = "cpu") -> TrainerLearner:
    """The source policies' trainer as a continual learner
    (:class:`~torchrl_bpr.continual.TrainerLearner`): frames and random frames in whole
    collector batches, trained on in steps of ``frames // 2`` until the family's ``solved``
    rule holds or ``max_frames`` (``solved=None``: the caller sets the rule), with ``threads``
    torch threads on ``device``."""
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
    return TrainerLearner(trainer_config(domain, training, seed=0, threads=threads,
                                         device=device),
                          solved=family.solved, max_frames=training.max_frames,
                          extend_frames=training.frames // 2,
                          eval_episodes=training.eval_episodes, keep_best=training.keep_best)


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
    device: str = "cpu"  # the trainer's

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
                                      progress=job.progress, logger=job.logger,
                                      device=job.device)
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
                  logger: str | None = None,
                  device: str = "cpu") -> dict[int, tuple[TrainResult, dict, float]]:
    """A policy per source index (:func:`train_source`, checkpoints under ``work``):
    ``{index: (trainer result, selection evaluation, wall seconds)}``, in the order of
    ``indices``.

    ``executor`` (:mod:`torchrl_bpr.executor`; default: one after another in this
    process): each source is a unit of its own (:func:`train_source_job`), trained from its own
    seed into its own checkpoint folder, so the policies are the same wherever they train
    (progress bars only in this process). ``work`` must then be a folder every worker sees at
    the same path (shared storage on a cluster); an interrupted unit, run again, resumes from
    its checkpoint. ``logger`` and ``device``: the trainers' (:func:`train_source`)."""
    family = get_family(domain)
    serial = executor is None or isinstance(executor, SerialExecutor)
    work = Path(work).absolute()
    jobs = [SourceJob(domain, training, i, seed, run_dir(work, training, seed,
                                                         source_name(family, i), i),
                      threads=threads, progress=progress and serial, logger=logger,
                      device=device)
            for i in indices]
    done = (executor or SerialExecutor()).map(train_source_job, jobs)
    return dict(zip(indices, done))


def _multiple(value: int, base: int) -> int:
    return max(base, value // base * base)
