"""The one switch of the episode loop's fast paths (:mod:`torchrl_bpr.rollout.fast`).

On (the default), :func:`~torchrl_bpr.rollout.play_episodes` runs a fast path wherever it
applies: the compacted loop for ``compact=None``, its raw-tensor step for ``fast=None``. Off,
those defaults resolve to ``False``: the reference path, the torchrl ``Collector`` over every
env, with the same numbers bit for bit. An explicit ``compact`` or ``fast`` is obeyed either
way (``fast=True`` runs in the compacted loop). The loop reads the switch when it is called.

Examples:
    >>> from torchrl_bpr.rollout import fast_paths, fast_paths_enabled
    >>> fast_paths_enabled()
    True
    >>> with fast_paths(False):
    ...     fast_paths_enabled()
    False
    >>> fast_paths_enabled()
    True
"""

from __future__ import annotations

__all__ = ["fast_paths", "fast_paths_enabled"]

_enabled = True


class _Restore:
    """Sets the switch back to ``previous`` at the end of a ``with`` block."""

    def __init__(self, previous: bool):
        self.previous = previous

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        global _enabled
        _enabled = self.previous


def fast_paths(enabled: bool) -> _Restore:
    """Turns the episode loop's fast paths on or off, for the process.

    As a context manager (``with fast_paths(False): ...``), the switch is set back to what it
    was at the end of the block; called alone, it stays set.
    """
    global _enabled
    previous, _enabled = _enabled, bool(enabled)
    return _Restore(previous)


def fast_paths_enabled() -> bool:
    """Whether the episode loop's defaults (``compact=None``, ``fast=None``) run its fast
    paths."""
    return _enabled


def _resolve(compact: bool | None, fast: bool | None) -> tuple[bool | None, bool | None]:
    """What :func:`~torchrl_bpr.rollout.play_episodes`'s ``compact`` and ``fast`` mean under
    the switch: as given while it is on (``None``: the fast path where it applies); while it is
    off, a ``None`` is ``False`` (the reference path), except ``compact`` beside an explicit
    ``fast=True``, which asks for the compacted loop the raw step runs in."""
    if _enabled:
        return compact, fast
    return (False if compact is None and fast is not True else compact,
            False if fast is None else fast)
