"""The registry of task families, and the one resolver every recipe's ``--domain`` goes through.

A domain is named by a registered name (the five built-ins are registered when
:mod:`torchrl_bpr.presets` is imported; :func:`register_domain` adds more) or by
``"module:ATTR"``, a :class:`~torchrl_bpr.presets.TaskFamily` object ``ATTR`` in a module
importable from the current working directory: a family in a user's own file needs no
registration. Resolving ``"module:ATTR"`` imports and runs that module, as a plugin would, so
it is done only for a spec the user wrote (a recipe's ``--domain``, a call):
a domain read from a file (a library's ``manifest.json``, a ``results.json``) is data and
never names code to import. :func:`same_family` compares such a recorded domain with the
user's as a string, or through the registry (:func:`recorded_family`).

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
    >>> recorded_family("cartpole").name, recorded_family("some_module:FAMILY")
    ('cartpole', None)
    >>> same_family("cartpole", "torchrl_bpr.presets.cartpole:FAMILY")
    True
"""

from __future__ import annotations

import importlib
import os
import sys

from .family import TaskFamily

__all__ = ["domain_help", "get_family", "recorded_family", "register_domain", "registered_names",
           "same_family"]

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
    (for that import) and returns its attribute ``ATTR`` (dotted names allowed): the module's
    code runs, so pass only a spec the user gave, never one read from a file
    (:func:`recorded_family`).

    Raises:
        ValueError: an unknown name (the message lists the registered ones), a module that
            does not import (missing, or its code raises, has a syntax error or calls
            ``sys.exit``), a missing attribute, or an attribute that is not a TaskFamily.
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


def recorded_family(spec: object) -> TaskFamily | None:
    """The registered family named ``spec``, else ``None``; nothing is imported.

    This is how a domain read from a file (a library's manifest, a ``results.json``) is looked
    up: a file someone sent must not make the package import a module it names.
    """
    return _FAMILIES.get(spec) if isinstance(spec, str) else None


def same_family(recorded: str | TaskFamily | None, given: str | TaskFamily | None) -> bool:
    """Whether the domain ``recorded`` in a file (a library's ``manifest.json``) names the
    family the user ``given`` (a recipe's ``--domain``, resolved by :func:`get_family`).

    ``recorded`` is never imported: it matches when it is the same string as ``given``, or a
    registered name (:func:`recorded_family`) of the family ``given`` resolves to. A library
    trained with ``--domain my_module:FAMILY`` is thus opened with that same ``--domain``.
    """
    if recorded is None or given is None:
        return False
    if isinstance(recorded, TaskFamily):
        recorded_fam = recorded
    elif recorded == given:
        return True
    else:
        recorded_fam = recorded_family(recorded)
    if recorded_fam is None:
        return False
    try:
        return recorded_fam == get_family(given)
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
    except (Exception, SystemExit) as err:
        # The module's own code failed (a SyntaxError, an exception, a sys.exit): a usage
        # error naming it, not a traceback from inside the import or a silent exit.
        where = (f" ({err.filename}, line {err.lineno})"
                 if isinstance(err, SyntaxError) and err.filename else "")
        raise ValueError(f"domain {spec!r}: importing the module {module_name!r} failed"
                         f"{where}: {type(err).__name__}: {err}") from err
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
