"""The paper's sample-size study (Tables 2 and 4): the reuse protocol once per number of
transitions the observation model is fitted on.

:func:`sample_size_experiment` refits the library's model (or a given kind) on the first N
stored transitions of every source task for each N, and runs "ours" on the targets under a
:class:`~torchrl_bpr.experiments.ReuseProtocol`; the oracle runs once, and its evaluation is the
reference of every size. Its units are :class:`~torchrl_bpr.experiments.units.ReuseUnit` s, as
the reuse protocol's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from ..baselines import oracle_choice
from ..belief import BeliefConfig
from ..executor import Executor
from .protocol_config import ReuseProtocol, run_config, run_settings
from .reuse import ReuseRun, checked_targets, nearest_source, run_info, summarise
from .units import ReuseUnit, ReuseUnitResult, run_units, unit_library

__all__ = ["sample_size_experiment"]


def sample_size_experiment(domain: str, library, targets: Sequence[dict], sizes: Sequence[int], *,
                           protocol: ReuseProtocol | None = None,
                           belief: BeliefConfig | None = None,
                           likelihood: str | None = None, likelihood_config=None,
                           progress: Callable[[str], None] | None = None,
                           executor: Executor | None = None,
                           library_dir: str | Path | None = None,
                           belief_kwargs: dict | None = None,
                           **settings: Any) -> tuple[dict[str, dict], dict, dict]:
    """The paper's sample-size study (Tables 2 and 4): for each N of ``sizes`` (ascending), the
    library's observation model (or ``likelihood`` with ``likelihood_config``) refitted on the first
    N stored transitions of every task (:meth:`~torchrl_bpr.PolicyLibrary.fitted_likelihood`) and
    the method run on ``targets`` under ``protocol``, with ``belief``
    (:func:`~torchrl_bpr.experiments.reuse_experiment`'s, also accepted as its keywords); the
    oracle runs once, and its evaluation is the reference of every size.

    The units (:class:`~torchrl_bpr.experiments.units.ReuseUnit`): the oracle's evaluation with
    its runs, and per N the fit and the method's runs; ``executor`` and ``library_dir`` as in
    :func:`~torchrl_bpr.experiments.reuse_experiment`.

    Returns ``(methods, info, config)``: ``ours_n<N>`` per size (with ``fit_seconds`` and
    ``num_samples``) and ``oracle``, the oracle run's
    :func:`~torchrl_bpr.experiments.run_info`, and the last run's config.
    """
    p, belief = run_settings(protocol, belief, settings, belief_kwargs,
                             owner="sample_size_experiment")
    targets = checked_targets(domain, targets)
    sizes = list(sizes)
    nearest = nearest_source(domain, targets, [t.params for t in library.tasks])
    source = unit_library(library, library_dir, executor)
    fit = {"likelihood": likelihood, "likelihood_config": likelihood_config}
    units = [ReuseUnit(domain, source, targets, p, method="oracle", oracle=True, belief=belief)]
    units += [ReuseUnit(domain, source, targets, p, method="ours", fit={"samples": n, **fit},
                        belief=belief) for n in sizes]
    report = _reporter(progress or (lambda _msg: None), p, len(targets), len(library), nearest)
    oracle, *per_size = run_units(units, executor, report)
    return _size_summaries(domain, targets, p, belief, sizes, oracle, per_size, nearest)


def _reporter(say: Callable[[str], Any], p: ReuseProtocol, n_targets: int, n_sources: int,
              nearest: torch.Tensor) -> Callable[[ReuseUnit, ReuseUnitResult], None]:
    """What :func:`sample_size_experiment` says as each unit comes back."""

    def report(u: ReuseUnit, r: ReuseUnitResult) -> None:
        if u.oracle:
            say(f"oracle evaluation: {n_targets} targets x {n_sources} policies x "
                f"{p.oracle_episodes} episodes in {r.seconds['oracle_evaluation']:.1f}s; "
                f"oracle choice per target {oracle_choice(r.oracle_returns.mean(-1)).tolist()} "
                f"(nearest source {nearest.tolist()})")
        else:
            say(f"N = {u.fit['samples']}: fit {r.fit_seconds:.1f}s, {n_targets} targets x "
                f"{p.trials} trials x {p.episodes} episodes in {r.seconds['ours']:.1f}s, mean "
                f"return {r.log.returns.mean():.2f}")

    return report


def _size_summaries(domain: str, targets: list[dict], p: ReuseProtocol, belief: BeliefConfig,
                    sizes: list[int], oracle: ReuseUnitResult, per_size: list[ReuseUnitResult],
                    nearest: torch.Tensor) -> tuple[dict[str, dict], dict, dict]:
    """``(methods, info, config)`` of :func:`sample_size_experiment` from its units' results."""
    oracle_index = oracle_choice(oracle.oracle_returns.mean(-1))
    correct = oracle_index if p.correct_source == "oracle" else nearest
    methods, info, config = {}, {}, {}
    for i, (n, r) in enumerate(zip(sizes, per_size)):
        # the first size's run holds the oracle too, as when each size was one reuse run
        names = ("ours", "oracle") if i == 0 else ("ours",)
        logs = {"ours": r.log, **({"oracle": oracle.log} if i == 0 else {})}
        seconds = {**({"oracle_evaluation": oracle.seconds["oracle_evaluation"]}
                      if i == 0 else {}),
                   "ours": r.seconds["ours"], **({"oracle": oracle.seconds["oracle"]}
                                                 if i == 0 else {})}
        config = run_config(p, belief, names, None)
        run = ReuseRun(domain=domain, targets=targets, episodes=p.episodes, trials=p.trials,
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
