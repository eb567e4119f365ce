"""Trials written as they finish, so that a rerun goes on from them.

A :class:`TrialStore` is a folder (``OUT/trials``) holding ``settings.json``, a description of
everything a trial's result depends on, and one ``trial-<r>.pt`` per finished trial, written
atomically when the trial ends. A rerun with the same settings loads the finished trials and runs
only the others (``--trials N`` larger than before adds trials); a rerun with other settings is
refused with an error naming the settings that differ, since its trials could not be mixed with
the stored ones. A table of many CPU-hours is so built over several runs, trial by trial.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> folder = Path(tempfile.mkdtemp()) / "trials"
    >>> store = TrialStore(folder, {"domain": "nav2d", "episodes": 10})
    >>> store.save(0, {"returns": [1.0, 2.0]})
    >>> store.finished(3), store.load(0)
    ([0], {'returns': [1.0, 2.0]})
    >>> TrialStore(folder, {"domain": "nav2d", "episodes": 20})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: ... holds trials of other settings (episodes: 10 there, 20 here)...
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from .._io import atomic_torch_save, atomic_write_text, load_torch

__all__ = ["TrialStore", "describe_settings"]


class TrialStore:
    """The finished trials of one experiment in ``folder``, for the settings ``settings``.

    Args:
        folder: where the trials are kept (made if missing).
        settings: a JSON-friendly description of everything a trial depends on
            (:func:`describe_settings` makes one of configs, tensors and functions). The first
            run records it; a later one must give the same.

    Raises:
        ValueError: ``folder`` holds trials of other settings, or a ``settings.json`` that is
            not one.
    """

    def __init__(self, folder: str | os.PathLike, settings: dict):
        self.folder = Path(folder)
        self.settings = json.loads(json.dumps(settings, allow_nan=False, sort_keys=True))
        path = self.folder / "settings.json"
        if path.exists():
            try:
                recorded = json.loads(path.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"{path} is not a trial store's settings file ({err}); move "
                                 "it away or choose another --out") from err
            if recorded != self.settings:
                raise ValueError(
                    f"{self.folder} holds trials of other settings ({_differences(recorded, self.settings)}): "
                    "rerun with the settings they were made with to add trials, or choose "
                    "another --out")
        else:
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(self.settings, indent=1, sort_keys=True))

    def path(self, trial: int) -> Path:
        return self.folder / f"trial-{int(trial)}.pt"

    def finished(self, trials: int) -> list[int]:
        """The trials among ``range(trials)`` that are stored."""
        return [r for r in range(trials) if self.path(r).exists()]

    def save(self, trial: int, record: Any) -> None:
        """Store trial ``trial``'s record (tensors and plain types only), atomically."""
        atomic_torch_save(record, self.path(trial))

    def load(self, trial: int) -> Any:
        """Trial ``trial``'s record (read with ``weights_only=True``: no code runs)."""
        return load_torch(self.path(trial), f"trial {trial} of the trial store {self.folder}")


def describe_settings(obj: Any) -> Any:
    """A JSON-friendly description of ``obj`` that is the same for equal settings: dataclasses
    and mappings as dicts, tensors as lists, functions and partials by their qualified names
    and arguments, paths as strings, other objects by their type and their ``__dict__``.

    Examples:
        >>> import functools
        >>> describe_settings({"rule": functools.partial(max, 3), "bounds": torch.tensor([1.5])})
        {'rule': {'function': 'builtins.max', 'args': [3], 'keywords': {}}, 'bounds': [1.5]}
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"type": type(obj).__qualname__,
                **{f.name: describe_settings(getattr(obj, f.name))
                   for f in dataclasses.fields(obj)}}
    if isinstance(obj, dict):
        return {str(k): describe_settings(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [describe_settings(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return describe_settings(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, functools.partial):
        return {"function": _qualified(obj.func), "args": describe_settings(list(obj.args)),
                "keywords": describe_settings(dict(obj.keywords))}
    if callable(obj) and hasattr(obj, "__qualname__"):
        return _qualified(obj)
    state = getattr(obj, "__dict__", None)
    if state is None:
        return type(obj).__qualname__
    return {"type": type(obj).__qualname__,
            **{k: describe_settings(v) for k, v in state.items() if not k.startswith("_")}}


def _qualified(fn) -> str:
    return f"{getattr(fn, '__module__', None) or ''}.{fn.__qualname__}".lstrip(".")


def _differences(recorded, given, path: str = "") -> str:
    """The first few settings that differ, as ``name: A there, B here``."""
    found: list[str] = []

    def walk(a, b, where):
        if len(found) >= 3:
            return
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                walk(a.get(k), b.get(k), f"{where}.{k}" if where else k)
        elif a != b:
            found.append(f"{where or 'settings'}: {json.dumps(a)} there, {json.dumps(b)} here")

    walk(recorded, given, path)
    return "; ".join(found) or "they differ"
