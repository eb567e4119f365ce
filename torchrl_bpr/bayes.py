"""Bayes' rule on a belief over source tasks: one step of the filter, with the evidence cap.

The one update every belief of the package goes through: :class:`~torchrl_bpr.BeliefTransform`
after each env step, the observation-model selection's identification windows
(:mod:`torchrl_bpr.likelihoods.selection`) and the episode loop's fast path. It depends on torch
alone, so that the likelihoods and the belief can both use it.
"""

from __future__ import annotations

import torch

__all__ = ["DEFAULT_EVIDENCE_CAP", "bayes_update"]

#: Default ``evidence_cap``: the most nats by which one step can move any two tasks apart. Each
#: step's log-likelihoods are clipped from below at ``max_j log P_j - evidence_cap``, so no
#: single reading (a sensor glitch of 1e30, a ``-inf`` likelihood) can rule a task out: at most
#: ``evidence_cap`` nats of ordinary evidence bring it back. 100 nats keeps one step far from
#: float64's underflow (745 nats); with it every reuse number of the domains rerun equals the
#: paper's rule (docs/results.md, "protection against one bad reading"). ``None`` is the
#: paper's exact rule.
DEFAULT_EVIDENCE_CAP = 100.0


def bayes_update(
    belief: torch.Tensor,
    log_likelihood: torch.Tensor,
    *,
    prior: torch.Tensor | None = None,
    evidence_cap: float | None = DEFAULT_EVIDENCE_CAP,
    floor: float = 0.0,
    temperature: float = 1.0,
) -> torch.Tensor:
    """One step of the belief filter: the evidence cap, Bayes' rule in log space, the floor.

    ``log P_j`` is clipped from below at ``max_j' log P_j' - evidence_cap`` (``None``: no cap),
    then ``posterior ∝ belief * P^temperature``, then ``(1 - floor) * posterior + floor * prior``
    (``prior`` defaults to uniform). A row in which every task with positive belief has zero
    likelihood carries no evidence and keeps its belief (before the floor). This is what
    :class:`~torchrl_bpr.BeliefTransform` applies after each step; ``evidence_cap=None,
    floor=0`` is the paper's rule.

    Examples:
        >>> import torch
        >>> b = torch.tensor([0.5, 0.5], dtype=torch.float64)
        >>> glitch = torch.tensor([0.0, -1e30], dtype=torch.float64)
        >>> bayes_update(b, glitch, evidence_cap=None)
        tensor([1., 0.], dtype=torch.float64)
        >>> bayes_update(b, glitch, evidence_cap=100.0)[1].log().item()  # 100 nats, not 1e30
        -100.0
    """
    if evidence_cap is not None:
        # Relative to the best task, so that huge magnitudes (a glitch's -1e60) keep the
        # order the cap allows. A row whose every likelihood is -inf carries no evidence: its
        # capped row is 0 (the belief is kept). Every other capped entry is finite or NaN (a NaN
        # or +inf likelihood, which gives a NaN posterior), so no row of logits is all -inf
        # unless the belief's is, and the no-evidence case of the rule without cap (below)
        # cannot arise: fewer ops on the path every env step takes.
        top = log_likelihood.amax(-1, keepdim=True)
        capped = (log_likelihood - top).clamp_(min=-evidence_cap)
        capped.masked_fill_(top == float("-inf"), 0.0)
        logits = belief.log() + (capped if temperature == 1 else temperature * capped)
        posterior = torch.softmax(logits, dim=-1)
    else:
        log_belief = belief.log()
        logits = log_belief + (log_likelihood if temperature == 1
                               else temperature * log_likelihood)
        impossible = logits.amax(-1, keepdim=True) == float("-inf")
        posterior = torch.softmax(torch.where(impossible, log_belief, logits), dim=-1)
    if floor > 0:
        if prior is None:
            prior = torch.full_like(posterior, 1.0 / posterior.shape[-1])
        posterior = (1 - floor) * posterior + floor * prior
    return posterior
