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
import math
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
from .protocol import ReuseRun, run_info, summarise
from .results import format_method_table, format_row_table, target_params, target_vectors
from .stats import compare_runs, distinct_runs, standard_error, summarise_returns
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

#: How the continual runs' ``identification_steps`` are counted (recorded beside them).
IDENTIFICATION_DEFINITION = ("steps of the last reuse phase until the belief's argmax is the new "
                             "entry (or, without learning, the hindsight-best library policy) "
                             "and stays there")
#: What ``results.json``'s ``replay`` holds (recorded in it).
REPLAY_DESCRIPTION = ("after each trial, the grown library reused on every target again (fresh "
                      "belief, no learning); correct source: the hindsight-best entry of the "
                      "grown library")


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


def detection_results(domain: str, targets: Sequence[dict], detection: dict,
                      detectors: dict[str, Detector], settings: ContinualConfig, *,
                      target_set: str, expected: str | None, library: PolicyLibrary,
                      library_path: Path, threads: int, command: str) -> dict:
    """``results.json`` of ``--detect-only`` (without ``wall_seconds``): the common keys (the
    reuse episodes as method ``reuse``), ``novelty`` (each detector's thresholds and how they
    were set), ``detection`` (per detector: learning phases started / runs, and per target
    and trial the episode count at which one would start) and ``per_target`` (with each
    episode's settled source and its mean per-step log-likelihood under that source's model,
    ``settled_log_likelihood``)."""
    vectors = target_vectors(domain, targets)
    returns = detection["returns"]
    n, trials, _ = returns.shape
    summary = {}
    for name, per_target in detection["detected_after"].items():
        flat = [d for row in per_target for d in row]
        started = sum(d is not None for d in flat)
        summary[name] = {"learning_phases": started, "runs": len(flat),
                         "rate": started / len(flat),
                         "detected_after": [d for d in flat if d is not None]}
    return {
        "domain": domain,
        "recipe": "continual",
        "mode": "detect_only",
        "episodes": settings.episodes,
        "trials": trials,
        "targets": vectors,
        "target_params": target_params(domain, targets),
        "target_set": target_set,
        "expected": expected,
        "methods": {"reuse": summarise_returns(returns, seed=settings.seed)},
        "config": {**settings.to_dict(), "library": str(library_path),
                   "library_tasks": library.names, "threads": threads, "command": command,
                   "detect_only": True},
        "novelty": {name: d.record() for name, d in detectors.items()},
        "detection": summary,
        "per_target": [{
            "target": vec,
            "detected_after": {name: detection["detected_after"][name][i]
                               for name in detectors},
            "returns": returns[i].tolist(),
            "settled_source": detection["sources"][i],
            "settled_log_likelihood": detection["log_likelihood"][i],
        } for i, vec in enumerate(vectors)],
    }


def format_detection(results: dict) -> str:
    """The detectors' table: learning phases started / runs, and per target."""
    names = list(results["detection"])
    rows = [[t["target"], *[",".join("-" if d is None else str(d)
                                     for d in t["detected_after"][name]) for name in names]]
            for t in results["per_target"]]
    total = ", ".join(f"{name}: {s['learning_phases']}/{s['runs']}"
                      for name, s in results["detection"].items())
    return "\n".join([
        f"\n{results['target_set']} targets: learning phases started / runs: {total}",
        format_row_table(["target", *[f"{name}: learning after episode" for name in names]],
                         rows)])


