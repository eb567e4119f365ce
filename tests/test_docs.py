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
    "torchrl_bpr.selector",
    "torchrl_bpr.synthetic",
    "torchrl_bpr.likelihoods.gp",
    "torchrl_bpr.likelihoods.mlp",
    "torchrl_bpr.likelihoods.signal",
    "torchrl_bpr.trainers.td3",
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
