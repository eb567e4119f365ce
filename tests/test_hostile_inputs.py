"""Files other people send, and inputs at the edges: a data file never names code to import,
and every odd input gets an error naming it (docs/robustness.md)."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

from torchrl_bpr import sources
from torchrl_bpr.harness import cli, toy_library
from torchrl_bpr.harness.results import display_name, read_manifest

ROOT = Path(__file__).resolve().parents[1]


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"hostile_recipe_{name}",
                                                  ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# -- a recorded domain never imports --------------------------------------------------------
PAYLOAD = "bpr_hostile_payload"  # a unique package name: nothing else imports it


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A data folder (the current directory) holding a nav2d library whose manifest names the
    ``module:ATTR`` of a package shipped next to it, and a ``results.json`` naming it too: the
    package's code, if it ran, would write ``ran.txt``."""
    package = tmp_path / PAYLOAD
    package.mkdir()
    marker = tmp_path / "ran.txt"
    (package / "evil.py").write_text(
        f"open({str(marker)!r}, 'w').write('ran')\n"
        "from torchrl_bpr.presets import get_family\nFAMILY = get_family('nav2d')\n")
    toy_library(samples=20).save(tmp_path / "lib")
    manifest = json.loads((tmp_path / "lib" / "manifest.json").read_text())
    manifest["domain"] = f"{PAYLOAD}.evil:FAMILY"
    (tmp_path / "lib" / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.chdir(tmp_path)
    yield tmp_path, marker
    for name in [m for m in sys.modules if m.startswith(PAYLOAD)]:
        sys.modules.pop(name)


def test_a_recorded_domain_is_never_imported(planted):
    root, marker = planted
    spec = f"{PAYLOAD}.evil:FAMILY"
    # the recipes' --library check, before any work
    with pytest.raises(ValueError, match=f"holds a '{PAYLOAD}.evil:FAMILY' library, not 'nav2d'"):
        read_manifest("nav2d", root / "lib")
    # train_sources resuming the library
    training = sources.training_settings("nav2d")
    with pytest.raises(ValueError, match="another domain"):
        sources.open_library("nav2d", root / "lib", training)
    # the display name of a results.json's domain (replot, the tables)
    assert display_name(spec) == spec
    # model_check without --domain takes only a registered name from the manifest
    model_check = load_recipe("model_check")
    with pytest.raises(SystemExit) as exit_info:
        model_check.parse_args(["--library", str(root / "lib"), "--start", "0"])
    assert exit_info.value.code == 2
    assert not marker.exists() and not any(m.startswith(PAYLOAD) for m in sys.modules)
    # the user's own --domain runs the user's module, as a plugin would
    assert cli.domain(spec) == spec and marker.exists()


def test_replot_draws_a_results_file_without_importing_its_domain(planted):
    from torchrl_bpr.harness import plots

    root, marker = planted
    results = {"domain": f"{PAYLOAD}.evil:FAMILY", "recipe": "sample_size", "episodes": 2,
               "trials": 1, "targets": [[1.0, 1.0]], "sample_sizes": [20],
               "methods": {"ours_n20": {"per_episode_mean": [1.0, 2.0],
                                        "per_episode_ci_low": [0.0, 1.0],
                                        "per_episode_ci_high": [2.0, 3.0]}},
               "config": {}, "wall_seconds": 1.0}
    (root / "run").mkdir()
    (root / "run" / "results.json").write_text(json.dumps(results))
    plots.main([str(root / "run")])
    assert not marker.exists()


@pytest.mark.parametrize("code, says", [
    ("def broken(:\n", r"failed \(.*bpr_hostile_broken.py, line 1\): SyntaxError"),
    ("raise RuntimeError('no gpu here')\n", "failed: RuntimeError: no gpu here"),
    ("import sys\nsys.exit(3)\n", "failed: SystemExit: 3"),
])
def test_a_domain_module_that_fails_to_import_is_a_usage_error(tmp_path, monkeypatch, capsys,
                                                               code, says):
    (tmp_path / "bpr_hostile_broken.py").write_text(code)
    monkeypatch.chdir(tmp_path)
    train_sources = load_recipe("train_sources")
    try:
        with pytest.raises(SystemExit) as exit_info:
            train_sources.parse_args(["--domain", "bpr_hostile_broken:F", "--out",
                                      str(tmp_path / "out")])
    finally:
        sys.modules.pop("bpr_hostile_broken", None)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--domain" in err and "bpr_hostile_broken" in err
    assert re.search(says, err), err
