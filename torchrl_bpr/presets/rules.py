"""Picklable "solved" rules for :attr:`TaskFamily.solved <torchrl_bpr.presets.TaskFamily>`.

A rule reads the evaluation dict of :func:`~torchrl_bpr.trainers.evaluate_policy`
(``mean_return``, ``terminated_rate``, ...). These are plain frozen dataclasses rather than
lambdas so that a family, and the learners built from it, can be sent to worker processes
(:mod:`torchrl_bpr.executor`), and so that two families with the same rule compare
equal.

Examples:
    >>> from torchrl_bpr.presets.rules import MeanReturnAtLeast
    >>> rule = MeanReturnAtLeast(95.0)
    >>> rule({"mean_return": 97.0}), rule({"mean_return": 90.0})
    (True, False)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MeanReturnAtLeast", "SuccessRateAtLeast", "TerminatedRateAtLeast"]


@dataclass(frozen=True)
class MeanReturnAtLeast:
    """Solved when the evaluation's mean return is at least ``value``."""

    value: float

    def __call__(self, evaluation: dict) -> bool:
        return bool(evaluation["mean_return"] >= self.value)


@dataclass(frozen=True)
class TerminatedRateAtLeast:
    """Solved when at least a share ``rate`` of the evaluation episodes terminated (reached
    the goal, as opposed to running out of time)."""

    rate: float

    def __call__(self, evaluation: dict) -> bool:
        return bool(evaluation["terminated_rate"] >= self.rate)


@dataclass(frozen=True)
class SuccessRateAtLeast:
    """Solved when at least a share ``rate`` of the evaluation episodes reached the goal (the
    family's ``success_key`` set on the last step; an episode that ends in a fall does not
    count, unlike :class:`TerminatedRateAtLeast`)."""

    rate: float

    def __call__(self, evaluation: dict) -> bool:
        if "success_rate" not in evaluation:
            raise KeyError("SuccessRateAtLeast reads the evaluation's 'success_rate', which "
                           "only a family with a success_key records")
        return bool(evaluation["success_rate"] >= self.rate)