@dataclass
class ContinualTrials:
    """The agent's trials over the targets (target-major lists: ``runs[i][r]`` is target i of
    trial r).

    Attributes:
        ours: ``[n_targets, trials, K]`` reuse returns of the agent.
        scratch: ``[n_targets, trials, K]`` returns of the scratch policies (zeros when not run).
        runs: the agent's :class:`~torchrl_bpr.continual.TargetRun` per target and trial.
        replay: the grown library's runs on every target again, no learning.
        scratch_training: per target and trial, the scratch policy's training (``None``: not run).
        events: the agents' events, each with its ``trial``.
        agent_seconds: wall time of the agents and their replays.
        scratch_seconds: wall time of the scratch policies.
    """

    ours: torch.Tensor
    scratch: torch.Tensor
    runs: list[list[TargetRun]]
    replay: list[list[TargetRun]]
    scratch_training: list[list[dict | None]]
    events: list[dict]
    agent_seconds: float = 0.0
    scratch_seconds: float = 0.0

    def flat(self) -> list[TargetRun]:
        """The agent's runs, target-major."""
        return [run for per_target in self.runs for run in per_target]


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


def final_stats(returns: torch.Tensor) -> dict:
    """Table 5's number: the return of the last (K-th) episode, over targets and trials.

    ``final_stderr`` is over the distinct runs (:func:`~torchrl_bpr.experiments.stats.distinct_runs`:
    a trial that repeats a target's earlier trial exactly over all K episodes counts once), the
    rule of ``summarise_returns``, whose ``stderr_over`` / ``distinct_runs`` it also returns;
    the mean, ``final_std`` and ``per_target_final`` are over all runs."""
    returns = torch.as_tensor(returns, dtype=torch.float64)
    last = returns[..., -1]  # [n_targets, trials]
    keep, over = distinct_runs(returns)
    n = last.numel()
    return {
        "final_return": float(last.mean()),
        "final_stderr": float(standard_error(last.reshape(-1)[keep])),
        "final_std": float(last.std(unbiased=True)) if n > 1 else 0.0,
        "per_target_final": last.mean(-1).tolist(),
        "stderr_over": over,
        "distinct_runs": int(keep.sum()),
    }


def _median(values):
    found = torch.tensor([v for v in values if v is not None and not math.isnan(v)],
                         dtype=torch.float64)
    return float(found.quantile(0.5)) if found.numel() else None


def continual_methods(trials: ContinualTrials, fixed_run: ReuseRun, *, seed: int,
                      scratch: bool = True) -> dict[str, dict]:
    """The ``methods`` block: ``ours`` (the agent), ``bpr``, ``scratch`` (when run),
    ``ours_fixed`` and ``oracle_fixed`` (the fixed library), each with Table 5's final-episode
    numbers and the paired comparisons with ``ours`` (all episodes and the final one)."""
    fixed = summarise(fixed_run)
    flat = trials.flat()
    ident = [x.identification_steps for x in flat]
    ours = summarise_returns(trials.ours, seed=seed)
    ours.update(final_stats(trials.ours))
    ours.update({
        "identification_steps_median": _median(ident),
        "identification_steps": [None if math.isnan(v) else v for v in ident],
        "correct_source_rate": float(sum(not math.isnan(v) for v in ident) / len(ident)),
        "identification_definition": IDENTIFICATION_DEFINITION,
        "learned_rate": float(sum(x.learned for x in flat) / len(flat)),
        "rejected_rate": float(sum(x.rejected > 0 for x in flat) / len(flat)),
        "detected_after": [x.detected_after for x in flat],
        **new_entry_identification(trials),
        "learning_frames": [x.learning[0]["frames"] if x.learning else None for x in flat],
        "seconds": trials.agent_seconds,
    })
    methods = {"ours": ours, "bpr": dict(fixed["bpr"])}
    if scratch:
        methods["scratch"] = summarise_returns(trials.scratch, seed=seed)
        methods["scratch"].update(final_stats(trials.scratch))
        methods["scratch"].update({
            "training": [info for per_target in trials.scratch_training for info in per_target],
            "seconds": trials.scratch_seconds})
    methods.update({"ours_fixed": dict(fixed["ours"]), "oracle_fixed": dict(fixed["oracle"])})
    for name, source in (("bpr", "bpr"), ("ours_fixed", "ours"), ("oracle_fixed", "oracle")):
        methods[name].update(final_stats(fixed_run.returns(source)))
        if "vs_ours" in methods[name]:
            methods[name]["vs_ours_fixed"] = methods[name].pop("vs_ours")
    method_returns = {"bpr": fixed_run.returns("bpr"), "ours_fixed": fixed_run.returns("ours"),
                      "oracle_fixed": fixed_run.returns("oracle")}
    if scratch:
        method_returns["scratch"] = trials.scratch
    for name, returns in method_returns.items():
        methods[name]["vs_ours"] = compare_runs(trials.ours, returns, seed=seed)
        methods[name]["final_vs_ours"] = compare_runs(trials.ours[..., -1:], returns[..., -1:],
                                                      seed=seed)
    return methods


