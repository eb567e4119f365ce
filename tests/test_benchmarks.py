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
