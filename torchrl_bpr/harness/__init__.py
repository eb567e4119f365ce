"""The former name of :mod:`torchrl_bpr.experiments`, kept so that old imports work: every name
it exported is here, from where it lives now."""

from __future__ import annotations

from ..experiments import *  # noqa: F403 - the same names, by design
from ..experiments import __all__  # noqa: F401
