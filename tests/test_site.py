"""The documentation site builds, with every warning (a broken reference included) an error."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# The [docs] extra; the API pages import every env module, so the simulators too ([all]).
TOOLS = ("sphinx", "myst_parser", "sphinx_gallery")
SIMULATORS = ("mujoco", "Box2D")
MISSING = [name for name in TOOLS + SIMULATORS if importlib.util.find_spec(name) is None]


@pytest.mark.slow
@pytest.mark.skipif(bool(MISSING), reason=f"{', '.join(MISSING)} not installed: the site needs "
                    "the [docs] extra and, for the env pages, [all] (pip install -e \".[all,docs]\")")
def test_site_builds_without_warnings(tmp_path):
    """The README's build command (``-W -n``: warnings and unresolved references fail it), into a
    temporary folder; ``-E`` so nothing is taken from an earlier build."""
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-E", "-W", "--keep-going", "-n", "-q", "-b", "html",
         "-d", str(tmp_path / "doctrees"), str(ROOT / "docs"), str(tmp_path / "html")],
        cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-8000:]
    html = tmp_path / "html"
    for page in ("index", "api/belief", "api/likelihoods/gp", "api/trainers",
                 "auto_tutorials/synthetic_reuse", "concepts", "results"):
        assert (html / f"{page}.html").is_file(), page
    # A re-exported name links to where it is documented.
    assert 'href="api/belief.html#torchrl_bpr.belief.BeliefTransform"' in \
        (html / "index.html").read_text()
