"""Aggregates of the reuse runs: mean returns with standard error and bootstrap intervals,
identification steps, correct-selection rates.

A *run* is one (target task, trial): K episodes with fresh state. Runs are independent, the
episodes within one are not (they share the belief or gains), so the standard error and the
95% intervals are over the runs' mean returns; ``std`` over all episodes is there too, for
comparison with the paper's tables (whose +- reads like a standard deviation at those sizes).

Copies of a run are not independent runs: on a deterministic domain (nav2d: the env and the
policies are deterministic) every trial of a target is the same run, and counting the T copies
would shrink the standard error by about sqrt(T). :func:`distinct_runs` keeps each distinct run
once (within a target, a trial whose K returns equal, exactly, an earlier trial's is a copy);
the standard error and the bootstrap intervals are over those. ``stderr_over`` says what that
is: ``"targets"`` when every target's trials are identical (one run per target, T > 1),
``"runs"`` otherwise (then ``distinct_runs`` < targets x trials says some copies were dropped).
The means (``mean_return``, ``per_episode_mean``, ``per_target_mean``) stay over all runs.

Examples:
    >>> import torch
    >>> returns = torch.tensor([[[-60.0, -50.0]], [[-40.0, -50.0]]])   # [targets, trials, K]
    >>> s = summarise_returns(returns, seed=0)
    >>> s["mean_return"], s["per_episode_mean"], s["stderr"], s["stderr_over"]
    (-50.0, [-50.0, -50.0], 5.0, 'runs')
    >>> copies = returns.expand(2, 3, 2)                     # 3 identical trials per target
    >>> s = summarise_returns(copies, seed=0)
    >>> s["stderr"], s["stderr_over"], s["distinct_runs"]    # the same error: 2 runs, not 6
    (5.0, 'targets', 2)
"""

from __future__ import annotations

import math

import torch
from torchrl.collectors import bootstrap_estimate, paired_comparison

__all__ = [
    "compare_runs",
    "distinct_runs",
    "selection_rates",
    "standard_error",
    "summarise_returns",
]

_RESAMPLES = 2000


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