def new_entry_identification(trials: ContinualTrials) -> dict:
    """How often a learned entry is found afterwards: ``new_entries`` (runs that added one),
    ``new_entry_identified_rate`` (of those, the share whose reuse phase after learning ends
    with the belief settled on the new entry and staying there:
    ``TargetRun.identification_steps``) and ``replay_new_entry_identified_rate`` (the share
    where the replay of the grown library, fresh belief, settles on it); ``None`` without
    learned entries."""
    learned = [(run, replay) for runs, replays in zip(trials.runs, trials.replay)
               for run, replay in zip(runs, replays) if run.new_entry is not None]
    if not learned:
        return {"new_entries": 0, "new_entry_identified_rate": None,
                "replay_new_entry_identified_rate": None}
    return {
        "new_entries": len(learned),
        "new_entry_identified_rate": sum(not math.isnan(run.identification_steps)
                                         for run, _ in learned) / len(learned),
        "replay_new_entry_identified_rate": sum(replay.settled_on == run.new_entry
                                                for run, replay in learned) / len(learned),
    }


def _per_target(runs: list[list[TargetRun]], vectors: list, methods: dict,
                bpr_returns: torch.Tensor) -> list[dict]:
    out = []
    for i, vec in enumerate(vectors):
        row = runs[i]
        out.append({
            "target": vec,
            **{f"{m}_final": methods[m]["per_target_final"][i] for m in methods},
            "learned_rate": sum(run.learned for run in row) / len(row),
            "rejected": [run.rejected for run in row],
            "detected_after": [run.detected_after for run in row],
            "identification_steps": [run.summary()["identification_steps"] for run in row],
            "settled_on": [run.settled_on for run in row],
            "bar": [run.learning[0].get("bar") if run.learning else None for run in row],
            "new_policy_eval_return": [run.learning[0]["eval_return"] if run.learning else None
                                       for run in row],
            "library_size_after": [run.library_size_after for run in row],
            "bpr_returns": bpr_returns[i].tolist(),  # [trials][K], the figure's BPR curve
        })
    return out


def _replay(trials: ContinualTrials, vectors: list) -> dict:
    finals = [[run.returns[-1].item() for run in per_target] for per_target in trials.replay]
    return {
        "description": REPLAY_DESCRIPTION,
        "final_return": float(torch.tensor(finals).mean()),
        "per_target": [{
            "target": vec,
            "final_return": finals[i],
            "correct_source": [run.correct_source for run in trials.replay[i]],
            "learned_entry": [run.new_entry for run in trials.runs[i]],
            "identification_steps": [run.summary()["identification_steps"]
                                     for run in trials.replay[i]],
            "settled_on": [run.settled_on for run in trials.replay[i]],
        } for i, vec in enumerate(vectors)],
    }


