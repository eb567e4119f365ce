"""The standard errors of harness.stats and harness.continual count each distinct run once."""

import math

import torch
from torchrl.collectors import bootstrap_estimate

from torchrl_bpr.experiments.continual_trials import final_stats
from torchrl_bpr.experiments.stats import distinct_runs, summarise_returns


def _old_summary(returns: torch.Tensor, seed: int = 0) -> dict:
    """The formula before distinct runs: every (target, trial) run counted."""
    runs = returns.reshape(-1, returns.shape[-1]).double()
    means = runs.mean(-1)
    overall = bootstrap_estimate(means, statistic="mean", confidence=0.95, num_resamples=2000,
                                 generator=torch.Generator().manual_seed(seed))
    per = bootstrap_estimate(runs.mT, statistic="mean", confidence=0.95, num_resamples=2000,
                             generator=torch.Generator().manual_seed(seed + 1))
    return {"stderr": float(means.std() / math.sqrt(means.numel())),
            "ci95": [float(overall["ci_low"]), float(overall["ci_high"])],
            "per_episode_ci_low": per["ci_low"].tolist(),
            "per_episode_ci_high": per["ci_high"].tolist()}


def test_identical_trials_give_the_error_over_targets():
    """A deterministic domain: every trial of a target is the same run."""
    one = torch.randn(12, 1, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    copies = one.expand(12, 10, 5).clone()
    s, single = summarise_returns(copies, seed=3), summarise_returns(one, seed=3)
    assert s["stderr_over"] == "targets" and s["distinct_runs"] == 12
    for key in ("stderr", "ci95", "per_episode_ci_low", "per_episode_ci_high"):
        assert s[key] == single[key], key
    for key in ("mean_return", "per_episode_mean", "per_target_mean"):  # over all: rounding
        assert torch.allclose(torch.tensor(s[key]), torch.tensor(single[key])), key
    # the old formula, over 120 copies, understated it by about sqrt(10)
    assert _old_summary(copies)["stderr"] < s["stderr"] / 3
    final = final_stats(copies)
    assert final["final_stderr"] == final_stats(one)["final_stderr"] > 0
    assert final["stderr_over"] == "targets" and final["distinct_runs"] == 12


def test_distinct_trials_keep_the_old_numbers():
    returns = torch.randn(4, 3, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    s = summarise_returns(returns, seed=5)
    assert s["stderr_over"] == "runs" and s["distinct_runs"] == 12
    old = _old_summary(returns, seed=5)
    assert math.isclose(s["stderr"], old["stderr"], rel_tol=1e-12)
    assert s["ci95"] == old["ci95"]
    assert s["per_episode_ci_low"] == old["per_episode_ci_low"]
    assert s["per_episode_ci_high"] == old["per_episode_ci_high"]
    last = returns[..., -1].reshape(-1)
    assert math.isclose(final_stats(returns)["final_stderr"], float(last.std() / math.sqrt(12)),
                        rel_tol=1e-12)


def test_some_copies_are_counted_once():
    """Only some targets repeat a trial: each distinct run counts once, the means stay."""
    returns = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    returns[0, 1:] = returns[0, 0]          # target 0: four copies of one run
    returns[1, 3] = returns[1, 2]           # target 1: one copy among its trials
    keep, over = distinct_runs(returns)
    assert over == "runs" and keep.reshape(3, 4).sum(1).tolist() == [1, 3, 4]
    s = summarise_returns(returns)
    assert s["distinct_runs"] == 8 and s["stderr_over"] == "runs"
    means = returns.reshape(12, 2)[keep].mean(-1)
    assert math.isclose(s["stderr"], float(means.std() / math.sqrt(8)), rel_tol=1e-12)
    assert s["mean_return"] == float(returns.mean())


def test_one_trial_is_over_runs():
    returns = torch.arange(6.0).reshape(3, 1, 2)
    s = summarise_returns(returns)
    assert s["stderr_over"] == "runs" and s["distinct_runs"] == 3


def test_validation_reads_old_files_and_checks_the_new_keys():
    import json
    from pathlib import Path

    import pytest

    from torchrl_bpr.experiments.results import validate_results

    # a Humanoid reuse file written before the keys existed (kept as test data): still valid
    old = json.loads((Path(__file__).parent / "data" / "reuse_results_before_the_cap.json")
                     .read_text())
    assert "stderr_over" not in old["methods"]["ours"]
    validate_results(old)
    new = json.loads(json.dumps(old))
    new["methods"]["ours"].update(stderr_over="targets", distinct_runs=12)
    validate_results(new)
    for bad in ({"stderr_over": "episodes"}, {"distinct_runs": 0}, {"distinct_runs": 121}):
        broken = json.loads(json.dumps(new))
        broken["methods"]["ours"].update(bad)
        with pytest.raises(ValueError, match=next(iter(bad))):
            validate_results(broken)
