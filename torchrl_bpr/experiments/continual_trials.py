"""The continual-learning experiment of ``recipes/continual.py`` (the paper's Section V-C,
Table 5), as steps: the learner's settings, the novelty threshold, the agent's independent
trials (each followed by a replay of its grown library, and the scratch baseline), and the
``results.json`` that gathers them with the fixed-library baselines.

- :func:`training_settings`: the family's ``SourceTraining`` with the smoke budget and the
  overrides (a new policy trains as the source policies did).
- :func:`novelty`: the source policies' own-task returns, the margin and the threshold.
- :func:`stop_at_threshold`: a learning phase's stopping rule where the family has none.
- :func:`novelty_detectors`: every novelty test of the library (the threshold, performance,
  likelihood and combined tests), built once for all trials.
- :func:`detect_only` / :func:`detection_results`: the reuse episodes alone, and at which
  episode each novelty test would start a learning phase (``recipes/continual.py
  --detect-only``): the detectors measured without training.
- :func:`run_trials`: the agent's T runs over the targets, their replays and scratch
  (:class:`ContinualTrials`).
- :func:`continual_results`: ``results.json`` (``docs/results_format.md``, "Continual
  learning"; its figure is :func:`torchrl_bpr.experiments.plots.continual_figures`, drawn from
  it); :func:`format_tables`: Table 5 and the per-target detail.

The results and their tables (:class:`ContinualTrials`, :func:`detection_results`,
:func:`continual_results`, :func:`format_tables`, :func:`format_detection`) are in
:mod:`torchrl_bpr.experiments.continual_results`, and importable from here.

Examples:
    >>> import torch
    >>> from torchrl_bpr.experiments.continual_trials import clears_threshold, final_stats
    >>> clears_threshold(-10.0, {"mean_return": -10.0})
    True
    >>> final_stats(torch.tensor([[[0.0, 1.0], [0.0, 3.0]]]))["final_return"]
    2.0
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from .. import envs, sources
from .._io import atomic_torch_save, sha256_file
from ..continual import (
    CombinedNoveltyDetector,
    ContinualAgent,
    ContinualConfig,
    Detector,
    EpisodeRecord,
    NoveltyDetector,
    TargetRun,
    TrainerLearner,
    default_margin,
    episode_log_likelihood,
    novelty_threshold,
    own_task_returns,
    settled_source,
    source_detector,
)
from ..executor import Executor, SerialExecutor
from ..library import PolicyLibrary
from ..presets import SourceTraining
from ..rollout import evaluate_policies
from ..trainers._common import derive_seed, make_logger
from .continual_results import (
    ContinualTrials,
    continual_results,
    detection_results,
    final_stats,
    format_detection,
    format_tables,
    table_methods,
)
from .trial_store import TrialStore, describe_settings

__all__ = [
    "ContinualTrials",
    "clears_threshold",
    "continual_results",
    "detect_only",
    "detection_results",
    "first_detection",
    "format_detection",
    "final_stats",
    "format_tables",
    "novelty",
    "novelty_detectors",
    "run_trials",
    "stop_at_threshold",
    "table_methods",
    "training_settings",
]


def training_settings(domain: str, *, smoke: dict | None = None, **overrides) -> SourceTraining:
    """The family's ``SourceTraining`` for new policies (and scratch): the ``smoke`` budget
    (``SourceTraining`` fields) when given, then ``overrides`` (``None`` keeps the value). A
    smoke run trains for ``frames`` only, unless ``max_frames`` is given."""
    changes = {**(smoke or {}), **{k: v for k, v in overrides.items() if v is not None}}
    if smoke and overrides.get("max_frames") is None:
        changes["max_frames"] = changes["frames"]  # no training on until solved
    return sources.training_settings(domain, **changes)


def clears_threshold(threshold: float, evaluation: dict) -> bool:
    """A learning phase's stopping rule where the domain has no ``solved`` rule."""
    return evaluation["mean_return"] >= threshold


def stop_at_threshold(learner: TrainerLearner, threshold: float) -> None:
    """Give ``learner`` the rule "clears the novelty threshold" where it has no ``solved`` rule.

    A family without a "solved" rule of its own (Humanoid): with ``max_frames`` above
    ``frames``, a new policy then trains on until it clears the threshold, the least a new entry
    should do."""
    if learner.solved is None:
        learner.solved = functools.partial(clears_threshold, threshold)


