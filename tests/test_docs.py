"""The tutorials run, the library's docstring examples hold, and the pages speak of the project."""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import os
import re
import runpy
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
TUTORIALS = sorted((DOCS / "tutorials").glob("*.py"))
#: the tutorials that take more than a few seconds (marked slow)
SLOW_TUTORIALS = ("own_task_family.py", "continual_nav2d.py")
BATCHED_ENV_TUTORIALS = ("reuse_in_a_collector.py",)  # closes torchrl ParallelEnvs of its own
DOCTEST_MODULES = [
    "torchrl_bpr.belief",
    "torchrl_bpr.belief.config",
    "torchrl_bpr.library",
    "torchrl_bpr.policies",
    "torchrl_bpr.rollout",
    "torchrl_bpr.rollout.episodes",
    "torchrl_bpr.rollout.switch",
    "torchrl_bpr.reuse_selector",
    "torchrl_bpr.selector",
    "torchrl_bpr.testing.synthetic",
    "torchrl_bpr.testing.toy",
    "torchrl_bpr._config",
    "torchrl_bpr.likelihoods.gp",
    "torchrl_bpr.likelihoods.gp_config",
    pytest.param("torchrl_bpr.likelihoods.mlp", marks=pytest.mark.slow),
    "torchrl_bpr.likelihoods.mlp_config",
    "torchrl_bpr.likelihoods.mlp_fit",
    "torchrl_bpr.likelihoods.signal",
    "torchrl_bpr.trainers.config",
    "torchrl_bpr.trainers.td3",
    "torchrl_bpr.trainers.warm_start",
    "torchrl_bpr.envs._checks",
    "torchrl_bpr.envs._extras",
    "torchrl_bpr.envs._factory",
    "torchrl_bpr.presets",
    "torchrl_bpr.presets.family",
    "torchrl_bpr.presets.registry",
    "torchrl_bpr.sources",
    "torchrl_bpr.sources.build",
    "torchrl_bpr.experiments.results",
    "torchrl_bpr.experiments.cli",
    "torchrl_bpr.experiments.continual_trials",
    "torchrl_bpr.experiments.continual_results",
    "torchrl_bpr.experiments.benchmark_record",
]


README = DOCS.parent / "README.md"


def _no_warnings(caught):
    """Nothing but third-party deprecations (torch.jit.script, torchrl's WeightUpdaterBase)."""
    shown = [f"{w.category.__name__} at {w.filename}:{w.lineno}: {w.message}" for w in caught
             if not issubclass(w.category, DeprecationWarning)]
    assert not shown, "\n".join(shown)


def _tutorial_marks(p):
    return [m for m, names in ((pytest.mark.slow, SLOW_TUTORIALS),
                               (pytest.mark.torchrl_batched_env, BATCHED_ENV_TUTORIALS))
            if p.name in names]


@pytest.mark.parametrize("path", [pytest.param(p, marks=_tutorial_marks(p)) for p in TUTORIALS],
                         ids=lambda p: p.name)
def test_tutorial_runs(path):
    """Each tutorial runs, and without a warning (none of them filters warnings)."""
    assert "filterwarnings" not in path.read_text()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        runpy.run_path(str(path), run_name="__main__")
    _no_warnings(caught)


@pytest.mark.slow
def test_collector_tutorial_exits_as_a_script(tmp_path):
    """The collector tutorial, run as a script, ends: its MultiSyncCollector is shut down so
    that torchrl's weight-synchronisation objects do not block the interpreter's exit."""
    path = DOCS / "tutorials" / "reuse_in_a_collector.py"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(README.parent), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = subprocess.Popen([sys.executable, str(path)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # its workers too are ended on a hang
    try:
        out, _ = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"{path.name} did not exit within 300 s; its output:\n{out[-3000:]}")
    assert proc.returncode == 0, out[-3000:]
    # the MultiSyncCollector's part ran: each target's own source policy acted
    assert "target (10.5, 10.0): policy 0 acted in" in out
    assert "target (-7.0, -7.5): policy 2 acted in" in out


@pytest.mark.parametrize("page", [README, DOCS / "concepts.md"], ids=lambda p: p.name)
def test_first_snippet_runs_without_warnings(monkeypatch, tmp_path, page):
    """The first code block of the README and of the concepts page (reuse on nav2d in a torchrl
    Collector) runs quietly (torchrl's FutureWarnings included), from any working directory (the
    built-in library comes from torchrl_bpr.zoo)."""
    code = page.read_text().split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(code, str(page), "exec"), {"__name__": "snippet"})
    _no_warnings(caught)


