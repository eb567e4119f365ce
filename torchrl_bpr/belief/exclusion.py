"""The rule-out warning: tasks the belief holds at probability 0 that explain the transitions
better than every task left, step after step (a prior with zeros, or evidence that drove a task
to 0, may have ruled out the true task)."""

from __future__ import annotations

import torch

__all__ = ["EXCLUSION_MARGIN", "EXCLUSION_PATIENCE", "advance_streak", "exclusion_message"]

#: The rule-out warning is raised when, for this many steps in a row, a task with probability 0 ...
EXCLUSION_PATIENCE = 20
#: ... explains the transition better than every task with positive probability by this many nats.
EXCLUSION_MARGIN = 2.3  # a likelihood ratio of 10 a step


def advance_streak(streak: torch.Tensor, belief: torch.Tensor, log_lik: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-env streak of steps in which ruled-out tasks fit better, after this step
    (``[*B]``; a streak of another shape starts again), and whether one reaches
    :data:`EXCLUSION_PATIENCE` (a 0-d bool tensor, no host sync)."""
    out = belief <= 0
    neg_inf = torch.full_like(log_lik, float("-inf"))
    best_out = torch.where(out, log_lik, neg_inf).amax(-1)
    best_in = torch.where(out, neg_inf, log_lik).amax(-1)
    losing = (best_out > best_in + EXCLUSION_MARGIN).reshape(-1)
    streak = streak.reshape(-1)
    if streak.shape != losing.shape:
        streak = torch.zeros_like(losing, dtype=torch.int64)
    streak = torch.where(losing, streak + 1, torch.zeros_like(streak))
    return streak.reshape(belief.shape[:-1]), (streak >= EXCLUSION_PATIENCE).any()


def exclusion_message() -> str:
    """The rule-out warning's text."""
    return (f"BeliefTransform: for {EXCLUSION_PATIENCE} steps in a row, source tasks with "
            f"probability 0 explained the transitions better than every task left in the belief "
            f"(by more than {EXCLUSION_MARGIN} nats a step): the prior, or evidence that drove "
            "them to 0, may have ruled out the true task; give every task prior mass, or use "
            "floor > 0 so that no task's probability reaches 0")