def _f(x) -> float | None:
    """A JSON-friendly float (None for NaN or inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


#: Two trials of a target are copies when each of their K returns agrees within this relative
#: tolerance (and as much absolute): a run repeated in another row of a batched env can differ
#: in its last bits from the first (vector lanes round the tail of a row differently on some
#: CPUs), and must count once on every machine.
COPY_RTOL = 1e-6


def distinct_runs(returns: torch.Tensor) -> tuple[torch.Tensor, str]:
    """Which (target, trial) runs of ``[n_targets, trials, K]`` returns are distinct.

    Returns ``keep``, a ``[n_targets * trials]`` bool mask over the runs in (target, trial)
    order that drops every trial whose K returns equal an earlier kept trial's of the same
    target within :data:`COPY_RTOL` (runs of different targets are never copies), and ``over``: ``"targets"`` when that
    leaves one run per target with ``trials > 1``, else ``"runs"``. The standard errors of
    :func:`summarise_returns` and of the continual harness's final episode are over the kept
    runs.

    Examples:
        >>> import torch
        >>> r = torch.tensor([[[1.0, 2.0], [1.0, 2.0]], [[3.0, 4.0], [3.0, 5.0]]])
        >>> keep, over = distinct_runs(r)
        >>> keep.tolist(), over
        ([True, False, True, True], 'runs')
        >>> distinct_runs(torch.tensor([[[-466.66647], [-466.66648]]]))[0].tolist()  # last bits
        [True, False]
    """
    returns = torch.as_tensor(returns)
    if returns.ndim != 3:
        raise ValueError(f"expected [n_targets, trials, K] returns, got {tuple(returns.shape)}")
    n_targets, trials, _ = returns.shape
    keep = torch.ones(n_targets, trials, dtype=torch.bool)
    for i in range(n_targets):
        for t in range(1, trials):
            if any(_copies(returns[i, t], returns[i, u]) for u in range(t) if keep[i, u]):
                keep[i, t] = False
    over = "targets" if trials > 1 and bool((keep.sum(1) == 1).all()) else "runs"
    return keep.reshape(-1), over


def _copies(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool(torch.equal(a.isnan(), b.isnan())) and bool(
        torch.isclose(a, b, rtol=COPY_RTOL, atol=COPY_RTOL, equal_nan=True).all())


def standard_error(values: torch.Tensor) -> torch.Tensor:
    """The standard error of the mean of ``values`` (one entry per independent run; 0 for one)."""
    n = values.numel()
    return values.std(unbiased=True) / math.sqrt(n) if n > 1 else torch.tensor(0.0)


def summarise_returns(returns: torch.Tensor, *, seed: int = 0, confidence: float = 0.95) -> dict:
    """Summary of ``[n_targets, trials, K]`` undiscounted returns (see the module docstring).

    Returns a dict with ``mean_return``, ``stderr``, ``std``, ``ci95`` (bootstrap over the
    distinct runs' means), ``per_episode_mean`` ``[K]`` with ``per_episode_ci_low`` /
    ``per_episode_ci_high`` (bootstrap over the distinct runs at each episode index),
    ``per_target_mean``, ``stderr_over`` (``"targets"`` or ``"runs"``: what the standard error
    and the intervals are over, :func:`distinct_runs`) and ``distinct_runs`` (how many runs
    they are over). Without copies the numbers are those over all (target, trial) runs.
    """
    returns = torch.as_tensor(returns, dtype=torch.float64)
    if returns.ndim != 3:
        raise ValueError(f"expected [n_targets, trials, K] returns, got {tuple(returns.shape)}")
    n_targets, trials, K = returns.shape
    keep, over = distinct_runs(returns)
    runs = returns.reshape(n_targets * trials, K)
    distinct = runs[keep]
    run_means = distinct.mean(-1)
    stderr = standard_error(run_means)
    overall = bootstrap_estimate(run_means, statistic="mean", confidence=confidence,
                                 num_resamples=_RESAMPLES, generator=_generator(seed))
    per_episode = bootstrap_estimate(distinct.mT, statistic="mean", confidence=confidence,
                                     num_resamples=_RESAMPLES, generator=_generator(seed + 1))
    return {
        "mean_return": _f(returns.mean()),
        "stderr": _f(stderr),
        "std": _f(returns.std(unbiased=True)) if returns.numel() > 1 else 0.0,
        "ci95": [_f(overall["ci_low"]), _f(overall["ci_high"])],
        "per_episode_mean": [_f(v) for v in runs.mean(0)],
        "per_episode_ci_low": [_f(v) for v in per_episode["ci_low"]],
        "per_episode_ci_high": [_f(v) for v in per_episode["ci_high"]],
        "per_target_mean": [_f(v) for v in returns.mean((1, 2))],
        "stderr_over": over,
        "distinct_runs": int(keep.sum()),
    }


def compare_runs(first: torch.Tensor, second: torch.Tensor, *, seed: int = 0) -> dict:
    """Paired bootstrap of ``first - second`` over runs (``[n_targets, trials, K]`` each).

    The runs are paired by (target, trial): the same env seeds. Returns the mean difference,
    its 95% interval and the probability of improvement (ties count half).

    Examples:
        >>> import torch
        >>> a = torch.tensor([[[-50.0], [-52.0]]]); b = torch.tensor([[[-60.0], [-59.0]]])
        >>> compare_runs(a, b)["mean_difference"]
        8.5
    """
    a = torch.as_tensor(first, dtype=torch.float64).mean(-1).reshape(-1)
    b = torch.as_tensor(second, dtype=torch.float64).mean(-1).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired runs differ in number: {a.numel()} and {b.numel()}")
    out = paired_comparison(a, b, statistic="mean", num_resamples=_RESAMPLES,
                            generator=_generator(seed))
    return {
        "mean_difference": _f(out["estimate"]),
        "ci95": [_f(out["ci_low"]), _f(out["ci_high"])],
        "probability_of_improvement": _f(out["probability_of_improvement"]),
    }


def selection_rates(
    policy_index: torch.Tensor, episode: torch.Tensor, episodes: int, correct: torch.Tensor
) -> dict:
    """How often a method acts with the correct source policy.

    Args:
        policy_index: ``[R, S]`` policy per step (``-1`` past the run's end).
        episode: ``[R, S]`` episode of each step (``-1`` past the run's end).
        episodes: K.
        correct: ``[R]`` the correct source of each run.

    Returns ``correct_policy_step_rate`` (the fraction of all steps acting with it),
    ``first_episode_step_rate`` (the same within episode 1) and ``final_correct_rate`` (the
    fraction of runs whose last step acts with it).
    """
    R = policy_index.shape[0]
    recorded = episode >= 0
    right = (policy_index == correct.reshape(R, 1)) & recorded
    first = episode == 0
    last_step = recorded.sum(-1).clamp_min(1) - 1
    final = right[torch.arange(R), last_step]
    return {
        "correct_policy_step_rate": _f(right.sum() / recorded.sum().clamp_min(1)),
        "first_episode_step_rate": _f((right & first).sum() / first.sum().clamp_min(1)),
        "final_correct_rate": _f(final.double().mean()),
    }
