"""The continual-learning experiment's results: the trials gathered (:class:`ContinualTrials`),
``results.json`` of the trials (:func:`continual_results`) and of ``--detect-only``
(:func:`detection_results`), and their tables (:func:`format_tables`, Table 5 and the per-target
detail; :func:`format_detection`). :mod:`torchrl_bpr.experiments.continual_trials` runs the
trials and re-exports these names.

Examples:
    >>> import torch
    >>> final_stats(torch.tensor([[[0.0, 1.0], [0.0, 3.0]]]))["final_return"]
    2.0
    >>> table_methods(scratch=False)
    ('bpr', 'ours')
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..continual import ContinualConfig, Detector, TargetRun, TrainerLearner
from ..library import PolicyLibrary
from ..presets import SourceTraining
from .protocol import ReuseRun, run_info, summarise
from .results import format_method_table, format_row_table, target_params, target_vectors
from .stats import compare_runs, distinct_runs, standard_error, summarise_returns

__all__ = [
    "ContinualTrials",
    "continual_methods",
    "continual_results",
    "detection_results",
    "final_stats",
    "format_detection",
    "format_tables",
    "new_entry_identification",
    "table_methods",
]

#: How the continual runs' ``identification_steps`` are counted (recorded beside them).
IDENTIFICATION_DEFINITION = ("steps of the last reuse phase until the belief's argmax is the new "
                             "entry (or, without learning, the hindsight-best library policy) "
                             "and stays there")
#: What ``results.json``'s ``replay`` holds (recorded in it).
REPLAY_DESCRIPTION = ("after each trial, the grown library reused on every target again (fresh "
                      "belief, no learning); correct source: the hindsight-best entry of the "
                      "grown library")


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
            "warm_start": learner.warm_start,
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
