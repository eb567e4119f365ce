"""The paper's reuse protocol: every method, K episodes per target task, T trials, one harness.

:func:`reuse_experiment` runs, for a library and a list of target tasks:

1. the oracle's evaluation: every source policy on every target (:func:`evaluate_policies`),
   whose best policy per target is the oracle's choice and the *correct source* of the target;
2. BPR's performance model: every source policy on every source task
   (:func:`performance_model`, paper: 100 episodes per pair);
3. each method on all (target, trial) pairs at once, one batched env of
   ``n_targets * trials`` sub-envs (:func:`run_episodes`), with fresh state per run;

and :func:`summarise` turns it into the ``methods`` block of ``results.json``.
:func:`sample_size_experiment` runs it once per sample size of the observation model.

Both cut their work into independent units (:class:`ReuseUnit`, run by
:func:`run_reuse_unit`): the oracle's evaluation with the oracle's runs, BPR's performance model
with BPR's runs, each other method's runs, each sample size's fit and runs. Each unit seeds
itself, so an executor (:mod:`.executor`: worker processes, Ray tasks) runs them anywhere, in
any order, with the numbers of the run in one process.

The correct source is the oracle's choice: what a reuse method should end up acting with,
defined for every domain without a distance over task parameters of mixed units (Ant's goal
and gear). The source nearest in parameter space (each parameter scaled by its spread over
the sources) is recorded beside it (``nearest_source``), and ``correct_source="nearest"``
switches to it; on the paper's near-target lists the two agree.

Examples:
    >>> from torchrl_bpr.experiments import reuse_experiment, summarise, toy_library
    >>> lib = toy_library(samples=60)
    >>> run = reuse_experiment("nav2d", lib, [{"goal": (10.5, 10.0)}, {"goal": (-7.0, -7.5)}],
    ...                        episodes=2, trials=2, bpr_model_episodes=2, oracle_episodes=1)
    >>> sorted(summarise(run)), run.correct_source.tolist()
    (['bpr', 'ops_drl', 'oracle', 'ours', 'pr_drl'], [0, 2])
"""

from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from .. import envs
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
from ..belief import DEFAULT_EVIDENCE_CAP
from ..executor import Executor, SerialExecutor
from ..library import PolicyLibrary
from ..likelihoods.base import TransitionLikelihood
from ..likelihoods.selection import candidate_summaries
from ..presets import get_family, recorded_family
from ..rollout import (
    EpisodeLog,
    evaluate_policies,
    identification_steps,
    make_batched_env,
    run_episodes,
)
from .stats import compare_runs, selection_rates, summarise_returns

__all__ = [
    "METHODS",
    "ReuseRun",
    "evaluate_policies",
    "nearest_source",
    "performance_model",
    "RUN_MODELS",
    "ReuseUnit",
    "ReuseUnitResult",
    "refit_likelihood",
    "reuse_experiment",
    "run_reuse_unit",
    "run_info",
    "run_observation_model",
    "sample_size_experiment",
    "source_identification",
    "summarise",
]

#: The methods of the paper's comparison, in the order of its tables (plus the oracle).
METHODS = ("ours", "bpr", "pr_drl", "ops_drl", "oracle")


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


