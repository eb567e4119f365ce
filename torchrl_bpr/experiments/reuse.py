"""The paper's reuse protocol: every method, K episodes per target task, T trials, one harness.

:func:`reuse_experiment` runs, for a library and a list of target tasks, under a
:class:`~torchrl_bpr.experiments.ReuseProtocol` (and "ours"'s :class:`~torchrl_bpr.BeliefConfig`):

1. the oracle's evaluation: every source policy on every target
   (:func:`~torchrl_bpr.rollout.evaluate_policies`), whose best policy per target is the
   oracle's choice and the *correct source* of the target;
2. BPR's performance model: every source policy on every source task
   (:func:`~torchrl_bpr.baselines.performance_model`, paper: 100 episodes per pair);
3. each method on all (target, trial) pairs at once, one batched env of
   ``n_targets * trials`` sub-envs (:func:`~torchrl_bpr.rollout.run_episodes`), with fresh
   state per run;

and :func:`summarise` turns it into the ``methods`` block of ``results.json``, :func:`run_info`
into its per-target facts. The work is cut into independent units
(:mod:`~torchrl_bpr.experiments.units`), which an executor runs anywhere.

The correct source is the oracle's choice: what a reuse method should end up acting with,
defined for every domain without a distance over task parameters of mixed units (Ant's goal
and gear). The source nearest in parameter space (each parameter scaled by its spread over
the sources) is recorded beside it (``nearest_source``), and ``correct_source="nearest"``
switches to it; on the paper's near-target lists the two agree.

Examples:
    >>> from torchrl_bpr.experiments import ReuseProtocol, reuse_experiment, summarise, toy_library
    >>> lib = toy_library(samples=60)
    >>> protocol = ReuseProtocol(episodes=2, trials=2, bpr_model_episodes=2, oracle_episodes=1)
    >>> run = reuse_experiment("nav2d", lib, [{"goal": (10.5, 10.0)}, {"goal": (-7.0, -7.5)}],
    ...                        protocol=protocol)
    >>> sorted(summarise(run)), run.correct_source.tolist(), run.config["belief"]["floor"]
    (['bpr', 'ops_drl', 'oracle', 'ours', 'pr_drl'], [0, 2], 0.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from .. import envs
from ..baselines import BeliefSelector, oracle_choice
from ..belief import BeliefConfig
from ..executor import Executor
from ..likelihoods.base import TransitionLikelihood
from ..presets import recorded_family
from ..rollout import EpisodeLog, identification_steps, make_batched_env, run_episodes
from .protocol_config import ReuseProtocol, run_config, run_settings
from .stats import compare_runs, selection_rates, summarise_returns
from .units import METHODS, ReuseUnit, ReuseUnitResult, run_units, unit_library

__all__ = ["ReuseRun", "nearest_source", "reuse_experiment", "run_info",
           "source_identification", "summarise"]


def nearest_source(domain: str, targets: Sequence[dict], sources: Sequence[dict]) -> torch.Tensor:
    """``[n_targets]`` index of the source nearest each target in scaled parameter space.

    Each coordinate of ``TaskFamily.as_vector`` is divided by its standard deviation over the
    sources (1 where they all agree), so goals in metres and gears in hundreds weigh alike.

    Examples:
        >>> nearest_source("nav2d", [{"goal": (9.0, -7.0)}],
        ...                [{"goal": (10.0, 10.0)}, {"goal": (8.0, -8.0)}]).tolist()
        [1]
    """
    info = envs.get_domain(domain)
    t = torch.tensor([info.as_vector(x) for x in targets], dtype=torch.float64)
    s = torch.tensor([info.as_vector(x) for x in sources], dtype=torch.float64)
    scale = s.std(0, unbiased=False) if s.shape[0] > 1 else torch.ones(s.shape[1])
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    return torch.cdist(t / scale, s / scale).argmin(-1)


@dataclass
class ReuseRun:
    """Everything :func:`reuse_experiment` measured (``logs[name]`` has batch ``n_targets * trials``,
    target-major: run ``i * trials + r`` is target i, trial r)."""

    domain: str
    targets: list[dict]
    episodes: int
    trials: int
    logs: dict[str, EpisodeLog]
    oracle_returns: torch.Tensor  # [n_targets, n_policies, oracle_episodes] undiscounted
    oracle_index: torch.Tensor  # [n_targets]
    nearest: torch.Tensor  # [n_targets]
    correct_source: torch.Tensor  # [n_targets]
    performance: dict | None
    eps_u: float | None
    config: dict
    seconds: dict[str, float] = field(default_factory=dict)

    def returns(self, method: str) -> torch.Tensor:
        """``[n_targets, trials, K]`` undiscounted returns of ``method``."""
        return self.logs[method].returns.reshape(len(self.targets), self.trials, self.episodes)

    @property
    def run_correct(self) -> torch.Tensor:
        """``[n_targets * trials]`` correct source of each run."""
        return self.correct_source.repeat_interleave(self.trials)


def checked_targets(domain: str, targets: Sequence[dict]) -> list[dict]:
    """``targets`` checked against the domain's task parameters (at least one)."""
    targets = [envs.get_domain(domain).check_task(dict(t)) for t in targets]
    if not targets:
        raise ValueError("no target tasks")
    return targets