def novelty(domain: str, library: PolicyLibrary, *, episodes: int, seed: int,
            margin: float | None = None,
            threshold: float | None = None) -> tuple[torch.Tensor, float, float]:
    """``(own-task returns, margin, threshold)``: each source policy on its own task
    (:func:`~torchrl_bpr.continual.own_task_returns`), the margin (``None``: the family's) and
    the threshold ``U_min - margin``, unless ``threshold`` is given."""
    own = own_task_returns(domain, library, episodes=episodes, seed=seed)
    margin = default_margin(domain, own, margin)
    threshold = threshold if threshold is not None else novelty_threshold(own, margin)
    return own, margin, threshold


def novelty_detectors(domain: str, library: PolicyLibrary, settings: ContinualConfig, *,
                      threshold: float) -> dict[str, Detector]:
    """Every novelty test of the library, ``{"threshold": NoveltyDetector, "performance":
    PerformanceNoveltyDetector, "likelihood": LikelihoodNoveltyDetector, "combined":
    CombinedNoveltyDetector}``, with ``settings``' window (and, for the tests of the sources'
    own data, :func:`~torchrl_bpr.continual.source_detector`'s burn-in, quantile, spread,
    episodes and seed): the same for every trial, as the sources are. The combined test is
    made of the other two (copies), so its numbers are theirs."""
    # the tests of the sources' own data take no threshold or margin (the threshold test's)
    own = dict(threshold=None, margin=None)
    performance = source_detector(domain, library,
                                  dataclasses.replace(settings, novelty="performance", **own))
    likelihood = source_detector(domain, library,
                                 dataclasses.replace(settings, novelty="likelihood", **own))
    return {
        "threshold": NoveltyDetector(threshold, settings.window),
        "performance": performance,
        "likelihood": likelihood,
        "combined": CombinedNoveltyDetector(copy.deepcopy(performance),
                                            copy.deepcopy(likelihood)),
    }


def first_detection(detector: Detector, run: TargetRun) -> int | None:
    """Reuse episodes played when ``detector`` would have started a learning phase on ``run``
    (its ``detected_after``), replayed on a copy of it; ``None``: it would not have."""
    detector = copy.deepcopy(detector)
    detector.reset()
    for e in run.episodes:
        source = settled_source(e.belief, e.policy_index)
        if detector.update(e.ret, source=source,
                           log_likelihood=episode_log_likelihood(e.log_likelihood, source)):
            return e.episode + 1
    return None


def detect_only(domain: str, library_dir: Path, targets: Sequence[dict],
                settings: ContinualConfig, detectors: dict[str, Detector], *, trials: int,
                progress: Callable[[str], None] | None = None) -> dict:
    """The reuse episodes of each target and trial as :func:`run_trials` plays them before any
    learning (the same seeds: ``derive_seed(settings.seed, "trial", r)``), without learning,
    and, per detector, the episode after which it would start a learning phase.

    Until a first learning phase, the episodes do not depend on the detector, so one set of
    runs measures every detector exactly. Returns ``{"returns": [n_targets, trials, K],
    "runs": runs[i][r], "detected_after": {name: [n_targets][trials]}, "sources":
    [n_targets][trials][K], "log_likelihood": [n_targets][trials][K]}`` (``sources``: the
    settled source of each episode; ``log_likelihood``: the episode's mean per-step
    log-likelihood under that source's model)."""
    say = progress or (lambda _msg: None)
    n, K = len(targets), settings.episodes
    returns = torch.zeros(n, trials, K, dtype=torch.float64)
    runs = [[None] * trials for _ in targets]
    for r in range(trials):
        agent = ContinualAgent(
            domain, PolicyLibrary.load(library_dir), _no_learning,
            config=dataclasses.replace(settings, seed=derive_seed(settings.seed, "trial", r),
                                       max_learning_phases=0, hindsight_episodes=0),
            detector=detectors[settings.novelty])
        for i, run in enumerate(agent.run(targets)):
            returns[i, r] = run.returns
            runs[i][r] = run
        say(f"trial {r}: {n} targets, returns {[round(float(x.mean()), 1) for x in returns[:, r]]}")
    detected = {name: [[first_detection(d, runs[i][r]) for r in range(trials)]
                       for i in range(n)] for name, d in detectors.items()}
    sources = [[[settled_source(e.belief, e.policy_index) for e in runs[i][r].episodes]
                for r in range(trials)] for i in range(n)]
    log_likelihood = [[[episode_log_likelihood(e.log_likelihood, j)
                        for e, j in zip(runs[i][r].episodes, sources[i][r])]
                       for r in range(trials)] for i in range(n)]
    return {"returns": returns, "runs": runs, "detected_after": detected, "sources": sources,
            "log_likelihood": log_likelihood}


def _no_learning(*_args, **_kwargs):
    raise RuntimeError("detect_only runs no learning phase")


