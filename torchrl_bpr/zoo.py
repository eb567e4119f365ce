"""The built-in policy libraries: the source policies and observation models of the task
families that ship with the package (``zoo/<family>`` in the repository).

Each folder under ``zoo/`` that holds a library is one entry, found by its family name: a new
folder is picked up without code changes. A wheel carries them as package data
(``torchrl_bpr/_zoo``); a source checkout or an editable install (``pip install -e .``) reads
the repository's ``zoo/``. :meth:`PolicyLibrary.load <torchrl_bpr.PolicyLibrary.load>` on a path
still loads any library folder.

Examples:
    >>> from torchrl_bpr import zoo
    >>> {"cartpole", "nav2d"} <= set(zoo.names())
    True
    >>> zoo.load("nav2d").domain
    'nav2d'
"""

from __future__ import annotations

from pathlib import Path

import torch

from .library import MANIFEST, PolicyLibrary

__all__ = ["load", "names", "path"]

_PACKAGE = Path(__file__).resolve().parent


def _roots() -> list[Path]:
    """Where the built-in libraries are: the wheel's package data, then the repository's zoo/
    (a source checkout or an editable install)."""
    return [root for root in (_PACKAGE / "_zoo", _PACKAGE.parent / "zoo") if root.is_dir()]


def names() -> list[str]:
    """The families that have a built-in library, sorted."""
    return sorted({folder.name for root in _roots() for folder in root.iterdir()
                   if (folder / MANIFEST).is_file()})


def path(family: str) -> Path:
    """The folder of ``family``'s built-in library.

    Raises:
        FileNotFoundError: no built-in library of that name (the message lists those there
            are).
    """
    for root in _roots():
        folder = root / family
        if (folder / MANIFEST).is_file():
            return folder
    raise FileNotFoundError(
        f"no built-in policy library of the family {family!r}; the built-in ones are "
        f"{names()} (a library folder of your own loads with PolicyLibrary.load(path))")


def load(family: str, *, device: torch.device | str | None = None) -> PolicyLibrary:
    """``family``'s built-in library, loaded as :meth:`PolicyLibrary.load
    <torchrl_bpr.PolicyLibrary.load>` does (checksums checked, policies frozen, on ``device``)."""
    return PolicyLibrary.load(path(family), device=device)
