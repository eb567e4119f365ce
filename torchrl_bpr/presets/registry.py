"""The registry of task families, and the one resolver every recipe's ``--domain`` goes through.

A domain is named by a registered name (the five built-ins are registered when
:mod:`torchrl_bpr.presets` is imported; :func:`register_domain` adds more) or by
``"module:ATTR"``, a :class:`~torchrl_bpr.presets.TaskFamily` object ``ATTR`` in a module
importable from the current working directory: a family in a user's own file needs no
registration, and a library trained on it records that string so a later recipe call finds
the family again.

Examples:
    >>> from torchrl_bpr.presets import get_family, registered_names
    >>> registered_names()
    ['nav2d', 'cartpole', 'lunarlander', 'ant', 'humanoid']
    >>> get_family("torchrl_bpr.presets.cartpole:FAMILY") is get_family("cartpole")
    True
    >>> get_family("pendulum")
    Traceback (most recent call last):
        ...
    ValueError: Unknown domain 'pendulum'; valid domains are 'nav2d', 'cartpole', ...
"""

from __future__ import annotations

import importlib
import os
import sys

from .family import TaskFamily

__all__ = ["domain_help", "get_family", "register_domain", "registered_names", "same_family"]

_FAMILIES: dict[str, TaskFamily] = {}


def register_domain(family: TaskFamily) -> TaskFamily:
    """Registers ``family`` under ``family.name``; returns it.

    Registering the same family again is a no-op; another family under a registered name is
    refused (the recipes and libraries name a family by it).

    Raises:
        TypeError: ``family`` is not a :class:`TaskFamily`.
        ValueError: a different family is registered under that name.
    """
    if not isinstance(family, TaskFamily):
        raise TypeError(f"register_domain takes a TaskFamily, got {type(family).__name__} "
                        f"({family!r:.80})")
    existing = _FAMILIES.get(family.name)
    if existing is not None and existing != family:
        raise ValueError(f"a different task family is registered as {family.name!r}; give "
                         "yours another name")
    _FAMILIES[family.name] = family
    return family


def registered_names() -> list[str]:
    """The registered family names, in registration order (the built-ins first)."""
    return list(_FAMILIES)


def get_family(spec: str | TaskFamily) -> TaskFamily:
    """The :class:`TaskFamily` of ``spec``: a registered name, ``"module:ATTR"``, or a family.

    ``"module:ATTR"`` imports ``module`` with the current working directory on ``sys.path``
    (for that import) and returns its attribute ``ATTR`` (dotted names allowed).

    Raises:
        ValueError: an unknown name (the message lists the registered ones), a module that
            does not import, a missing attribute, or an attribute that is not a TaskFamily.
    """
    if isinstance(spec, TaskFamily):
        return spec
    if not isinstance(spec, str):
        raise ValueError(f"a domain is a registered name or 'module:ATTR', got {spec!r}")
    if ":" in spec:
        return _from_module(spec)
    try:
        return _FAMILIES[spec]
    except KeyError:
        valid = ", ".join(repr(k) for k in _FAMILIES)
        raise ValueError(f"Unknown domain {spec!r}; valid domains are {valid}, or "
                         "'module:ATTR' naming a TaskFamily in your own module") from None


def same_family(a: str | TaskFamily | None, b: str | TaskFamily | None) -> bool:
    """Whether two domain specs name the same family (a library's recorded domain against a
    recipe's ``--domain``): equal strings, or specs that resolve to equal families."""
    if a == b:
        return True
    if a is None or b is None:
        return False
    try:
        return get_family(a) == get_family(b)
    except ValueError:
        return False


def domain_help() -> str:
    """The recipes' ``--domain`` help: the registered names and the module:ATTR form."""
    return (f"a registered task family ({', '.join(_FAMILIES)}) or MODULE:ATTR, a TaskFamily "
            "in a module importable from the current directory (docs/task_families.md)")


def _from_module(spec: str) -> TaskFamily:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"domain {spec!r}: write 'module:ATTR', e.g. 'my_families:PENDULUM'")
    cwd = os.getcwd()
    added = cwd not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"domain {spec!r}: cannot import the module {module_name!r} from "
                         f"{cwd}: {err}") from err
    finally:
        if added:
            sys.path.remove(cwd)
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"domain {spec!r}: the module {module_name!r} "
                             f"({getattr(module, '__file__', '?')}) has no attribute "
                             f"{attr!r}") from None
    if not isinstance(obj, TaskFamily):
        raise ValueError(f"domain {spec!r}: {module_name}.{attr} is a {type(obj).__name__}, "
                         "not a TaskFamily")
    return obj