def run_trials(domain: str, library_dir: Path, targets: Sequence[dict],
               learner: TrainerLearner, settings: ContinualConfig, *, trials: int, out: Path,
               work: Path, scratch: bool = True,
               progress: Callable[[str], None] | None = None,
               detector: Detector | None = None,
               executor: Executor | None = None,
               store: TrialStore | None = None,
               logger: str | None = None) -> ContinualTrials:
    """T independent runs of the continual agent over ``targets``, each from the library in
    ``library_dir`` and with its own seed (``derive_seed(settings.seed, "trial", r)``).

    After each run, its grown library is reused on every target again (fresh belief, no
    learning: each entry is still found once the later ones are in, plug-and-play); then, with
    ``scratch``, a policy is trained on each target alone with the same learner and evaluated
    for K episodes. Grown libraries go to ``out/libraries/trial-<r>``, logs to
    ``out/logs/trial-<r>``, checkpoints under ``work/seed-<seed>/trial-<r>``. ``detector``
    (:func:`novelty_detectors`): the novelty test of every trial (each agent a copy), instead
    of one derived per trial.

    ``executor`` (:mod:`torchrl_bpr.executor`; default in this process): where the
    trials run. A trial depends on its index alone, so the results are the same wherever they
    run; with worker processes or Ray, ``progress`` must be picklable (``print``, or ``None``), and the trials
    get the folders as absolute paths (on a Ray cluster, paths every node sees).

    Each finished trial is written to ``out/trials`` as it ends (``store``, default
    :func:`trial_store`): a rerun with the same settings loads the trials there and runs only
    the others, one with other settings is refused (``ValueError``) before any work.

    ``logger``: the agent's logger of each trial in ``out/logs/trial-<r>``, a torchrl
    ``get_logger`` type (``None``: the agent's CSV logger); the learner has its own
    (``TrainerLearner.logger``)."""
    in_process = executor is None or isinstance(executor, SerialExecutor)

    def where(path) -> Path:
        return Path(path) if in_process else Path(path).absolute()

    store = store or trial_store(out, domain, library_dir, targets, learner, settings,
                                 scratch=scratch, detector=detector)
    stored = {r: _trial_from_record(store.load(r)) for r in store.finished(trials)}
    if stored and progress is not None:
        progress(f"trials {sorted(stored)} loaded from {store.folder}")
    jobs = [_Trial(domain, where(library_dir), list(targets), learner, settings, r, where(out),
                    where(work), scratch, progress, detector, where(store.path(r)), logger)
            for r in range(trials) if r not in stored]
    ran = dict(zip((job.trial for job in jobs), (executor or SerialExecutor()).map(run_trial,
                                                                                  jobs)))
    done = [stored[r] if r in stored else ran[r] for r in range(trials)]
    K, n = settings.episodes, len(targets)
    result = ContinualTrials(
        ours=torch.zeros(n, trials, K, dtype=torch.float64),
        scratch=torch.zeros(n, trials, K, dtype=torch.float64),
        runs=[[None] * trials for _ in targets], replay=[[None] * trials for _ in targets],
        scratch_training=[[None] * trials for _ in targets], events=[])
    for r, trial in enumerate(done):
        for i in range(n):
            result.ours[i, r] = trial.runs[i].returns
            result.runs[i][r] = trial.runs[i]
            result.replay[i][r] = trial.replay[i]
            if scratch:
                result.scratch[i, r] = trial.scratch[i]
                result.scratch_training[i][r] = trial.scratch_training[i]
        result.events += trial.events
        result.agent_seconds += trial.agent_seconds
        result.scratch_seconds += trial.scratch_seconds
    return result


@dataclass
class _Trial:
    """One trial of :func:`run_trials` (what a worker process needs to run it)."""

    domain: str
    library_dir: Path
    targets: list[dict]
    learner: TrainerLearner
    settings: ContinualConfig
    trial: int
    out: Path
    work: Path
    scratch: bool
    progress: Callable[[str], None] | None
    detector: Detector | None
    record: Path | None = None  # where the finished trial is written (TrialStore.path)
    logger: str | None = None  # the agent's: a torchrl get_logger type, None its CSV logger

    @property
    def unit_name(self) -> str:
        return f"trial {self.trial}"


@dataclass
class _TrialResult:
    runs: list[TargetRun]
    replay: list[TargetRun]
    scratch: list[torch.Tensor | None]
    scratch_training: list[dict | None]
    events: list[dict]
    agent_seconds: float
    scratch_seconds: float


def _say_trial(progress: Callable[[str], None] | None, trial: int, message: str) -> None:
    if progress is not None:
        progress(f"trial {trial} {message}")


