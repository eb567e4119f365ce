"""Flag checks the recipes share: a bad value is a usage error naming the flag (argparse's exit
code 2, no traceback), raised while the arguments are parsed, before any training or
evaluation. A recipe that found ``--trials 0`` only after its oracle evaluation, or an ``--out``
that is a file only when it writes its results, would have spent that work for nothing.

The ``type=`` converters check one value; the ``check_*`` functions check a value against the
domain, the library or the other flags, through ``parser.error``.

Examples:
    >>> import argparse
    >>> from torchrl_bpr.harness.cli import discount, positive_int
    >>> p = argparse.ArgumentParser(prog="recipe", exit_on_error=False)
    >>> _ = p.add_argument("--trials", type=positive_int)
    >>> _ = p.add_argument("--gamma", type=discount)
    >>> p.parse_args(["--trials", "3", "--gamma", "1"])
    Namespace(trials=3, gamma=1.0)
    >>> p.parse_args(["--trials", "0"])
    Traceback (most recent call last):
        ...
    argparse.ArgumentError: argument --trials: must be an integer >= 1, got '0'
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any, Sequence

from .. import envs
from ..presets import domain_help, get_family
from .results import load_targets, read_manifest

__all__ = [
    "check_indices",
    "check_library",
    "check_new_library_dir",
    "check_stored_transitions",
    "check_targets",
    "discount",
    "domain",
    "domain_help",
    "finite_float",
    "fraction",
    "non_negative_int",
    "output_dir",
    "output_file",
    "positive_float",
    "positive_float_or_auto",
    "positive_float_or_none",
    "positive_int",
]


def domain(text: str) -> str:
    """A task family spec (a registered name or ``module:ATTR``, see
    :func:`torchrl_bpr.presets.get_family`), checked to resolve; returned as given, since that
    string is what a library records and a later recipe call resolves again."""
    try:
        get_family(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def _int(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer ``>= 1`` (counts of episodes, trials, frames, threads, ...)."""
    return _int(text, 1)


def non_negative_int(text: str) -> int:
    """An integer ``>= 0`` (seeds, indices, counts where 0 means none)."""
    return _int(text, 0)


def _float(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def finite_float(text: str) -> float:
    """A finite number (not ``nan`` or ``inf``)."""
    value = _float(text)
    if value is None:
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number ``> 0`` (learning rates, noise scales)."""
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def positive_float_or_auto(text: str) -> float | str:
    """``"auto"`` or a finite number ``> 0`` (BPR's eps_U, a standard deviation)."""
    if text == "auto":
        return text
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a finite number > 0, got {text!r}")
    return value


def positive_float_or_none(text: str) -> float | None:
    """A finite number ``> 0``, or ``"none"`` (no bound)."""
    if text.lower() == "none":
        return None
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0 or 'none', got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number in ``[0, 1)``."""
    value = _float(text)
    if value is None or not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1), got {text!r}")
    return value


def discount(text: str) -> float:
    """A discount factor in ``(0, 1]``: 0 would make every return its first reward alone."""
    value = _float(text)
    if value is None or not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1], got {text!r}")
    return value


def _blocking_file(path: Path) -> Path | None:
    """The existing non-directory that ``path`` would have to be inside, if any."""
    for parent in path.absolute().parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def output_dir(text: str) -> Path:
    """A directory to write into: it may not exist yet, but it is not a file or inside one."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is an existing file, not a directory")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} is inside {str(blocking)!r}, which is a file")
    return path


def output_file(text: str) -> Path:
    """A file to write: not an existing directory, and not inside a file."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is an existing directory, not a file")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} is inside {str(blocking)!r}, which is a file")
    return path


def check_indices(parser: argparse.ArgumentParser, flag: str, values: int | Sequence[int] | None,
                  count: int, what: str) -> None:
    """Every index in ``values`` is below ``count`` (``what``: what they index, in words)."""
    if values is None:
        return
    for value in [values] if isinstance(values, int) else values:
        if not 0 <= value < count:
            parser.error(f"{flag} {value}: there are {count} {what} (indices 0 to {count - 1})")


def check_library(parser: argparse.ArgumentParser, domain: str | None,
                  path: str | os.PathLike | None, flag: str = "--library") -> dict:
    """The manifest of the library at ``path`` (default ``zoo/<domain>``) of ``domain``."""
    try:
        return read_manifest(domain, path)
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"{flag}: {err}")


def check_new_library_dir(parser: argparse.ArgumentParser, domain: str, path: Path,
                          flag: str = "--out") -> None:
    """``path`` can receive a library of ``domain``: new, empty, or a library of ``domain`` to
    resume (``PolicyLibrary.save`` would refuse anything else, but only after the training)."""
    if not path.is_dir():
        return
    if (path / "manifest.json").exists():
        check_library(parser, domain, path, flag)
    elif any(path.iterdir()):
        parser.error(f"{flag} {path}: the directory exists, is not empty and holds no policy "
                     "library; not overwriting it")


def check_stored_transitions(parser: argparse.ArgumentParser, manifest: dict, flag: str,
                             needed: int, what: str, hint: str = "") -> None:
    """Every task of the library stores at least ``needed`` transitions (``what``: why;
    ``hint``: what to do instead)."""
    stored = {t.get("name"): t.get("num_transitions") or 0 for t in manifest["tasks"]}
    short = {name: n for name, n in stored.items() if n < needed}
    if short:
        parser.error(f"{flag}: {what} needs {needed} stored transitions per task, but the library "
                     f"stores {short}" + (f"; {hint}" if hint else ""))


def check_targets(parser: argparse.ArgumentParser, domain: str,
                  path: str | os.PathLike | None, flag: str = "--targets",
                  default: Sequence[dict[str, Any]] | None = None) -> list[dict]:
    """The target tasks of ``path`` (``default``, or the paper's near targets, without it), each
    built once, so that a value its env refuses (a gear of 0) fails here."""
    if path is None:
        return [dict(t) for t in default] if default is not None else load_targets(domain)
    try:
        targets = load_targets(domain, path)
        for task in targets:
            envs.make_gym(domain, **task).close()
    except ValueError as err:
        parser.error(f"{flag}: {err}")
    return targets
