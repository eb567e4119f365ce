"""The belief's settings: the prior and the rule each step's evidence goes through.

:class:`BeliefConfig` is what :class:`~torchrl_bpr.BeliefTransform` filters with (its ``config=``,
or the same fields as keywords), what :class:`~torchrl_bpr.baselines.BeliefSelector` builds its
transform from, and what a reuse run records in ``results.json`` (``config["belief"]``). The
defaults are the paper's filter with the evidence cap of
:data:`~torchrl_bpr.bayes.DEFAULT_EVIDENCE_CAP`.

Examples:
    >>> BeliefConfig().to_dict()  # doctest: +NORMALIZE_WHITESPACE
    {'prior': None, 'update_every': 1, 'temperature': 1.0, 'evidence_cap': 100.0,
     'floor': 0.0, 'on_nonfinite': 'raise'}
    >>> BeliefConfig(evidence_cap=None, floor=1e-6) == BeliefConfig.from_dict(
    ...     {"evidence_cap": None, "floor": 1e-6})
    True
    >>> BeliefConfig(floor=1.0)
    Traceback (most recent call last):
    ...
    ValueError: floor must be in [0, 1), got 1.0
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from numbers import Real
from typing import Any, Literal, Sequence

import torch

from .._config import Config
from ..bayes import DEFAULT_EVIDENCE_CAP

__all__ = ["BeliefConfig", "belief_config"]


@dataclass(frozen=True)
class BeliefConfig(Config):
    """The settings of the belief filter (see :class:`~torchrl_bpr.BeliefTransform`).

    Attributes:
        prior: the ``n`` prior probabilities over the source tasks, any non-negative finite
            numbers with a positive sum (normalised by the transform; a tensor or list is kept
            as a tuple of floats); ``None``: uniform, as the paper.
        update_every: N0, the number of steps whose likelihoods are multiplied before the
            belief is updated (paper: 1). A partial block is applied when the episode ends.
        temperature: likelihood tempering, ``belief * P^temperature`` (1 = Bayes, as the paper).
        evidence_cap: the most nats one step can move two tasks apart: each step's
            log-likelihoods are clipped from below at their maximum minus ``evidence_cap``, so
            no single transition (an outlier reading, a ``-inf`` likelihood) can rule a task
            out for good. Default :data:`~torchrl_bpr.bayes.DEFAULT_EVIDENCE_CAP` (100);
            ``None`` is the paper's exact product rule.
        floor: after each update, mix ``floor`` of the prior into the belief: the forward filter
            of a hidden-Markov model in which the task is redrawn from the prior with
            probability ``floor`` a step, so no task falls below ``floor * prior`` (0 = off, as
            the paper). It also bounds how far the true task can lead, so one strong misleading
            step can take the lead from it: with models whose steps carry 10^4 nats it costs
            ours 15 return points on 2-D Navigation (docs/robustness.md).
        on_nonfinite: ``"raise"`` (default) raises on NaN or inf in the transition; ``"skip"``
            warns and leaves the belief of that env unchanged for the step.

    Raises:
        ValueError: a setting out of its range, named with the value given.
    """

    prior: tuple[float, ...] | None = None
    update_every: int = 1
    temperature: float = 1.0
    evidence_cap: float | None = DEFAULT_EVIDENCE_CAP
    floor: float = 0.0
    on_nonfinite: Literal["raise", "skip"] = "raise"

    def __post_init__(self):
        update_every, cap = self.update_every, self.evidence_cap
        if int(update_every) != update_every or update_every < 1:
            raise ValueError(f"update_every must be a positive integer, got {update_every}")
        if cap is not None and not cap > 0:
            raise ValueError(f"evidence_cap must be positive or None, got {cap}")
        if not 0.0 <= self.floor < 1.0:
            raise ValueError(f"floor must be in [0, 1), got {self.floor}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        if self.on_nonfinite not in ("raise", "skip"):
            raise ValueError(
                f"on_nonfinite must be 'raise' or 'skip', got {self.on_nonfinite!r}")
        # The types the filter computes with, so that the record is what ran.
        set_field = object.__setattr__
        set_field(self, "update_every", int(update_every))
        set_field(self, "temperature", float(self.temperature))
        set_field(self, "floor", float(self.floor))
        set_field(self, "evidence_cap", None if cap is None else float(cap))
        set_field(self, "prior", _prior_values(self.prior))


def belief_config(config: BeliefConfig | None, settings: Mapping[str, Any], *,
                  owner: str) -> BeliefConfig:
    """``config``, or the :class:`BeliefConfig` of keyword ``settings`` (its fields) given to
    ``owner``; both at once, or a keyword that is no field, are refused."""
    unknown = sorted(set(settings) - set(BeliefConfig.field_names()))
    if unknown:
        raise TypeError(f"{owner} got unknown keyword arguments {unknown}; the belief's "
                        f"settings are {list(BeliefConfig.field_names())}")
    return BeliefConfig.resolve(config, settings)


def _prior_values(prior: Sequence[float] | torch.Tensor | None) -> tuple[float, ...] | None:
    """The prior as a tuple of floats (exact: a float tensor's entries are doubles as they
    are), checked to be non-negative finite numbers with a positive sum."""
    if prior is None:
        return None
    if isinstance(prior, torch.Tensor):
        if prior.ndim != 1:
            raise ValueError(f"prior must be a 1-D tensor of probabilities, got shape "
                             f"{tuple(prior.shape)}")
        prior = prior.detach().cpu().tolist()
    if isinstance(prior, (str, bytes, Mapping)) or not isinstance(prior, Iterable) or not all(
            isinstance(v, Real) for v in prior):
        raise ValueError(f"prior must be a sequence of numbers, got {prior!r}")
    values = tuple(float(v) for v in prior)
    if not values or not all(math.isfinite(v) and v >= 0 for v in values) or sum(values) <= 0:
        raise ValueError(
            f"prior must be non-negative finite numbers with a positive sum, got {values}")
    return values