def run_trial(job: _Trial) -> _TrialResult:
    """Trial ``job.trial`` of :func:`run_trials`: the agent over the targets, its replay and the
    scratch policies."""
    domain, targets, learner, settings, r = (job.domain, job.targets, job.learner, job.settings,
                                             job.trial)
    say = functools.partial(_say_trial, job.progress, r)
    seed_r = derive_seed(settings.seed, "trial", r)
    trial_work = job.work / f"seed-{settings.seed}" / f"trial-{r}"
    t0 = time.perf_counter()
    log_dir = job.out / "logs" / f"trial-{r}"
    agent = ContinualAgent(
        domain, PolicyLibrary.load(job.library_dir), learner,
        config=dataclasses.replace(settings, seed=seed_r),
        library_dir=job.out / "libraries" / f"trial-{r}", work_dir=trial_work,
        log_dir=log_dir, detector=job.detector, progress=say,
        logger=None if job.logger is None else make_logger(job.logger, log_dir, "continual"))
    runs = agent.run(targets)
    replayer = ContinualAgent(domain, agent.library, learner, config=dataclasses.replace(
        settings, max_learning_phases=0, seed=derive_seed(seed_r, "replay"),
        hindsight_episodes=max(1, settings.hindsight_episodes)),
        detector=None if job.detector is None else _grown(job.detector, agent))
    replay = replayer.run(targets)
    agent_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    scratch, training = [None] * len(targets), [None] * len(targets)
    for i, task in enumerate(targets if job.scratch else []):
        make_env = functools.partial(envs.make, domain, **task)
        learned = learner(make_env, seed=derive_seed(seed_r, "scratch", i),
                          out_dir=trial_work / f"scratch-{i}")
        scratch[i] = evaluate_policies(
            domain, [task], [learned.policy], episodes=settings.episodes, gamma=settings.gamma,
            seed=derive_seed(seed_r, "scratch-eval", i))["returns"][0, 0]
        training[i] = {"frames": learned.frames, "eval_return": learned.eval_return,
                       "solved": learned.solved, "train_seconds": round(learned.wall_seconds, 2)}
        say(f"[target {i}] scratch: {learned.frames} frames, mean return "
            f"{float(scratch[i].mean()):.2f}")
    result = _TrialResult(runs=runs, replay=replay, scratch=scratch, scratch_training=training,
                          events=[{"trial": r, **e} for e in agent.events],
                          agent_seconds=agent_seconds,
                          scratch_seconds=time.perf_counter() - t0)
    if job.record is not None:
        atomic_torch_save(dataclasses.asdict(result), job.record)
    return result


def trial_store(out: Path, domain: str, library_dir: Path, targets: Sequence[dict],
                learner: TrainerLearner, settings: ContinualConfig, *, scratch: bool,
                detector: Detector | None) -> TrialStore:
    """The :class:`~torchrl_bpr.experiments.trial_store.TrialStore` of :func:`run_trials` in
    ``out/trials``, keyed by :func:`trial_settings`.

    Raises:
        ValueError: ``out/trials`` holds trials of other settings.
    """
    return TrialStore(Path(out) / "trials", trial_settings(
        domain, library_dir, targets, learner, settings, scratch=scratch, detector=detector))


def trial_settings(domain: str, library_dir: Path, targets: Sequence[dict],
                   learner: TrainerLearner, settings: ContinualConfig, *, scratch: bool,
                   detector: Detector | None) -> dict:
    """What a trial of :func:`run_trials` depends on besides its index, as the
    :class:`~torchrl_bpr.experiments.trial_store.TrialStore` records it: the domain, the source
    library (its manifest's sha256), the targets, the learner, the agent's settings, whether
    scratch policies are trained and the novelty test. The learner's logger is left out: it
    changes no result."""
    if getattr(learner, "logger", None) is not None:
        learner = dataclasses.replace(learner, logger=None)
    return describe_settings({
        "domain": domain, "library_manifest_sha256": sha256_file(Path(library_dir) / "manifest.json"),
        "targets": list(targets), "learner": learner, "settings": settings.to_dict(),
        "scratch": scratch, "detector": detector})


def _trial_from_record(record: dict) -> _TrialResult:
    """The :class:`_TrialResult` of a stored trial (``dataclasses.asdict`` of one)."""
    def target_run(run: dict) -> TargetRun:
        return TargetRun(**{**run, "episodes": [EpisodeRecord(**e) for e in run["episodes"]]})

    return _TrialResult(**{**record, "runs": [target_run(x) for x in record["runs"]],
                           "replay": [target_run(x) for x in record["replay"]]})


def _grown(detector: Detector, agent: ContinualAgent) -> Detector:
    """The detector of ``agent`` (its sources grown with the library) for the replay."""
    return detector if isinstance(detector, NoveltyDetector) else agent.detector


