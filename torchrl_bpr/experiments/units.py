"""The independent units a reuse run is cut into, and the selector of each method.

:func:`~torchrl_bpr.experiments.reuse_experiment` and
:func:`~torchrl_bpr.experiments.sample_size_experiment` cut their work into :class:`ReuseUnit`
s, run by :func:`run_reuse_unit`: the oracle's evaluation with the oracle's runs, BPR's
performance model with BPR's runs, each other method's runs, each sample size's fit and runs.
Each unit seeds itself, so an executor (:mod:`torchrl_bpr.executor`: worker processes, Ray
tasks) runs them anywhere, in any order, with the numbers of the run in one process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from ..baselines import (
    BeliefSelector,
    BPRSelector,
    OPSDRLSelector,
    OracleSelector,
    PRDRLSelector,
    ReuseSelector,
    auto_eps_u,
    default_eps_u,
    oracle_choice,
    performance_model,
)
from ..belief import BeliefConfig
from ..executor import Executor, SerialExecutor
from ..library import PolicyLibrary
from ..likelihoods.base import TransitionLikelihood
from ..rollout import EpisodeLog, evaluate_policies, make_batched_env, run_episodes
from .protocol_config import ReuseProtocol

__all__ = ["METHODS", "ReuseUnit", "ReuseUnitResult", "make_selector", "run_reuse_unit",
           "run_units", "unit_library"]

#: The methods of the paper's comparison, in the order of its tables (plus the oracle).
METHODS = ("ours", "bpr", "pr_drl", "ops_drl", "oracle")


def make_selector(
    method: str,
    library,
    *,
    performance: dict | None = None,
    eps_u: float | None = None,
    bpr_selection: str = "expected_return",
    oracle_index: torch.Tensor | None = None,
    likelihood: TransitionLikelihood | None = None,
    belief: BeliefConfig | None = None,
    belief_kwargs: dict | None = None,
    tie_break: str = "random",
) -> ReuseSelector:
    """The selector of ``method`` (one of :data:`METHODS`) for ``library``; "ours" filters
    with ``belief`` (or the settings ``belief_kwargs``, as
    :class:`~torchrl_bpr.baselines.BeliefSelector` takes them)."""
    if method == "ours":
        return BeliefSelector(library, likelihood, belief=belief, **(belief_kwargs or {}))
    if method == "bpr":
        if performance is None or eps_u is None:
            raise ValueError("BPR needs its performance model and eps_u")
        return BPRSelector(library, performance["mean"], eps_u=eps_u, selection=bpr_selection,
                           tie_break=tie_break)
    if method == "pr_drl":
        return PRDRLSelector(library, tie_break=tie_break)
    if method == "ops_drl":
        return OPSDRLSelector(library, tie_break=tie_break)
    if method == "oracle":
        if oracle_index is None:
            raise ValueError("the oracle needs its per-env policy index")
        return OracleSelector(library, index=oracle_index)
    raise ValueError(f"unknown method {method!r}; choose from {METHODS}")


@dataclass
class ReuseUnit:
    """One independent unit of :func:`~torchrl_bpr.experiments.reuse_experiment` or
    :func:`~torchrl_bpr.experiments.sample_size_experiment` (:func:`run_reuse_unit`): the
    oracle's evaluation, one method's runs on every (target, trial), or both.

    A method's runs are one batched env of ``n_targets * trials`` sub-envs seeded ``seed``
    (sub-env ``i * trials + r`` is target i, trial r) and one selector whose draws are seeded
    ``seed``; the oracle's evaluation is seeded ``seed + 1`` and BPR's performance model (made
    in BPR's unit) ``seed + 2``. So each unit's numbers depend on its fields alone, and the
    units can run in any order and anywhere. They are not split further by target or trial:
    a selector draws for all its rows from one generator, and a model's batched matrix products
    differ in the last bits with the batch size, so a split run would not be the same run.

    ``library`` is the :class:`~torchrl_bpr.PolicyLibrary` or the folder it is loaded from (a
    worker process or a Ray task loads it there). ``protocol``: the run's settings
    (:class:`~torchrl_bpr.experiments.ReuseProtocol`); ``belief``: "ours"'s
    (:class:`~torchrl_bpr.BeliefConfig`). ``oracle``: evaluate every library policy on
    every target first (its returns are in the result; the oracle's method needs them, or
    ``oracle_returns``). ``method``: the method to run, or ``None``. ``fit``: refit the
    observation model first (:meth:`~torchrl_bpr.PolicyLibrary.fitted_likelihood` keyword
    arguments: ``samples``, ``likelihood``, ``likelihood_config``), a sample-size unit.
    """

    domain: str
    library: Any
    targets: list[dict]
    protocol: ReuseProtocol
    method: str | None = None
    oracle: bool = False
    oracle_returns: torch.Tensor | None = None
    likelihood: TransitionLikelihood | None = None
    fit: dict | None = None
    belief: BeliefConfig = field(default_factory=BeliefConfig)

    @property
    def unit_name(self) -> str:
        parts = (["oracle evaluation"] if self.oracle else []) + (
            [self.method if self.fit is None else f"{self.method} N={self.fit['samples']}"]
            if self.method else [])
        return " + ".join(parts)


@dataclass
class ReuseUnitResult:
    """What a :class:`ReuseUnit` measured: the oracle's returns (when it evaluated them), the
    method's :class:`~torchrl_bpr.rollout.EpisodeLog`, BPR's performance model and eps_U, the
    stage timings and a refitted model's fit time."""

    oracle_returns: torch.Tensor | None = None
    log: EpisodeLog | None = None
    performance: dict | None = None
    eps_u: float | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    fit_seconds: float | None = None


def run_reuse_unit(unit: ReuseUnit) -> ReuseUnitResult:
    """Run a :class:`ReuseUnit` (in this process, a worker process or a Ray task)."""
    p, domain, targets = unit.protocol, unit.domain, unit.targets
    library = (unit.library if isinstance(unit.library, PolicyLibrary)
               else PolicyLibrary.load(unit.library))
    out = ReuseUnitResult()
    oracle_returns = unit.oracle_returns
    if unit.oracle:
        t0 = time.perf_counter()
        oracle_returns = evaluate_policies(
            domain, targets, library, episodes=p.oracle_episodes, gamma=p.gamma,
            seed=p.seed + 1, compact=p.compact)["returns"]
        out.oracle_returns = oracle_returns
        out.seconds["oracle_evaluation"] = time.perf_counter() - t0
    method = unit.method
    if method is None:
        return out
    likelihood = unit.likelihood
    if unit.fit is not None:
        t0 = time.perf_counter()
        likelihood = library.fitted_likelihood(**unit.fit)
        out.fit_seconds = time.perf_counter() - t0
    if method == "bpr":
        _bpr_model(unit, library, out)
    t0 = time.perf_counter()
    trials = p.trials
    run_oracle = None
    if method == "oracle":
        if oracle_returns is None:
            raise ValueError("the oracle's unit needs the oracle's evaluation (oracle=True or "
                             "oracle_returns)")
        run_oracle = oracle_choice(oracle_returns.mean(-1)).repeat_interleave(trials)
    selector = make_selector(
        method, library, performance=out.performance, eps_u=out.eps_u,
        bpr_selection=p.bpr_selection, oracle_index=run_oracle, likelihood=likelihood,
        belief=unit.belief, tie_break=p.tie_break)
    env = make_batched_env(domain, [t for t in targets for _ in range(trials)], seed=p.seed)
    out.log = run_episodes(env, selector, p.episodes, gamma=p.gamma, seed=p.seed,
                           compact=p.compact)
    out.seconds[method] = time.perf_counter() - t0
    return out


def _bpr_model(unit: ReuseUnit, library: PolicyLibrary, out: ReuseUnitResult) -> None:
    """BPR's performance model and eps_U into ``out`` (BPR's unit makes them)."""
    p, domain = unit.protocol, unit.domain
    t0 = time.perf_counter()
    out.performance = performance_model(domain, library, episodes=p.bpr_model_episodes,
                                        gamma=p.gamma, seed=p.seed + 2, compact=p.compact)
    if p.eps_u == "auto":
        out.eps_u = auto_eps_u(out.performance["mean"])
    elif p.eps_u is None:
        out.eps_u = default_eps_u(domain, out.performance["mean"])
    else:
        out.eps_u = float(p.eps_u)
    out.seconds["bpr_model"] = time.perf_counter() - t0


def run_units(units: list[ReuseUnit], executor: Executor | None,
              report: Callable[[ReuseUnit, ReuseUnitResult], Any]) -> list[ReuseUnitResult]:
    """The units' results, in order; ``report`` is called on each as it comes (in this
    process: after each unit; elsewhere: once they are all back)."""
    if executor is None or isinstance(executor, SerialExecutor):
        results = []
        for unit in units:
            results.append(run_reuse_unit(unit))
            report(unit, results[-1])
        return results
    results = executor.map(run_reuse_unit, units)
    for unit, result in zip(units, results):
        report(unit, result)
    return results


def unit_library(library, library_dir, executor: Executor | None):
    """What a unit carries: the library itself in this process, else the folder it is loaded
    from where there is one (a copy of a large library per unit costs more than a load)."""
    in_process = executor is None or isinstance(executor, SerialExecutor)
    return library if in_process or library_dir is None else Path(library_dir).absolute()
