"""Each benchmark runs once in its tiny configuration (no assertion on time: machines are noisy)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from torchrl_bpr._machine import HOST_KEYS
from torchrl_bpr.experiments.benchmark_record import (
    COMMON_KEYS,
    benchmark_command,
    benchmark_record,
    write_benchmark,
)

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"


def load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmark_record_has_the_common_keys_and_is_written_atomically(tmp_path):
    record = benchmark_record("demo", ["--quick", "--out", "x.json"], started=0.0,
                              quick=True, threads=1, rows=[{"ms": 1.0}])
    assert list(record)[:len(COMMON_KEYS)] == list(COMMON_KEYS)
    assert list(record)[len(COMMON_KEYS):] == ["quick", "threads", "rows"]
    assert record["command"] == "python benchmarks/demo.py --quick --out x.json"
    assert sorted(record["host"]) == sorted(HOST_KEYS) and record["wall_seconds"] > 0
    out = tmp_path / "deep" / "demo.json"
    assert write_benchmark(out, record) == out
    text = out.read_text()
    assert text.endswith("}\n") and json.loads(text) == record
    # a NaN raises before anything is written: the file before stays, no temporary is left
    with pytest.raises(ValueError, match="JSON compliant"):
        write_benchmark(out, dict(record, rows=[{"ms": float("nan")}]))
    with pytest.raises(ValueError, match="JSON compliant"):
        write_benchmark(out, dict(record, rows=[{"ms": float("inf")}]))
    assert out.read_text() == text and [p.name for p in out.parent.iterdir()] == ["demo.json"]
    with pytest.raises(ValueError, match="common keys"):
        benchmark_record("demo", [], started=0.0, command="mine")


def test_benchmark_command_keeps_each_form():
    argv = ["--quick", "--note", "a quiet machine", "--out", "o.json", "--note=x"]
    assert benchmark_command("b", argv) == (
        "python benchmarks/b.py --quick --note a quiet machine --out o.json --note=x")
    assert benchmark_command("b", argv, drop=("--note",)) == (
        "python benchmarks/b.py --quick --out o.json")
    assert benchmark_command("b", argv[:3], quote=True) == (
        "python benchmarks/b.py --quick --note 'a quiet machine'")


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


def test_gp_float32_quick(tmp_path):
    out = tmp_path / "gp32.json"
    load("gp_float32").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    assert {(r["domain"], r["B"]) for r in result["rows"]} == {
        (d, B) for d in ("nav2d", "lunarlander") for B in (1, 3)}
    for r in result["rows"]:
        assert r["exact_ms"] > 0 and r["float32_ms"] > 0 and r["speedup"] > 0
        assert r["max_abs_ll_error"] <= r["max_error_bound"] + 1e-9 <= 0.01 + 1e-9
        assert 0 <= r["recomputed_float64"] <= r["first_bound_over"] <= 1
        assert "meets_target" not in r  # only rows at the target's N say


def test_belief_update_student_t_quick(tmp_path):
    out = tmp_path / "bu_t.json"
    load("belief_update").main(["--quick", "--skip-gp", "--mlp-df", "1", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert rows and all(r["df"] == 1.0 for r in rows)
    for r in rows:  # ours against torch.distributions.StudentT in float64
        assert r["max_abs_ll_error"] < 1e-3


@pytest.mark.slow
def test_reuse_loop_quick(tmp_path):
    out = tmp_path / "rl.json"
    load("reuse_loop").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    rows = result["rows"]
    domains = {"nav2d", "cartpole", "lunarlander", "ant"}
    assert {r["domain"] for r in rows} == domains
    batches = set(result["config"]["batches"])
    expected = {(d, B, m) for d in domains for B in batches
                for m in (("fixed_policy", None), ("reuse", "gp"), ("reuse", "mlp"),
                          ("reuse_fast", "gp"), ("reuse_fast", "mlp"), ("reuse_no_math", None))}
    assert {(r["domain"], r["B"], (r["method"], r["model"])) for r in rows} == expected
    for r in rows:
        assert r["steps_per_s"] > 0 and r["ms_per_step"] > 0 and r["wall_steps_per_s"] > 0
        parts = r["breakdown_ms"]
        assert {"env_step", "policy", "other", "total"} <= set(parts)
        if r["method"] == "fixed_policy":
            assert 0 <= r["fixed_policy_index"] < r["n"]
            continue
        assert {"belief_update", "likelihood", "source_policy"} <= set(parts)
        assert r["ratio_vs_fixed"] > 0 and isinstance(r["meets_target"], bool)
        assert r["target_ratio"] == (0.8 if r["B"] == 1 else 0.9)
        counted = sum(r["policy_index_counts"].values())
        if r["method"] == "reuse_fast":  # the window's steps of the episodes that ended in it
            assert 0 < counted <= r["frames_per_run"]
            assert parts["likelihood"] > 0
        else:
            assert counted == r["frames_per_run"]
        if r["method"] == "reuse_no_math":
            assert parts["likelihood"] == 0 and set(r["policy_index_counts"]) == {"0"}


@pytest.mark.slow
def test_td3_throughput_quick(tmp_path):
    import math

    out = tmp_path / "td3.json"
    load("td3_throughput").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert {(r["env"], r["method"]) for r in rows} == {
        (e, m) for e in ("Pendulum-v1", "Ant-v5") for m in ("ours", "ours_plain", "torchrl_plain", "sb3")}
    for r in rows:
        if r["method"] == "sb3" and not result["sb3_installed"]:
            assert r["skipped"] == "skipped: not installed"
            continue
        assert r["frames"] == result["config"]["frames"]
        assert r["fps"] > 0 and r["wall_seconds"] > 0 and r["ours_speedup"] > 0
        assert r["ours_plain_speedup"] > 0
        assert len(r["eval_returns"]) == result["config"]["eval_episodes"]
        if r["method"] != "torchrl_plain":  # the learning curve of the training episodes
            bench = load("td3_throughput")
            assert len(r["learning_curve"]) == bench.CURVE_BINS
            assert all(0 < f <= r["frames"] for f, _ in r["training_returns"])
            assert r["learning_curve"] == bench.learning_curve(r["training_returns"], r["frames"])
        assert math.isfinite(r["eval_return"])


def test_td3_learning_curve_bins_the_training_returns():
    curve = load("td3_throughput").learning_curve(
        [(150, -3.0), (200, -1.0), (400, -4.0), (1000, 5.0)], 1000)
    assert curve == [-2.0, -4.0, None, None, 5.0]  # spans of 200 frames, ends included


def test_td3_step_profile_quick(tmp_path):
    out = tmp_path / "prof.json"
    load("td3_step_profile").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    ours = result["rows"]["ours"]
    assert ours["update_ms"] > 0 and ours["collect_ms_per_frame"] > 0
    stages = ours["update_stages_ms"]
    assert {"critic_loss_forward", "actor_loss_forward", "critic_adam_step", "target_update",
            "backward_and_zero_grad"} <= set(stages)
    # every wrapped method was really called by the trainer's update (the wrapping intercepts it)
    assert all(stages[k] > 0 for k in stages if k != "backward_and_zero_grad"), stages
    assert ours["profile_top_ops"] and all(t["self_cpu_ms_per_update"] >= 0
                                           for t in ours["profile_top_ops"])
    if "skipped" not in result["rows"]["sb3"]:
        assert set(result["ours_over_sb3_time"]) == {
            "collect_ms_per_frame", "sample_ms_per_update", "update_ms", "frame_ms_estimate"}


def test_reuse_compaction_quick(tmp_path):
    out = tmp_path / "rc.json"
    result = load("reuse_compaction").main(["--quick", "--domains", "nav2d", "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert row["same_results"] and result["rows"][0]["domain"] == "nav2d"
    assert row["speedup"]["total"] > 0
    for method, steps in row["steps_compact"].items():
        assert steps["executed_steps"] == steps["recorded_steps"], method
        assert row["steps_full"][method]["executed_steps"] >= steps["executed_steps"]


@pytest.mark.slow
def test_main_job_quick_against_this_commit(tmp_path):
    import shutil
    import subprocess

    root = BENCH.parent
    if shutil.which("git") is None or subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout")
    out = tmp_path / "main_job.json"
    bench = load("main_job")
    result = bench.main(["--quick", "--domains", "nav2d", "--baseline", "HEAD", "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert result["rows"][0] == row and row["domain"] == "nav2d"
    assert row["same_results"] and row["harness_s_baseline"] > 0 and row["x_harness_s"] > 0
    for steps in row["steps_tree"].values():
        assert steps["executed_steps"] == steps["recorded_steps"]
    for name in ("tree", "baseline"):  # the stages add up to the harness's time
        stages = row[f"stage_s_{name}"]
        assert {"ours", "bpr", "oracle"} <= set(stages)
        assert sum(stages.values()) == pytest.approx(row[f"harness_s_{name}"], abs=0.01)


def test_main_job_same_numbers_sees_a_changed_number():
    bench = load("main_job")
    a = {"methods": {"ours": {"mean_return": -1.0, "seconds": 2.0, "executed_steps": 5},
                     "bpr": {"mean_return": -3.0}}}
    b = {"methods": {"ours": {"mean_return": -1.0, "seconds": 9.0, "executed_steps": 7,
                              "only_here": 1}, "bpr": {"mean_return": -3.0}}}
    assert bench.same_numbers(a, b)
    b["methods"]["bpr"]["mean_return"] = -3.0000001
    assert not bench.same_numbers(a, b)
    del b["methods"]["bpr"]
    assert not bench.same_numbers(a, b)


@pytest.mark.slow
def test_scale_out_quick(tmp_path):
    pytest.importorskip("ray", reason='the ray extra is not installed (pip install -e ".[ray]")')
    out = tmp_path / "scale_out.json"
    load("scale_out").main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    assert [r["job"] for r in result["rows"]] == ["reuse", "train_sources"]
    for r in result["rows"]:
        assert r["same_results"] and r["retried"] == [] and r["ray_cpus"] == 2
        assert set(r["seconds"]) == {"in_process", "ray_cold", "ray_warm"}
        assert r["speedup_warm"] > 0 and r["units"] == (5 if r["job"] == "reuse" else 2)