def make_selector(
    method: str,
    library,
    *,
    performance: dict | None = None,
    eps_u: float | None = None,
    bpr_selection: str = "expected_return",
    oracle_index: torch.Tensor | None = None,
    likelihood: TransitionLikelihood | None = None,
    belief_kwargs: dict | None = None,
    tie_break: str = "random",
) -> ReuseSelector:
    """The selector of ``method`` (one of :data:`METHODS`) for ``library``."""
    if method == "ours":
        return BeliefSelector(library, likelihood, **(belief_kwargs or {}))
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
    """One independent unit of :func:`reuse_experiment` or :func:`sample_size_experiment`
    (:func:`run_reuse_unit`): the oracle's evaluation, one method's runs on every (target,
    trial), or both.

    A method's runs are one batched env of ``n_targets * trials`` sub-envs seeded ``seed``
    (sub-env ``i * trials + r`` is target i, trial r) and one selector whose draws are seeded
    ``seed``; the oracle's evaluation is seeded ``seed + 1`` and BPR's performance model (made
    in BPR's unit) ``seed + 2``. So each unit's numbers depend on its fields alone, and the
    units can run in any order and anywhere. They are not split further by target or trial:
    a selector draws for all its rows from one generator, and a model's batched matrix products
    differ in the last bits with the batch size, so a split run would not be the same run.

    ``library`` is the :class:`~torchrl_bpr.PolicyLibrary` or the folder it is loaded from (a
    worker process or a Ray task loads it there). ``oracle``: evaluate every library policy on
    every target first (its returns are in the result; the oracle's method needs them, or
    ``oracle_returns``). ``method``: the method to run, or ``None``. ``fit``: refit the
    observation model first (:meth:`~torchrl_bpr.PolicyLibrary.fitted_likelihood` keyword
    arguments: ``samples``, ``likelihood``, ``likelihood_config``), a sample-size unit.
    ``protocol``: the run's settings (:func:`reuse_experiment`'s keyword arguments).
    """

    domain: str
    library: Any
    targets: list[dict]
    protocol: dict
    method: str | None = None
    oracle: bool = False
    oracle_returns: torch.Tensor | None = None
    likelihood: TransitionLikelihood | None = None
    fit: dict | None = None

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
            domain, targets, library, episodes=p["oracle_episodes"], gamma=p["gamma"],
            seed=p["seed"] + 1, compact=p["compact"])["returns"]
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
        t0 = time.perf_counter()
        out.performance = performance_model(domain, library, episodes=p["bpr_model_episodes"],
                                            gamma=p["gamma"], seed=p["seed"] + 2,
                                            compact=p["compact"])
        eps_u = p["eps_u"]
        if eps_u == "auto":
            out.eps_u = auto_eps_u(out.performance["mean"])
        elif eps_u is None:
            out.eps_u = default_eps_u(domain, out.performance["mean"])
        else:
            out.eps_u = float(eps_u)
        out.seconds["bpr_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    trials = p["trials"]
    run_oracle = None
    if method == "oracle":
        if oracle_returns is None:
            raise ValueError("the oracle's unit needs the oracle's evaluation (oracle=True or "
                             "oracle_returns)")
        run_oracle = oracle_choice(oracle_returns.mean(-1)).repeat_interleave(trials)
    selector = make_selector(
        method, library, performance=out.performance, eps_u=out.eps_u,
        bpr_selection=p["bpr_selection"], oracle_index=run_oracle, likelihood=likelihood,
        belief_kwargs=p["belief_kwargs"], tie_break=p["tie_break"])
    env = make_batched_env(domain, [t for t in targets for _ in range(trials)], seed=p["seed"])
    out.log = run_episodes(env, selector, p["episodes"], gamma=p["gamma"], seed=p["seed"],
                           compact=p["compact"])
    out.seconds[method] = time.perf_counter() - t0
    return out


def _run_units(units: list[ReuseUnit], executor: Executor | None,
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


def _protocol(*, episodes, trials, seed, gamma, bpr_model_episodes, eps_u, bpr_selection,
              oracle_episodes, correct_source, belief_kwargs, tie_break, compact) -> dict:
    if correct_source not in ("oracle", "nearest"):
        raise ValueError(f"correct_source must be 'oracle' or 'nearest', got {correct_source!r}")
    return dict(episodes=episodes, trials=trials, seed=seed, gamma=gamma,
                bpr_model_episodes=bpr_model_episodes, eps_u=eps_u, bpr_selection=bpr_selection,
                oracle_episodes=oracle_episodes, correct_source=correct_source,
                belief_kwargs=dict(belief_kwargs or {}), tie_break=tie_break, compact=compact)


def _run_config(p: dict, methods: Sequence[str], eps: float | None) -> dict:
    """The ``config`` of a :class:`ReuseRun`."""
    belief_kwargs = p["belief_kwargs"]
    return dict(episodes=p["episodes"], trials=p["trials"], methods=list(methods),
                seed=p["seed"], gamma=p["gamma"], bpr_model_episodes=p["bpr_model_episodes"],
                eps_u=eps, bpr_selection=p["bpr_selection"],
                oracle_episodes=p["oracle_episodes"], correct_source=p["correct_source"],
                tie_break=p["tie_break"], belief_kwargs=dict(belief_kwargs),
                belief_evidence_cap=belief_kwargs.get("evidence_cap", DEFAULT_EVIDENCE_CAP),
                belief_floor=belief_kwargs.get("floor", 0.0))


def _checked_targets(domain: str, targets: Sequence[dict]) -> list[dict]:
    targets = [envs.get_domain(domain).check_task(dict(t)) for t in targets]
    if not targets:
        raise ValueError("no target tasks")
    return targets


def _unit_library(library, library_dir, executor: Executor | None):
    """What a unit carries: the library itself in this process, else the folder it is loaded
    from where there is one (a copy of a large library per unit costs more than a load)."""
    in_process = executor is None or isinstance(executor, SerialExecutor)
    return library if in_process or library_dir is None else Path(library_dir).absolute()


def reuse_experiment(
    domain: str,
    library,
    targets: Sequence[dict],
    *,
    episodes: int = 10,
    trials: int = 10,
    methods: Sequence[str] = METHODS,
    seed: int = 0,
    gamma: float = 0.99,
    bpr_model_episodes: int = 100,
    eps_u: float | str | None = None,
    bpr_selection: str = "expected_return",
    oracle_episodes: int = 5,
    correct_source: str = "oracle",
    likelihood: TransitionLikelihood | None = None,
    belief_kwargs: dict | None = None,
    tie_break: str = "random",
    oracle_returns: torch.Tensor | None = None,
    progress: Callable[[str], Any] | None = None,
    compact: bool | None = None,
    executor: Executor | None = None,
    library_dir: str | Path | None = None,
) -> ReuseRun:
    """Run ``methods`` on every target for ``episodes`` episodes over ``trials`` trials.

    All methods see the same env seeds (``seed``; trial r of target i is sub-env
    ``i * trials + r``), so their runs are paired.

    Args:
        domain: the task family.
        library: the :class:`~torchrl_bpr.PolicyLibrary` of source tasks.
        targets: the target tasks (parameter dicts).

    Keyword Args:
        episodes: K (paper: 10).
        trials: T (paper: 10).
        methods: any of :data:`METHODS`.
        seed: seeds envs and the methods' draws.
        gamma: discount of the returns the episodic baselines learn from.
        bpr_model_episodes: episodes per (source task, policy) for BPR's model (paper: 100).
        eps_u: BPR's eps_U; ``None``: the family's ``eps_u`` (``TaskFamily.eps_u``);
            ``"auto"``: 10% of the spread of the model's means.
        bpr_selection: BPR's policy choice (see :class:`~torchrl_bpr.baselines.BPRSelector`).
        oracle_episodes: episodes per (target, policy) in the oracle's evaluation.
        correct_source: ``"oracle"`` (default) or ``"nearest"`` (see the module docstring).
        likelihood: replaces the library's observation model for "ours" (sample-size sweeps).
        belief_kwargs: more arguments of "ours"'s belief transform.
        tie_break: ``"random"`` or ``"first"``, for the baselines' exact ties.
        oracle_returns: ``[n_targets, n_policies, E]`` returns of an earlier oracle evaluation
            of the same targets and library (``ReuseRun.oracle_returns``), to skip it.
        progress: called with a line of text after each stage (the recipes print it).
        compact: the episode loop of every stage (:func:`~torchrl_bpr.rollout.play_episodes`;
            ``False``: the full-batch loop, for comparisons; the results are the same).
        executor: where the units run (:mod:`.executor`; default: one after another in this
            process): the oracle's evaluation with the oracle's runs, BPR's performance model
            with BPR's runs, and each other method's runs (:class:`ReuseUnit`). Each unit is
            seeded on its own, so the run is the same wherever they run.
        library_dir: the folder ``library`` was loaded from: units that run elsewhere load it
            there instead of receiving a copy (on a cluster, a path every node sees).
    """
    say = progress or (lambda _msg: None)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {METHODS}")
    p = _protocol(episodes=episodes, trials=trials, seed=seed, gamma=gamma,
                  bpr_model_episodes=bpr_model_episodes, eps_u=eps_u,
                  bpr_selection=bpr_selection, oracle_episodes=oracle_episodes,
                  correct_source=correct_source, belief_kwargs=belief_kwargs,
                  tie_break=tie_break, compact=compact)
    targets = _checked_targets(domain, targets)
    n_targets = len(targets)
    if oracle_returns is not None and tuple(oracle_returns.shape[:2]) != (n_targets, len(library)):
        raise ValueError(f"oracle_returns has shape {tuple(oracle_returns.shape)}, expected "
                         f"[{n_targets}, {len(library)}, E]")
    nearest = nearest_source(domain, targets, [t.params for t in library.tasks])
    source = _unit_library(library, library_dir, executor)

    def unit(method: str | None, **kw) -> ReuseUnit:
        return ReuseUnit(domain, source, targets, p, method=method,
                         likelihood=likelihood if method == "ours" else None, **kw)

    evaluate = oracle_returns is None
    units = [unit("oracle" if "oracle" in methods else None, oracle=True)] if evaluate else []
    units += [unit(m, oracle_returns=oracle_returns if m == "oracle" else None)
              for m in methods if not (evaluate and m == "oracle")]

    def report(u: ReuseUnit, r: ReuseUnitResult) -> None:
        if r.oracle_returns is not None:
            index = oracle_choice(r.oracle_returns.mean(-1))
            say(f"oracle evaluation: {n_targets} targets x {len(library)} policies x "
                f"{oracle_episodes} episodes in {r.seconds['oracle_evaluation']:.1f}s")
            say(f"oracle choice per target {index.tolist()} (nearest source "
                f"{nearest.tolist()}); correct source = {correct_source}")
        if r.performance is not None:
            say(f"BPR performance model: {len(library)}x{len(library)} pairs x "
                f"{bpr_model_episodes} episodes in {r.seconds['bpr_model']:.1f}s; eps_U = "
                f"{r.eps_u:g}")
        if u.method is not None:
            say(f"{u.method}: {n_targets} targets x {trials} trials x {episodes} episodes in "
                f"{r.seconds[u.method]:.1f}s, mean return {r.log.returns.mean():.2f}")

    results = _run_units(units, executor, report)
    if evaluate:
        oracle_returns = results[0].oracle_returns
    oracle_index = oracle_choice(oracle_returns.mean(-1))
    correct = oracle_index if correct_source == "oracle" else nearest
    by_method = {u.method: r for u, r in zip(units, results) if u.method is not None}
    bpr = by_method.get("bpr")
    performance, eps = (bpr.performance, bpr.eps_u) if bpr is not None else (None, None)
    seconds = {key: r.seconds[key] for key in ("oracle_evaluation", "bpr_model")
               for r in results if key in r.seconds}
    seconds.update({m: by_method[m].seconds[m] for m in methods})
    return ReuseRun(domain=domain, targets=targets, episodes=episodes, trials=trials,
                    logs={m: by_method[m].log for m in methods},
                    oracle_returns=oracle_returns, oracle_index=oracle_index,
                    nearest=nearest, correct_source=correct, performance=performance,
                    eps_u=eps, config=_run_config(p, methods, eps), seconds=seconds)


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
    belief_kwargs: dict | None = None,
) -> list[dict]:
    """Each source task as a target, on episode seeds that trained and chose nothing: how fast
    does the method's belief settle on the source itself?

    ``trials`` runs of ``episodes`` episodes of "ours" per source task (env seeds from
    ``seed``; the source recipe's evaluations use 10_000 + i and 20_000 + i). Returns one dict
    per source task: ``identification_steps`` per run (``None`` where the belief does not end
    on the source), their median ``identification_steps_median`` and ``correct_source_rate``.
    This uses source-task data only, so it can judge an observation model without a target.
    ``domain`` defaults to the library's recorded one when that is a registered name.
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
    log = run_episodes(env, BeliefSelector(library, **(belief_kwargs or {})), episodes,
                       seed=seed)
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


def sample_size_experiment(domain: str, library, targets: Sequence[dict], sizes: Sequence[int], *,
                           likelihood: str | None = None, likelihood_config=None,
                           progress: Callable[[str], None] | None = None,
                           executor: Executor | None = None,
                           library_dir: str | Path | None = None,
                           **protocol) -> tuple[dict[str, dict], dict, dict]:
    """The paper's sample-size study (Tables 2 and 4): for each N of ``sizes`` (ascending), the
    library's observation model (or ``likelihood`` with ``likelihood_config``) refitted on the first
    N stored transitions of every task (:meth:`~torchrl_bpr.PolicyLibrary.fitted_likelihood`) and
    the method run on ``targets`` (:func:`reuse_experiment`'s protocol, ``protocol`` its keyword
    arguments); the oracle runs once, and its evaluation is the reference of every size.

    The units (:class:`ReuseUnit`): the oracle's evaluation with its runs, and per N the fit
    and the method's runs; ``executor`` and ``library_dir`` as in :func:`reuse_experiment`.

    Returns ``(methods, info, config)``: ``ours_n<N>`` per size (with ``fit_seconds`` and
    ``num_samples``) and ``oracle``, the oracle run's :func:`run_info`, and the last run's
    config.
    """
    say = progress or (lambda _msg: None)
    unknown = set(protocol) - set(_PROTOCOL_KEYS)
    if unknown:
        raise TypeError(f"sample_size_experiment got unexpected keyword arguments "
                        f"{sorted(unknown)}; the protocol's are {list(_PROTOCOL_KEYS)}")
    defaults = {k: v.default for k, v in inspect.signature(reuse_experiment).parameters.items()
                if k in _PROTOCOL_KEYS}
    p = _protocol(**{**defaults, **protocol})
    targets = _checked_targets(domain, targets)
    sizes = list(sizes)
    nearest = nearest_source(domain, targets, [t.params for t in library.tasks])
    source = _unit_library(library, library_dir, executor)
    fit = {"likelihood": likelihood, "likelihood_config": likelihood_config}
    units = [ReuseUnit(domain, source, targets, p, method="oracle", oracle=True)]
    units += [ReuseUnit(domain, source, targets, p, method="ours", fit={"samples": n, **fit})
              for n in sizes]
    n_targets, trials, episodes = len(targets), p["trials"], p["episodes"]

    def report(u: ReuseUnit, r: ReuseUnitResult) -> None:
        if u.oracle:
            say(f"oracle evaluation: {n_targets} targets x {len(library)} policies x "
                f"{p['oracle_episodes']} episodes in {r.seconds['oracle_evaluation']:.1f}s; "
                f"oracle choice per target {oracle_choice(r.oracle_returns.mean(-1)).tolist()} "
                f"(nearest source {nearest.tolist()})")
        else:
            say(f"N = {u.fit['samples']}: fit {r.fit_seconds:.1f}s, {n_targets} targets x "
                f"{trials} trials x {episodes} episodes in {r.seconds['ours']:.1f}s, mean "
                f"return {r.log.returns.mean():.2f}")

    oracle, *per_size = _run_units(units, executor, report)
    oracle_index = oracle_choice(oracle.oracle_returns.mean(-1))
    correct = oracle_index if p["correct_source"] == "oracle" else nearest
    methods, info, config = {}, {}, {}
    for i, (n, r) in enumerate(zip(sizes, per_size)):
        # the first size's run holds the oracle too, as when each size was one reuse run
        names = ("ours", "oracle") if i == 0 else ("ours",)
        logs = {"ours": r.log, **({"oracle": oracle.log} if i == 0 else {})}
        seconds = {**({"oracle_evaluation": oracle.seconds["oracle_evaluation"]}
                      if i == 0 else {}),
                   "ours": r.seconds["ours"], **({"oracle": oracle.seconds["oracle"]}
                                                 if i == 0 else {})}
        config = _run_config(p, names, None)
        run = ReuseRun(domain=domain, targets=targets, episodes=episodes, trials=trials,
                       logs=logs, oracle_returns=oracle.oracle_returns,
                       oracle_index=oracle_index, nearest=nearest, correct_source=correct,
                       performance=None, eps_u=None, config=config, seconds=seconds)
        summary = summarise(run)
        summary["ours"]["fit_seconds"] = r.fit_seconds
        summary["ours"]["num_samples"] = n
        methods[f"ours_n{n}"] = summary["ours"]
        if i == 0:
            methods["oracle"] = summary["oracle"]
            info = run_info(run)
    return methods, info, config


#: The protocol's keyword arguments of :func:`reuse_experiment` (:class:`ReuseUnit.protocol`).
_PROTOCOL_KEYS = ("episodes", "trials", "seed", "gamma", "bpr_model_episodes", "eps_u",
                  "bpr_selection", "oracle_episodes", "correct_source", "belief_kwargs",
                  "tie_break", "compact")
