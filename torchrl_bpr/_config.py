"""What the package's config dataclasses share: JSON-friendly ``to_dict`` and a strict ``from_dict``.

Every config (the likelihoods' :class:`~torchrl_bpr.likelihoods.GPConfig` and
:class:`~torchrl_bpr.likelihoods.MLPConfig`, the continual agent's
:class:`~torchrl_bpr.continual.ContinualConfig`, the trainers' configs) is a frozen dataclass that
derives from :class:`Config`: its fields are written once, with their defaults, and
``from_dict(to_dict())`` gives it back.

Examples:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Toy(Config):
    ...     width: int = 3
    ...     cells: tuple[int, ...] = (8, 8)
    >>> Toy().to_dict()
    {'width': 3, 'cells': [8, 8]}
    >>> Toy.from_dict({"width": 4})
    Toy(width=4, cells=(8, 8))
    >>> Toy.from_dict({"widht": 4})
    Traceback (most recent call last):
    ...
    ValueError: unknown Toy keys ['widht']; the allowed keys are ['cells', 'width']
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

C = TypeVar("C", bound="Config")


class Config:
    """Base of the frozen config dataclasses (a mixin without fields of its own)."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy of the fields (tuples become lists)."""
        return {name: _plain(getattr(self, name)) for name in self.field_names()}

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        """The config of ``data``; fields it lacks take their defaults (older records hold only
        the settings that were given), a key that is no field is refused with a
        ``ValueError`` naming it."""
        if not isinstance(data, Mapping):
            raise TypeError(f"{cls.__name__}.from_dict needs a mapping, got {type(data).__name__}")
        unknown = sorted(set(data) - set(cls.field_names()))
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {unknown}; the allowed keys are "
                             f"{sorted(cls.field_names())}")
        return cls(**data)

    @classmethod
    def resolve(cls: type[C], config: C | None, settings: Mapping[str, Any]) -> C:
        """``config`` if given, else the config built from keyword ``settings``; both at once
        are refused, so that no setting is silently overridden."""
        if config is None:
            return cls(**settings)
        if not isinstance(config, cls):
            raise TypeError(f"config must be a {cls.__name__}, got {type(config).__name__} "
                            f"(a dict converts with {cls.__name__}.from_dict)")
        if settings:
            raise TypeError(f"pass {sorted(settings)} inside config=, or pass keywords without "
                            "config=, not both")
        return config


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value