def continual_results(domain: str, targets: Sequence[dict], trials: ContinualTrials,
                      fixed_run: ReuseRun, settings: ContinualConfig, *, threshold: float,
                      own_returns: torch.Tensor, training: SourceTraining,
                      learner: TrainerLearner, library: PolicyLibrary, library_path: Path,
                      threshold_given: bool, bpr_model_episodes: int, oracle_episodes: int,
                      scratch: bool, smoke: bool, threads: int, command: str,
                      detector: Detector | None = None) -> dict:
    """``results.json`` of the continual recipe (without ``figures`` and ``wall_seconds``):
    the common keys, ``threshold``, ``own_task_returns``, ``per_target``, ``runs``,
    ``replay``, ``fixed_library`` and ``events``; ``config`` holds the agent's ``settings``,
    the fixed library's protocol, the new policies' training and trainer, and the run's own
    settings (``smoke``, ``library``, ``threads``, ``scratch``, ``command``); ``novelty``, the
    novelty test's thresholds and how they were set (``detector.record()``), when given
    (``threshold`` is then its lowest source bound for the performance test)."""
    vectors = target_vectors(domain, targets)
    methods = continual_methods(trials, fixed_run, seed=settings.seed, scratch=scratch)
    return {
        "domain": domain,
        "recipe": "continual",
        "episodes": settings.episodes,
        "trials": trials.ours.shape[1],
        "targets": vectors,
        "target_params": target_params(domain, targets),
        "methods": methods,
        "config": {
            **settings.to_dict(), "threshold_given": threshold_given,
            "bpr_model_episodes": bpr_model_episodes, "oracle_episodes": oracle_episodes,
            "training": {**training.to_dict(), "likelihood": library.likelihood_kind,
                         "likelihood_config": library.likelihood_config.to_dict()},
            "trainer": learner.config.to_dict(), "max_frames": learner.max_frames,
            "smoke": smoke, "library": str(library_path), "library_tasks": library.names,
            "threads": threads, "scratch": scratch, "command": command,
        },
        # The settings a new task's model is fitted with: the library's, as train_sources
        # chose them (its record, when it has one).
        **({"observation_model": library.metadata["observation_model"]}
           if library.metadata.get("observation_model") else {}),
        "threshold": threshold,
        **({"novelty": detector.record()} if detector is not None else {}),
        "own_task_returns": own_returns.tolist(),
        "per_target": _per_target(trials.runs, vectors, methods, fixed_run.returns("bpr")),
        "runs": [{"trial": r, **run.summary()} for per_target in trials.runs
                 for r, run in enumerate(per_target)],
        "replay": _replay(trials, vectors),
        "fixed_library": run_info(fixed_run),
        "events": trials.events,
    }


def table_methods(scratch: bool = True) -> tuple[str, ...]:
    """Table 5's methods (BPR and ours), with scratch when it ran."""
    return ("bpr", "ours", "scratch") if scratch else ("bpr", "ours")


def format_tables(results: dict) -> str:
    """Table 5 (the final received return of :func:`table_methods`) and the per-target
    detail."""
    methods = table_methods(results["config"]["scratch"])
    table = {m: {"mean_return": results["methods"][m]["final_return"],
                 "stderr": results["methods"][m]["final_stderr"]} for m in methods}
    rows = []
    for t, rp in zip(results["per_target"], results["replay"]["per_target"]):
        idents = [v for v in t["identification_steps"] if v is not None]
        rows.append([
            t["target"], f"{t['ours_final']:.2f}", f"{t['bpr_final']:.2f}",
            f"{t.get('scratch_final', math.nan):.2f}", f"{t['learned_rate']:.2f}",
            ",".join("-" if d is None else str(d) for d in t["detected_after"]),
            "-" if not idents else f"{_median(idents):g}",
            f"{sum(rp['final_return']) / len(rp['final_return']):.2f}",
        ])
    return "\n".join([
        "\nfinal received return (episode K), mean ± stderr over targets and trials:",
        format_method_table({results["domain"]: table}, order=methods),
        "",
        format_row_table(["target", "ours final", "BPR final", "scratch", "learned",
                          "learning after episode", "ident. steps (median)",
                          "replay final"], rows),
    ])
