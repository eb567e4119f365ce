"""The method itself behind the reuse interface: a per-step belief and the argmax policy.

The belief is the :class:`~torchrl_bpr.BeliefTransform` on the target env (updated after every
step from the scalable observation model) and the action comes from
:class:`~torchrl_bpr.BPRActorSelector`; the episode hooks have nothing to do. The one change to
the transform is built with ``carry_over=True``: the paper's Algorithm 1 sets the uniform belief
once per target task, before its K episodes, and keeps updating it across episode boundaries.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_bpr import PolicyLibrary, TransitionSignal, make_policy
    >>> cfg = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2,
    ...        "low": [-1.0, -1.0], "high": [1.0, 1.0], "num_cells": [4]}
    >>> def data(g):
    ...     s, a = torch.randn(20, 2), torch.rand(20, 2) * 2 - 1
    ...     r = -(s + a - torch.tensor(g)).norm(dim=-1, keepdim=True)
    ...     return TensorDict(observation=s, action=a, next=TensorDict(reward=r, batch_size=[20]),
    ...                       batch_size=[20])
    >>> lib = PolicyLibrary(TransitionSignal(2, 2, targets=("reward",)))
    >>> for g in ((3.0, 0.0), (-3.0, 0.0)):
    ...     _ = lib.expand(str(g), {"goal": g}, make_policy(cfg), cfg, data(g))
    >>> ours = BeliefSelector(lib)
    >>> t = ours.make_transform()
    >>> type(t).__name__, t.carry_over, ours.in_keys[0]
    ('BeliefTransform', True, 'belief')
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import NestedKey, TensorDictBase

from ..belief import BeliefTransform
from ..likelihoods.base import TransitionLikelihood
from ..selector import BPRActorSelector
from .base import ReuseSelector

__all__ = ["BeliefSelector"]


class BeliefSelector(ReuseSelector):
    """"ours": the scalable-observation-model BPR as a :class:`ReuseSelector`.

    Args:
        policies: a :class:`~torchrl_bpr.PolicyLibrary` (its likelihood is used unless
            ``likelihood`` is given) or a sequence of policy modules.
        likelihood: the observation model over the source tasks (default: the library's).

    Keyword Args:
        selection: ``"argmax"`` (the paper) or ``"sample"``, as :class:`~torchrl_bpr.BPRActorSelector`;
            ``"sample"`` draws under any exploration type (the method's rule).
        carry_belief: keep the belief across the episodes of a target (Algorithm 1; default).
        belief_key: the belief's key.
        **belief_kwargs: more :class:`~torchrl_bpr.BeliefTransform` arguments (``update_every``...).
    """

    name = "ours"

    def __init__(
        self,
        policies,
        likelihood: TransitionLikelihood | None = None,
        *,
        selection: Literal["argmax", "sample"] = "argmax",
        carry_belief: bool = True,
        belief_key: NestedKey = "belief",
        **belief_kwargs,
    ):
        super().__init__(policies)
        if likelihood is None:
            if not hasattr(policies, "likelihood"):
                raise ValueError("BeliefSelector needs a likelihood, or a PolicyLibrary to take it from")
            likelihood = policies.likelihood()
        if likelihood.num_tasks != self.num_policies:
            raise ValueError(
                f"the likelihood has {likelihood.num_tasks} source tasks but there are "
                f"{self.num_policies} policies"
            )
        self.likelihood = likelihood
        self.carry_belief = bool(carry_belief)
        self.belief_key = belief_key
        self.belief_kwargs = dict(belief_kwargs)
        self.actor = BPRActorSelector(
            list(self.policies), selection=selection, belief_key=belief_key,
            policy_index_key=self.policy_index_key, action_key=self.action_key,
        )
        self.in_keys = list(self.actor.in_keys)

    def make_transform(self) -> BeliefTransform:
        return BeliefTransform(
            self.likelihood, carry_over=self.carry_belief, belief_key=self.belief_key,
            **self.belief_kwargs,
        )

    def reset(self, batch_size, *, seed: int | None = None) -> None:
        super().reset(batch_size, seed=seed)
        self.actor.generator = self.generator  # for selection="sample"

    def current_index(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.actor.select_index(tensordict.get(self.belief_key),
                                       sample=self.actor.selection == "sample")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The method's rule, whatever the exploration type: the harness's loops run the source
        # policies under DETERMINISTIC, and selection="sample" is the method that draws.
        return self.actor.act(tensordict, self.current_index(tensordict))
