"""Sphinx configuration of the torchrl-bpr documentation site.

Build (the README's command; output in the ignored ``docs/_build``)::

    python -m sphinx -E -W --keep-going -n -b html docs docs/_build/html

Why Sphinx (autodoc + napoleon, myst-parser for the Markdown pages, sphinx-gallery for the
tutorials) rather than MkDocs + mkdocstrings: the docstrings are written in reST roles
(``:class:`~torchrl_bpr.BeliefTransform```, ``:func:``, ``:meth:``, double-backtick literals)
with Google sections, and the tutorials are sphinx-gallery scripts; Sphinx reads both as they
are, and ``-n`` (nitpicky) with ``-W`` turns every unresolved reference into a build error.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
# The tutorials' progress bars and the library's thread settings stay quiet in a build.
os.environ.setdefault("TQDM_DISABLE", "1")

project = "torchrl-bpr"
author = "torchrl-bpr contributors"
copyright = "torchrl-bpr contributors"
release = version = importlib.import_module("torchrl_bpr").__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "results/**", "tutorials/**", "make_*.py",
                    "auto_tutorials/*.ipynb", "auto_tutorials/*.py", "auto_tutorials/*.zip",
                    "auto_tutorials/*.json"]
# The default role is ``literal``: a single-backtick span in a docstring is code, not a
# reference that might not resolve.
default_role = "literal"

html_theme = "alabaster"
html_title = "torchrl-bpr"
html_static_path: list[str] = []

# -- autodoc / napoleon (Google-style docstrings) ------------------------------------------------
# ``ignore-module-all``: a module's page documents what the module defines, not what its
# ``__all__`` re-exports (each object once, where it is defined).
autodoc_default_options = {"members": True, "show-inheritance": True,
                           "member-order": "bysource", "ignore-module-all": True}
autodoc_typehints = "signature"
autodoc_preserve_defaults = False
autoclass_content = "class"
# gymnasium's and torch's docstrings of the methods an env or module overrides are theirs, not ours.
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

# -- MyST (the Markdown pages) -------------------------------------------------------------------
myst_heading_anchors = 4
myst_enable_extensions = ["colon_fence"]

# -- sphinx-gallery (docs/tutorials/*.py as pages) ----------------------------------------------
# The tutorials are rendered, not executed: the test suite runs them (tests/test_docs.py), and
# own_task_family.py trains policies for minutes.
sphinx_gallery_conf = {
    "examples_dirs": ["tutorials"],
    "gallery_dirs": ["auto_tutorials"],
    "plot_gallery": "False",
    "download_all_examples": False,
    "write_computation_times": False,
    "show_signature": False,
    "filename_pattern": r"^$",
    "ignore_pattern": r"__init__\.py",
}

# -- strict references ---------------------------------------------------------------------------
nitpicky = True
# Third-party names are not resolved (no intersphinx: the build stays offline); every name of
# this package must resolve.
nitpick_ignore_regex = [
    # Type variables of generic signatures.
    ("py:class", r"torchrl_bpr\._config\.C|torchrl_bpr\.harness\.cli\.T"),
    ("py:.*", r"(torch|torchrl|tensordict|gymnasium|gym|gpytorch|numpy|np|matplotlib|mujoco|"
              r"Box2D|tqdm|stable_baselines3|collections|typing|os|json|pathlib|dataclasses|"
              r"argparse|enum|abc|concurrent|multiprocessing|warnings)(\..*)?"),
    # Builtins and standard-library names in signatures and docstrings.
    ("py:.*", r"(int|float|str|bool|bytes|dict|list|tuple|set|frozenset|type|object|callable|"
              r"None|Any|Callable|Iterable|Iterator|Sequence|Mapping|Path|PathLike|TypeVar|"
              r"Self|Literal|Optional|Union|ClassVar|Generator|NamedTuple|Exception|"
              r"ValueError|TypeError|KeyError|ImportError|RuntimeError|OSError|"
              r"FileNotFoundError|NotImplementedError|AssertionError|Warning|UserWarning)"),
]


def _documented(env) -> dict[int, tuple[str, str]]:
    """id(object) -> (full name, objtype) of every object that autodoc documented."""
    cache = getattr(env, "_bpr_documented", None)
    if cache is not None and cache[0] == len(env.domaindata["py"]["objects"]):
        return cache[1]
    table = {}
    for name, entry in env.domaindata["py"]["objects"].items():
        obj = _resolve(name)
        # Only objects with an identity of their own: a documented constant equal to another
        # (two 0.5s) must not capture references to it.
        if (inspect.isclass(obj) or inspect.isroutine(obj) or inspect.ismodule(obj)
                or isinstance(obj, property)) and not getattr(entry, "aliased", False):
            table.setdefault(id(obj), (name, entry.objtype))
    env._bpr_documented = (len(env.domaindata["py"]["objects"]), table)
    return table


def _resolve(name: str):
    """The object a dotted name of this package points at, or None."""
    if not name.startswith("torchrl_bpr"):
        return None
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


def _alias_reference(app, env, node, contnode):
    """Resolve a name of this package that autodoc documented under another path.

    ``torchrl_bpr.BeliefTransform`` and ``torchrl_bpr.envs.make`` are re-exports of
    ``torchrl_bpr.belief.BeliefTransform`` and ``torchrl_bpr.envs._factory.make``; a bare
    ``:meth:`fit_task``` in a class's docstring names that class's method. The name is resolved
    by importing it; it links to the documented object, or to the documented object that holds
    it (``TrainResult.wall_seconds``, an ``Attributes:`` entry). A name that exists but has no
    documentation of its own (a method without a docstring, a private helper) is shown as code,
    unlinked; a name that does not exist stays a warning, and ``-W`` fails the build.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip("~.")
    candidates = [target]
    modname, clsname = node.get("py:module"), node.get("py:class")
    if modname and not target.startswith("torchrl_bpr"):
        if clsname:
            candidates.insert(0, f"{modname}.{clsname}.{target}")
        candidates.append(f"{modname}.{target}")
    documented = _documented(env)
    domain = env.get_domain("py")
    for name in candidates:
        parts = name.split(".")
        for cut in range(len(parts), 0, -1):
            obj = _resolve(".".join(parts[:cut]))
            if obj is None:
                continue
            found = documented.get(id(obj))
            if found is not None:
                full = ".".join([found[0], *parts[cut:]])
                results = domain.resolve_any_xref(env, node["refdoc"], app.builder, full, node,
                                                  contnode)
                if results:
                    return results[0][1]
            if cut == len(parts):
                return contnode  # exists, documented nowhere: code, not a link
    return None


def _factory_defaults(app, what, name, obj, options, signature, return_annotation):
    """A dataclass field's ``default_factory`` shows as ``<factory>``, which is not Python: Sphinx
    would then split the signature at every comma (``tuple[int`` | ``...]``). Show ``...``."""
    if what == "class" and signature == "(*args, **kwargs)":
        # tensordict's module metaclass wraps __init__; show the class's own.
        from sphinx.util.inspect import signature as sphinx_signature
        from sphinx.util.inspect import stringify_signature
        try:
            sig = sphinx_signature(obj.__init__, bound_method=True)
        except (TypeError, ValueError):
            return None
        signature = stringify_signature(sig, show_return_annotation=False)
    if signature and "<factory>" in signature:
        return signature.replace("<factory>", "..."), return_annotation
    return signature, return_annotation


def setup(app):
    app.connect("missing-reference", _alias_reference)
    app.connect("autodoc-process-signature", _factory_defaults)
