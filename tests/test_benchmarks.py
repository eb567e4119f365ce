"""Each benchmark runs once in its tiny configuration (no assertion on time: machines are noisy)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"


def load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_belief_update_quick(tmp_path):
    out = tmp_path / "bu.json"
    load("belief_update").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    methods = {(r["model"], r["method"]) for r in result["rows"]}
    assert {("gp", "ours"), ("gp", "gpytorch_loop"), ("gp", "gpytorch_batched"),
            ("gp", "gpytorch_batched_fast_pred_var"), ("mlp", "ours"), ("mlp", "mlp_loop")} <= methods
    for r in result["rows"]:
        assert r["median_ms"] > 0 and r["max_abs_ll_error"] >= 0
        if r["method"] == "ours" and r["model"] == "gp":
            assert r["max_abs_ll_error"] < 1e-6  # exact, against the float64 closed form


def test_reuse_loop_quick(tmp_path):
    out = tmp_path / "rl.json"
    load("reuse_loop").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    rows = result["rows"]
    domains = {"nav2d", "cartpole", "lunarlander", "ant"}
    assert {r["domain"] for r in rows} == domains
    batches = set(result["config"]["batches"])
    expected = {(d, B, m) for d in domains for B in batches
                for m in (("fixed_policy", None), ("reuse", "gp"), ("reuse", "mlp"))}
    assert {(r["domain"], r["B"], (r["method"], r["model"])) for r in rows} == expected
    for r in rows:
        assert r["steps_per_s"] > 0 and r["ms_per_step"] > 0
        parts = r["breakdown_ms"]
        assert {"env_step", "policy", "other", "total"} <= set(parts)
        if r["method"] == "reuse":
            assert {"belief_update", "likelihood", "source_policy"} <= set(parts)
            assert r["ratio_vs_fixed"] > 0 and isinstance(r["meets_target"], bool)
            assert sum(r["policy_index_counts"].values()) == r["frames_per_run"]
        else:
            assert 0 <= r["fixed_policy_index"] < r["n"]


def test_td3_throughput_quick(tmp_path):
    import math

    out = tmp_path / "td3.json"
    load("td3_throughput").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert {(r["env"], r["method"]) for r in rows} == {
        (e, m) for e in ("Pendulum-v1", "Ant-v5") for m in ("ours", "torchrl_plain", "sb3")}
    for r in rows:
        if r["method"] == "sb3" and not result["sb3_installed"]:
            assert r["skipped"] == "skipped: not installed"
            continue
        assert r["frames"] == result["config"]["frames"]
        assert r["fps"] > 0 and r["wall_seconds"] > 0 and r["ours_speedup"] > 0
        assert len(r["eval_returns"]) == result["config"]["eval_episodes"]
        assert math.isfinite(r["eval_return"])
