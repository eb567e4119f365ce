"""Aggregates of the reuse runs: mean returns with standard error and bootstrap intervals,
identification steps, correct-selection rates.

A *run* is one (target task, trial): K episodes with fresh state. Runs are independent, the
episodes within one are not (they share the belief or gains), so the standard error and the
95% intervals are over the runs' mean returns; ``std`` over all episodes is there too, for
comparison with the paper's tables (whose +- reads like a standard deviation at those sizes).

Examples:
    >>> import torch
    >>> returns = torch.tensor([[[-60.0, -50.0]], [[-40.0, -50.0]]])   # [targets, trials, K]
    >>> s = summarise_returns(returns, seed=0)
    >>> s["mean_return"], s["per_episode_mean"], s["stderr"]
    (-50.0, [-50.0, -50.0], 5.0)
"""

from __future__ import annotations

import math

import torch
from torchrl.collectors import bootstrap_estimate, paired_comparison

__all__ = [
    "compare_runs",
    "selection_rates",
    "summarise_returns",
]

_RESAMPLES = 2000


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


def _f(x) -> float | None:
    """A JSON-friendly float (None for NaN or inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


def summarise_returns(returns: torch.Tensor, *, seed: int = 0, confidence: float = 0.95) -> dict:
    """Summary of ``[n_targets, trials, K]`` undiscounted returns (see the module docstring).

    Returns a dict with ``mean_return``, ``stderr``, ``std``, ``ci95`` (bootstrap over the runs'
    means), ``per_episode_mean`` ``[K]`` with ``per_episode_ci_low`` / ``per_episode_ci_high``
    (bootstrap over the runs at each episode index) and ``per_target_mean``.
    """
    returns = torch.as_tensor(returns, dtype=torch.float64)
    if returns.ndim != 3:
        raise ValueError(f"expected [n_targets, trials, K] returns, got {tuple(returns.shape)}")
    n_targets, trials, K = returns.shape
    runs = returns.reshape(n_targets * trials, K)
    run_means = runs.mean(-1)
    n = run_means.numel()
    stderr = run_means.std(unbiased=True) / math.sqrt(n) if n > 1 else torch.tensor(0.0)
    overall = bootstrap_estimate(run_means, statistic="mean", confidence=confidence,
                                 num_resamples=_RESAMPLES, generator=_generator(seed))
    per_episode = bootstrap_estimate(runs.mT, statistic="mean", confidence=confidence,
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
