"""Draw the package's imports: modules grouped into rooms, imports as arrows.

Prints, as JSON, each room's floor (0 for a room that imports no other room), the imports
that run back up (from a lower floor to a higher one: impossible once there are no circles,
so they are listed against the declared floors of ``LAYOUT``), the circles between rooms, the
package imports made inside functions, modules over ``MAX_MODULE_LINES`` and functions over
``MAX_FUNCTION_LINES``.

    python tools/import_graph.py            # the drawing, as JSON
    python tools/import_graph.py --check    # exit 1 when the layout is broken
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

PACKAGE = "torchrl_bpr"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
#: Imports that may be made inside a function: optional dependencies, imported on first use.
OPTIONAL = ("matplotlib", "ray", "mujoco", "Box2D", "gymnasium.envs.box2d", "pygame")


#: The floor of every room (a top-level module or folder of the package). A room imports only
#: rooms on its own floor or below; ``docs/concepts.md`` draws the same map.
LAYOUT = {
    # core: what a TorchRL user composes
    "_config": "core", "_io": "core", "_library_io": "core", "_machine": "core", "bayes": "core",
    "belief": "core",
    "selector": "core", "reuse_selector": "core", "library": "core", "policies": "core",
    "likelihoods": "core", "envs": "core", "presets": "core", "rollout": "core",
    "baselines": "core", "zoo": "core",
    # training: what learns a policy or a model
    "trainers": "training", "executor": "training", "continual": "training",
    "sources": "training",
    # experiments: the paper's protocols, their results and the test builders
    "experiments": "experiments", "testing": "experiments", "harness": "experiments",
    "synthetic": "experiments",
}


def room_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve(module: str, is_package: bool, node: ast.ImportFrom | ast.Import) -> list[str]:
    """The absolute names an import statement refers to."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level == 0:
        base = node.module or ""
    else:
        pkg = module.split(".") if is_package else module.split(".")[:-1]
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join(pkg + ([node.module] if node.module else []))
    # ``from pkg import sub`` may name a submodule.
    return [base] + [f"{base}.{alias.name}" for alias in node.names]


def scan():
    modules = {}
    for path in sorted(ROOT.rglob("*.py")):
        name = module_name(path)
        source = path.read_text()
        modules[name] = (path, ast.parse(source), len(source.splitlines()))
    return modules


def top_level_imports(tree: ast.Module):
    """Import statements run at import time (module level, and in module-level if/try)."""
    out, inner = [], []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                (inner if in_function else out).append(child)
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, True)
            else:
                visit(child, in_function)

    visit(tree, False)
    return out, inner


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args(argv)
    drawing = draw()
    print(json.dumps(drawing, indent=1))
    if args.check:
        return 1 if any(drawing[k] for k in BROKEN) else 0
    return 0


#: The parts of the drawing that must be empty.
BROKEN = ("unplaced_rooms", "upward_imports", "circles", "imports_inside_functions",
          "modules_over_limit", "functions_over_limit")


def draw() -> dict:
    """The drawing of the package (see the module's docstring)."""
    modules = scan()
    known = set(modules)
    edges: dict[str, set[str]] = {}
    module_edges = []
    inner_imports = []
    for name, (path, tree, _) in modules.items():
        is_package = path.name == "__init__.py"
        outer, inner = top_level_imports(tree)
        for node in outer:
            if isinstance(node, ast.ImportFrom) and node.module == "__future__":
                continue
            for target in resolve(name, is_package, node):
                if target in known and target != name:
                    a, b = room_of(name), room_of(target)
                    module_edges.append((name, target))
                    if a != b and b != "":
                        edges.setdefault(a, set()).add(b)
        for node in inner:
            targets = [t for t in resolve(name, is_package, node) if t.split(".")[0] == PACKAGE]
            if targets:
                inner_imports.append(f"{name}:{node.lineno} -> {targets[0]}")

    rooms = sorted({room_of(m) for m in modules} - {""})
    # Floors by longest path downward; circles found by DFS.
    floor, cycles, state = {}, [], {}

    def depth(room, stack):
        if state.get(room) == 1:
            cycles.append(stack[stack.index(room):] + [room])
            return 0
        if room in floor:
            return floor[room]
        state[room] = 1
        below = [depth(t, stack + [room]) for t in sorted(edges.get(room, ()))]
        state[room] = 2
        floor[room] = 1 + max(below) if below else 0
        return floor[room]

    for room in rooms:
        depth(room, [])

    level = {room: LAYOUT[room] for room in rooms if room in LAYOUT}
    unplaced = [room for room in rooms if room not in LAYOUT]
    order = {"core": 0, "training": 1, "experiments": 2}
    upward = sorted(
        f"{a} ({level[a]}) -> {b} ({level[b]})"
        for a, targets in edges.items()
        for b in targets
        if a in level and b in level and order[level[b]] > order[level[a]]
    )
    long_modules, long_functions = [], []
    for name, (_, tree, lines) in modules.items():
        doc = ast.get_docstring(tree) or ""
        excused = "must be this long" in doc
        if lines > MAX_MODULE_LINES and not excused:
            long_modules.append(f"{name} ({lines})")
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and not excused:
                    long_functions.append(f"{name}.{node.name} ({n})")
    return {
        "rooms": len(rooms),
        "floors": 1 + max(floor.values()),
        "floor_of_room": dict(sorted(floor.items(), key=lambda kv: (kv[1], kv[0]))),
        "declared_floor": level,
        "unplaced_rooms": unplaced,
        "upward_imports": upward,
        "circles": cycles,
        "imports_inside_functions": inner_imports,
        "modules_over_limit": long_modules,
        "functions_over_limit": sorted(long_functions),
    }


if __name__ == "__main__":
    sys.exit(main())