def reuse_experiment(
    domain: str,
    library,
    targets: Sequence[dict],
    *,
    protocol: ReuseProtocol | None = None,
    belief: BeliefConfig | None = None,
    methods: Sequence[str] = METHODS,
    likelihood: TransitionLikelihood | None = None,
    oracle_returns: torch.Tensor | None = None,
    progress: Callable[[str], Any] | None = None,
    executor: Executor | None = None,
    library_dir: str | Path | None = None,
    belief_kwargs: dict | None = None,
    **settings: Any,
) -> ReuseRun:
    """Run ``methods`` on every target for K episodes over T trials.

    All methods see the same env seeds (the protocol's ``seed``; trial r of target i is sub-env
    ``i * trials + r``), so their runs are paired.

    Args:
        domain: the task family.
        library: the :class:`~torchrl_bpr.PolicyLibrary` of source tasks.
        targets: the target tasks (parameter dicts).

    Keyword Args:
        protocol: the run's settings (:class:`~torchrl_bpr.experiments.ReuseProtocol`: K, T,
            the seed, gamma, BPR's model and eps_U, the oracle's episodes, the correct source,
            ...; default: the paper's). Its fields are also accepted as keywords instead
            (``episodes=10``), which build it; both at once are refused.
        belief: "ours"'s belief (:class:`~torchrl_bpr.BeliefConfig`), or its fields as the
            dict ``belief_kwargs`` (not both).
        methods: any of :data:`~torchrl_bpr.experiments.METHODS`.
        likelihood: replaces the library's observation model for "ours" (sample-size sweeps).
        oracle_returns: ``[n_targets, n_policies, E]`` returns of an earlier oracle evaluation
            of the same targets and library (``ReuseRun.oracle_returns``), to skip it.
        progress: called with a line of text after each stage (the recipes print it).
        executor: where the units run (:mod:`torchrl_bpr.executor`; default: one after another
            in this process): the oracle's evaluation with the oracle's runs, BPR's performance
            model with BPR's runs, and each other method's runs
            (:class:`~torchrl_bpr.experiments.units.ReuseUnit`). Each unit is seeded on its
            own, so the run is the same wherever they run.
        library_dir: the folder ``library`` was loaded from: units that run elsewhere load it
            there instead of receiving a copy (on a cluster, a path every node sees).
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {METHODS}")
    p, belief = run_settings(protocol, belief, settings, belief_kwargs, owner="reuse_experiment")
    targets = checked_targets(domain, targets)
    n_targets = len(targets)
    if oracle_returns is not None and tuple(oracle_returns.shape[:2]) != (n_targets, len(library)):
        raise ValueError(f"oracle_returns has shape {tuple(oracle_returns.shape)}, expected "
                         f"[{n_targets}, {len(library)}, E]")
    nearest = nearest_source(domain, targets, [t.params for t in library.tasks])
    source = unit_library(library, library_dir, executor)

    def unit(method: str | None, **kw) -> ReuseUnit:
        return ReuseUnit(domain, source, targets, p, method=method, belief=belief,
                         likelihood=likelihood if method == "ours" else None, **kw)

    evaluate = oracle_returns is None
    units = [unit("oracle" if "oracle" in methods else None, oracle=True)] if evaluate else []
    units += [unit(m, oracle_returns=oracle_returns if m == "oracle" else None)
              for m in methods if not (evaluate and m == "oracle")]
    report = _reporter(progress or (lambda _msg: None), p, n_targets, len(library), nearest)
    results = run_units(units, executor, report)
    if evaluate:
        oracle_returns = results[0].oracle_returns
    return _reuse_run(domain, targets, p, belief, methods, units, results, oracle_returns,
                      nearest)


def _reporter(say: Callable[[str], Any], p: ReuseProtocol, n_targets: int, n_sources: int,
              nearest: torch.Tensor) -> Callable[[ReuseUnit, ReuseUnitResult], None]:
    """What :func:`reuse_experiment` says as each unit comes back."""

    def report(u: ReuseUnit, r: ReuseUnitResult) -> None:
        if r.oracle_returns is not None:
            index = oracle_choice(r.oracle_returns.mean(-1))
            say(f"oracle evaluation: {n_targets} targets x {n_sources} policies x "
                f"{p.oracle_episodes} episodes in {r.seconds['oracle_evaluation']:.1f}s")
            say(f"oracle choice per target {index.tolist()} (nearest source "
                f"{nearest.tolist()}); correct source = {p.correct_source}")
        if r.performance is not None:
            say(f"BPR performance model: {n_sources}x{n_sources} pairs x "
                f"{p.bpr_model_episodes} episodes in {r.seconds['bpr_model']:.1f}s; eps_U = "
                f"{r.eps_u:g}")
        if u.method is not None:
            say(f"{u.method}: {n_targets} targets x {p.trials} trials x {p.episodes} episodes "
                f"in {r.seconds[u.method]:.1f}s, mean return {r.log.returns.mean():.2f}")

    return report


def _reuse_run(domain: str, targets: list[dict], p: ReuseProtocol, belief: BeliefConfig,
               methods: Sequence[str], units: list[ReuseUnit], results: list[ReuseUnitResult],
               oracle_returns: torch.Tensor, nearest: torch.Tensor) -> ReuseRun:
    """The :class:`ReuseRun` of the units' results."""
    oracle_index = oracle_choice(oracle_returns.mean(-1))
    correct = oracle_index if p.correct_source == "oracle" else nearest
    by_method = {u.method: r for u, r in zip(units, results) if u.method is not None}
    bpr = by_method.get("bpr")
    performance, eps = (bpr.performance, bpr.eps_u) if bpr is not None else (None, None)
    seconds = {key: r.seconds[key] for key in ("oracle_evaluation", "bpr_model")
               for r in results if key in r.seconds}
    seconds.update({m: by_method[m].seconds[m] for m in methods})
    return ReuseRun(domain=domain, targets=targets, episodes=p.episodes, trials=p.trials,
                    logs={m: by_method[m].log for m in methods},
                    oracle_returns=oracle_returns, oracle_index=oracle_index,
                    nearest=nearest, correct_source=correct, performance=performance,
                    eps_u=eps, config=run_config(p, belief, methods, eps), seconds=seconds)


