"""The tutorials run, and the library's docstring examples hold."""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import runpy
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
TUTORIALS = sorted((DOCS / "tutorials").glob("*.py"))
DOCTEST_MODULES = [
    "torchrl_bpr.belief",
    "torchrl_bpr.library",
    "torchrl_bpr.policies",
    "torchrl_bpr.rollout",
    "torchrl_bpr.selector",
    "torchrl_bpr.synthetic",
    "torchrl_bpr._config",
    "torchrl_bpr.likelihoods.gp",
    "torchrl_bpr.likelihoods.mlp",
    "torchrl_bpr.likelihoods.signal",
    "torchrl_bpr.trainers.td3",
    "torchrl_bpr.envs._checks",
    "torchrl_bpr.envs._factory",
    "torchrl_bpr.presets",
    "torchrl_bpr.presets.family",
    "torchrl_bpr.presets.registry",
    "torchrl_bpr.sources",
    "torchrl_bpr.harness.results",
    "torchrl_bpr.harness.cli",
    "torchrl_bpr.harness.continual",
]


@pytest.mark.parametrize("path", TUTORIALS, ids=lambda p: p.name)
def test_tutorial_runs(path):
    runpy.run_path(str(path), run_name="__main__")


def test_there_is_a_tutorial():
    assert TUTORIALS


@pytest.mark.parametrize("name", DOCTEST_MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("script", ["make_results", "make_performance"])
def test_generated_pages_match_their_json(script):
    """docs/results.md and docs/performance.md are generated from JSON (no hand-typed numbers)."""
    spec = importlib.util.spec_from_file_location(script, DOCS / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--check"]) == 0


def test_results_page_shows_the_held_out_evaluation(monkeypatch):
    """A source with a held-out evaluation gets its own column; one without says so."""
    spec = importlib.util.spec_from_file_location("make_results", DOCS / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    src = {"params": {"force": 5.0}, "mean_return": 201.0, "terminated_rate": 1.0, "frames": 10,
           "train_wall_seconds": 1.0}
    record = {"domain": "cartpole", "command": "c", "sources": [
        {**src, "name": "a", "heldout": {"mean_return": 150.25, "solved": False}},
        {**src, "name": "b"}]}
    monkeypatch.setattr(module, "source_records", lambda: [record])
    rows = [line for line in module.sources_section() if line.startswith("| ")]
    assert "held-out mean return" in rows[0]
    assert "| 150.2 (does not solve) |" in rows[1] and "| not measured |" in rows[2]
