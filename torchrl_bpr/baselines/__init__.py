"""The paper's baselines (appendix), and the method itself, behind one reuse interface.

- :class:`BPRSelector`: BPR with a Gaussian episodic-return observation model.
- :class:`PRDRLSelector`: probabilistic policy reuse, a softmax over reuse gains (Algorithm 2).
- :class:`OPSDRLSelector`: UCB1 over reuse gains (Algorithm 3).
- :class:`OracleSelector`: the best source policy per target, in hindsight.
- :class:`BeliefSelector`: "ours", the per-step belief of :class:`~torchrl_bpr.BeliefTransform`.

Each is a :class:`ReuseSelector`: a torchrl policy writing ``"policy_index"`` and ``"action"``,
with ``reset`` / ``begin_episode`` / ``end_episode`` hooks that :mod:`torchrl_bpr.experiments` calls
between episodes, and an optional env transform (:meth:`ReuseSelector.make_transform`).
"""

from __future__ import annotations

from ..reuse_selector import (
    BeliefSelector,
    EpisodicSelector,
    FixedSelector,
    ReuseSelector,
    act_with,
    argmax_with_ties,
)
from .bpr import BPRSelector, auto_eps_u, default_eps_u, performance_model
from .ops_drl import OPSDRLSelector
from .oracle import OracleSelector, oracle_choice
from .pr_drl import PRDRLSelector, running_mean_update, stable_softmax

__all__ = [
    "BPRSelector",
    "BeliefSelector",
    "EpisodicSelector",
    "FixedSelector",
    "OPSDRLSelector",
    "OracleSelector",
    "PRDRLSelector",
    "ReuseSelector",
    "act_with",
    "argmax_with_ties",
    "auto_eps_u",
    "default_eps_u",
    "oracle_choice",
    "performance_model",
    "running_mean_update",
    "stable_softmax",
]