def summarise(run: ReuseRun, *, seed: int | None = None) -> dict[str, dict]:
    """The ``methods`` block of ``results.json``: one summary per method run.

    Every method gets :func:`~torchrl_bpr.experiments.stats.summarise_returns` and
    :func:`~torchrl_bpr.experiments.stats.selection_rates`; "ours" adds
    ``identification_steps_median`` (over the identified runs, the usual median; ``None`` if
    none),
    ``identification_steps`` per run and ``correct_source_rate`` (the fraction of runs whose
    belief argmax ends on the correct source and stays there); every other method run beside
    "ours" gets ``vs_ours``, the paired bootstrap of ours minus it. Every method also gets
    ``executed_steps`` (sub-env steps its loop ran) and ``recorded_steps`` (those inside some
    env's K episodes; the same number in the compacted loop).
    """
    seed = run.config.get("seed", 0) if seed is None else seed
    correct = run.run_correct
    out: dict[str, dict] = {}
    for method, log in run.logs.items():
        summary = summarise_returns(run.returns(method), seed=seed)
        summary.update(selection_rates(log.policy_index, log.episode, run.episodes, correct))
        if log.belief is not None:
            ident = identification_steps(log.belief, log.episode >= 0, correct)
            found = ident[~ident.isnan()]
            # The usual median (the mean of the two middle values for an even count), not
            # torch.median's lower middle value.
            summary["identification_steps_median"] = (
                float(found.quantile(0.5)) if found.numel() else None)
            summary["identification_steps"] = [None if math.isnan(v) else v for v in ident.tolist()]
            summary["correct_source_rate"] = float((~ident.isnan()).double().mean())
        summary["seconds"] = run.seconds.get(method)
        # Sub-env steps run against those recorded: equal in the compacted loop; the
        # full-batch loop steps finished envs until its slowest env is done.
        summary["executed_steps"] = log.executed_steps
        summary["recorded_steps"] = log.recorded_steps
        out[method] = summary
    if "ours" in run.logs:
        for method in run.logs:
            if method != "ours":
                out[method]["vs_ours"] = compare_runs(run.returns("ours"), run.returns(method),
                                                      seed=seed)
    return out


