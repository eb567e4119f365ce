"""The package keeps its three floors (core, training, experiments): every import runs down or
along a floor, no two rooms import each other, package imports are made at the top of a module,
and modules and functions stay short enough to read (``tools/import_graph.py`` draws it)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parent.parent / "tools" / "import_graph.py"


@pytest.fixture(scope="module")
def drawing():
    spec = importlib.util.spec_from_file_location("import_graph", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["import_graph"] = module
    spec.loader.exec_module(module)
    return module.draw()


@pytest.mark.parametrize("part", ["unplaced_rooms", "upward_imports", "circles",
                                  "imports_inside_functions", "modules_over_limit",
                                  "functions_over_limit"])
def test_layout_part_is_empty(drawing, part):
    assert drawing[part] == [], f"{part}: {drawing[part]}"


def test_every_floor_is_used(drawing):
    assert set(drawing["declared_floor"].values()) == {"core", "training", "experiments"}


def test_concepts_page_draws_the_same_floors(drawing):
    """docs/concepts.md's picture names every room on its declared floor."""
    page = (TOOL.parent.parent / "docs" / "concepts.md").read_text()
    start = page.index("<!-- floors -->")
    picture = page[start:page.index("<!-- /floors -->")]
    for floor in ("core", "training", "experiments"):
        line = next(ln for ln in picture.splitlines() if ln.lower().startswith(f"| {floor}"))
        rooms = {room for room, f in drawing["declared_floor"].items() if f == floor}
        named = {r.strip("`/ ").split(".")[0] for r in line.split("|")[2].split(",")}
        assert named == rooms, (floor, named ^ rooms)