def test_concepts_snippets_run_without_warnings(monkeypatch, tmp_path):
    """Every code block of the concepts page runs, and quietly (a block that shows a warning
    records it itself)."""
    page = DOCS / "concepts.md"
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), re.S)
    assert len(blocks) > 1
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            exec(compile(code, str(page), "exec"), {"__name__": "snippet"})
        _no_warnings(caught)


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


#: The user-facing pages: the README, the site's pages (the generated results and performance
#: pages included) and the tutorials; and the code whose docstrings and comments users read
#: (the API pages are made from the package's docstrings). The changelog is left out: it is the
#: place for history.
USER_PAGES = sorted({README, *DOCS.glob("*.md"), *DOCS.glob("*.rst"), *DOCS.glob("api/**/*.rst"),
                     *DOCS.glob("tutorials/*.rst"), *TUTORIALS} - {DOCS / "changelog.md"})
CODE = sorted(p for folder in ("torchrl_bpr", "recipes", "benchmarks")
              for p in (README.parent / folder).rglob("*.py")) + sorted(DOCS.glob("*.py"))
#: How the development process shows in prose: issue numbers, sessions, red-teaming. Issue
#: numbers only with their number ("issue #7", "issue 7"), so that "an issue with X" passes.
PROCESS_TALK = re.compile(r"\bissues?\s*#?\s*\d+|\bsessions?\b|\bred[- ]?team", re.IGNORECASE)


def test_user_pages_speak_of_the_project():
    """No user-facing page or code comment talks of issues, sessions or red-teaming (the
    project's history is CHANGELOG.md, the history of runs the results pages)."""
    assert DOCS / "concepts.md" in USER_PAGES and DOCS / "results.md" in USER_PAGES
    assert README.parent / "torchrl_bpr" / "belief" / "__init__.py" in CODE
    found = [f"{path.relative_to(README.parent)}:{n}: {line.strip()}"
             for path in USER_PAGES + CODE
             for n, line in enumerate(path.read_text().splitlines(), 1)
             if PROCESS_TALK.search(line)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("line", ["see issue #7", "as in issue 12", "this session's run",
                                  "red-team review", "Sessions 1 and 2"])
def test_process_talk_is_recognised(line):
    assert PROCESS_TALK.search(line)


@pytest.mark.parametrize("line", ["an issue with the build", "GitHub issues", "issued 3 times",
                                  "the possession of", "a tissue", "the red curve"])
def test_ordinary_words_pass(line):
    assert not PROCESS_TALK.search(line)


def test_envs_page_gives_the_humanoid_goal_bonus_of_the_code():
    """The reward formula on docs/envs.md uses HumanoidNavEnv's default goal bonus."""
    import inspect

    from torchrl_bpr.envs.humanoid import HumanoidNavEnv

    bonus = inspect.signature(HumanoidNavEnv).parameters["goal_bonus"].default
    formula = next(line for line in (DOCS / "envs.md").read_text().splitlines()
                   if line.startswith("Reward `5 [1 < z < 2]"))
    assert re.search(r"\+ (\d+) \[reached\]", formula).group(1) == f"{bonus:g}"


def test_settings_page_quotes_the_committed_paper_gp_run():
    """docs/settings.md's numbers for the paper's GP on 2-D Navigation are those of the
    committed paper-settings run it cites."""
    import json

    path = "docs/results/paper-model-nav2d/results.json"
    run = json.loads((DOCS.parent / path).read_text())["methods"]
    paragraph = next(p for p in (DOCS / "settings.md").read_text().split("\n\n") if path in p)
    text = " ".join(paragraph.split())
    assert f"ours {run['ours']['mean_return']:.2f} against the oracle's " \
           f"{run['oracle']['mean_return']:.2f}" in text
    assert f"median {run['ours']['identification_steps_median']:g} steps" in text