def source_identification(
    library, *, domain=None, episodes: int = 1, trials: int = 2, seed: int = 30_000,
    belief: BeliefConfig | None = None, belief_kwargs: dict | None = None,
) -> list[dict]:
    """Each source task as a target, on episode seeds that trained and chose nothing: how fast
    does the method's belief settle on the source itself?

    ``trials`` runs of ``episodes`` episodes of "ours" per source task (env seeds from
    ``seed``; the source recipe's evaluations use 10_000 + i and 20_000 + i). Returns one dict
    per source task: ``identification_steps`` per run (``None`` where the belief does not end
    on the source), their median ``identification_steps_median`` and ``correct_source_rate``.
    This uses source-task data only, so it can judge an observation model without a target.
    ``domain`` defaults to the library's recorded one when that is a registered name;
    ``belief`` (or its fields as ``belief_kwargs``) is the method's belief.
    """
    if domain is None:
        # The library's recorded domain is data: only a registered name is taken from it.
        if recorded_family(library.domain) is None:
            raise ValueError(f"the library records the domain {library.domain!r}, which is not "
                             "a registered family name: pass domain= (a recorded "
                             "'module:ATTR' is never imported)")
        domain = library.domain
    n = len(library)
    tasks = [dict(t.params) for t in library.tasks for _ in range(trials)]
    env = make_batched_env(domain, tasks, seed=seed)
    log = run_episodes(env, BeliefSelector(library, belief=belief, **(belief_kwargs or {})),
                       episodes, seed=seed)
    correct = torch.arange(n).repeat_interleave(trials)
    ident = identification_steps(log.belief, log.episode >= 0, correct).reshape(n, trials)
    out = []
    for i, task in enumerate(library.tasks):
        found = ident[i][~ident[i].isnan()]
        out.append({
            "task": task.name,
            "identification_steps": [None if math.isnan(v) else v for v in ident[i].tolist()],
            "identification_steps_median": float(found.quantile(0.5)) if found.numel() else None,
            "correct_source_rate": float((~ident[i].isnan()).double().mean()),
        })
    return out


def run_info(run: ReuseRun) -> dict:
    """The per-target facts of a run for ``results.json``: the oracle's evaluation and choice,
    the nearest and the correct source of each target, BPR's model and the stage timings."""
    perf = run.performance
    return {
        "target_params": [{k: list(v) if isinstance(v, tuple) else v for k, v in t.items()}
                          for t in run.targets],
        "oracle_choice": run.oracle_index.tolist(),
        "nearest_source": run.nearest.tolist(),
        "correct_source": run.correct_source.tolist(),
        "correct_source_definition": run.config["correct_source"],
        "oracle_and_nearest_agree": bool((run.oracle_index == run.nearest).all()),
        "oracle_mean_returns": run.oracle_returns.mean(-1).tolist(),
        "bpr_performance_model": None if perf is None else {
            "mean": perf["mean"].tolist(), "std": perf["std"].tolist(),
            "undiscounted_mean": perf["undiscounted_mean"].tolist(),
            "episodes": perf["episodes"], "eps_u": run.eps_u,
        },
        "stage_seconds": dict(run.seconds),
    }
