"""The nested-key arithmetic of the belief's keys (torchrl's keys are strings or tuples)."""

from __future__ import annotations

from tensordict import NestedKey


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _last(key: NestedKey) -> str:
    return _as_tuple(key)[-1]


def _suffix(key: NestedKey, suffix: str) -> NestedKey:
    if isinstance(key, tuple):
        return (*key[:-1], key[-1] + suffix)
    return key + suffix


def _strip_next(key: NestedKey) -> NestedKey:
    """``("next", k)`` -> ``k``: inside ``_step`` the next tensordict is flat."""
    if isinstance(key, tuple) and key[0] == "next":
        return key[1:] if len(key) > 2 else key[1]
    raise ValueError(f"expected a ('next', ...) key for the next-step entry, got {key!r}")
