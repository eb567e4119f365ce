"""The oracle: the best source policy of each target task, chosen in hindsight (the ceiling).

The harness evaluates every source policy on every target task
(:func:`torchrl_bpr.experiments.evaluate_policies`) and :func:`oracle_choice` keeps the one with
the highest mean return; :class:`OracleSelector` then plays it in every episode. No reuse
method can beat it in expectation, since each of them plays one of these policies.

Examples:
    >>> import torch
    >>> oracle_choice(torch.tensor([[-50.0, -900.0], [-800.0, -40.0]]))   # [target, policy]
    tensor([0, 1])
"""

from __future__ import annotations

import torch

from ..reuse_selector import FixedSelector

__all__ = ["OracleSelector", "oracle_choice"]


def oracle_choice(mean_returns: torch.Tensor) -> torch.Tensor:
    """``[n_targets]`` index of the best policy per target from ``[n_targets, n_policies]`` means.

    Exact ties go to the lowest index, so the choice is deterministic.
    """
    mean_returns = torch.as_tensor(mean_returns)
    if mean_returns.ndim != 2:
        raise ValueError(f"expected [n_targets, n_policies] returns, got {tuple(mean_returns.shape)}")
    return mean_returns.argmax(-1)


class OracleSelector(FixedSelector):
    """Plays the hindsight-best policy of each env's target task: a :class:`FixedSelector`.

    Args:
        policies: the source policies.

    Keyword Args:
        index: ``[*B]`` the oracle's policy per env (see :func:`oracle_choice`).
    """

    name = "oracle"
