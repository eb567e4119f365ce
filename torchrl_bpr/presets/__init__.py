"""Task families as data: :class:`TaskFamily` (and :class:`SourceTraining`), the registry and
the resolver behind every recipe's ``--domain``.

One module per built-in family (:mod:`~torchrl_bpr.presets.nav2d`, ``cartpole``,
``lunarlander``, ``ant``, ``humanoid``), each defining ``FAMILY``; they are registered on
import. A family of your own is a module like them: pass ``--domain my_module:FAMILY`` to any
recipe, or :func:`register_domain` it (``docs/task_families.md``).

Examples:
    >>> from torchrl_bpr.presets import get_family
    >>> nav = get_family("nav2d")
    >>> nav.env_id, nav.param_names, len(nav.sources), nav.signal
    ('torchrl_bpr/Nav2d-v0', ('goal',), 4, ('reward',))
    >>> nav.training.algo, nav.training.frames, nav.eps_u
    ('td3', 8000, 50.0)
"""

from __future__ import annotations

from . import ant, cartpole, humanoid, lunarlander, nav2d
from .family import SIGNAL_TARGETS, ModelSetting, SourceTraining, TaskFamily
from .registry import (
    domain_help,
    get_family,
    recorded_family,
    register_domain,
    registered_names,
    same_family,
)
from .rules import MeanReturnAtLeast, SuccessRateAtLeast, TerminatedRateAtLeast

for _module in (nav2d, cartpole, lunarlander, ant, humanoid):
    register_domain(_module.FAMILY)
#: The names of the built-in families (the paper's five), in the paper's order.
BUILTIN_NAMES: tuple[str, ...] = tuple(m.FAMILY.name
                                       for m in (nav2d, cartpole, lunarlander, ant, humanoid))

__all__ = [
    "BUILTIN_NAMES",
    "MeanReturnAtLeast",
    "SuccessRateAtLeast",
    "SIGNAL_TARGETS",
    "ModelSetting",
    "SourceTraining",
    "TaskFamily",
    "TerminatedRateAtLeast",
    "domain_help",
    "get_family",
    "register_domain",
    "registered_names",
    "recorded_family",
    "same_family",
]
