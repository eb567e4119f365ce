"""The interface every policy-reuse method shares, so that one episode loop runs them all.

A reuse method is a TensorDict module (a torchrl policy) that writes ``"policy_index"`` and
``"action"`` for every env of a batch, plus four hooks the harness calls between episodes:

- :meth:`ReuseSelector.make_transform`: an env transform the method needs (the method's
  :class:`~torchrl_bpr.BeliefTransform`; ``None`` for the baselines, which see only returns);
- :meth:`ReuseSelector.reset`: fresh state for a new target task (belief or gains);
- :meth:`ReuseSelector.begin_episode`: pick the source policy of the next episode;
- :meth:`ReuseSelector.end_episode`: learn from the return of the episode that ended.

The per-episode state (the current policy index, gains, belief) lives in the module, one row
per env of the batch; ``forward`` only reads it, so calling the module (torchrl's collectors
probe their policy) never changes a choice. The harness's episode loop drops the envs that have
played their K episodes from the batch it steps: :meth:`ReuseSelector.select_rows` tells the
module which of its envs the next tensordicts hold, and its state stays full-size (the hooks'
masks are over all envs).

:class:`BeliefSelector` is the method itself behind this interface. Its transform is built with ``carry_over=True``: the paper's Algorithm 1 sets the uniform belief
once per target task, before its K episodes, and keeps updating it across episode boundaries.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_bpr.baselines import FixedSelector
    >>> const = lambda v: TensorDictModule(lambda o: torch.full_like(o, v), ["observation"], ["action"])
    >>> sel = FixedSelector([const(-1.0), const(1.0)], index=torch.tensor([1, 0]))
    >>> sel.reset(torch.Size([2])); sel.begin_episode(torch.ones(2, dtype=torch.bool))
    >>> sel(TensorDict(observation=torch.zeros(2, 1), batch_size=[2]))["action"].squeeze(-1)
    tensor([ 1., -1.])
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.transforms import Transform

from .belief import BeliefConfig, BeliefTransform
from .likelihoods.base import TransitionLikelihood
from .selector import BPRActorSelector, _PolicyActions, act_with

__all__ = [
    "BeliefSelector",
    "EpisodicSelector",
    "FixedSelector",
    "ReuseSelector",
    "act_with",
    "argmax_with_ties",
    "policies_of",
]


def policies_of(library_or_policies) -> list[TensorDictModuleBase]:
    """The source policies of a :class:`~torchrl_bpr.PolicyLibrary` or a sequence of modules."""
    policies = list(getattr(library_or_policies, "policies", library_or_policies))
    if not policies:
        raise ValueError("a reuse method needs at least one source policy; the library is empty")
    return policies


def argmax_with_ties(
    scores: torch.Tensor, *, tie_break: str = "random", generator: torch.Generator | None = None
) -> torch.Tensor:
    """``argmax`` over the last dim; exact ties broken uniformly at random (or by first index).

    Random tie-breaking matters for the bandit baselines: with zero initial gains every arm
    ties in the first episode, and ``torch.argmax`` would always try policy 0 first, which
    favours the targets whose best source happens to be listed first.

    Examples:
        >>> import torch
        >>> argmax_with_ties(torch.tensor([[1.0, 3.0, 3.0]]), tie_break="first")
        tensor([1])
    """
    if tie_break not in ("random", "first"):
        raise ValueError(f"tie_break must be 'random' or 'first', got {tie_break!r}")
    if tie_break == "first" or scores.numel() == 0:
        return scores.argmax(-1)
    best = scores == scores.amax(-1, keepdim=True)
    flat = best.reshape(-1, scores.shape[-1]).to(torch.float64)
    return torch.multinomial(flat, 1, generator=generator).reshape(scores.shape[:-1])


class ReuseSelector(TensorDictModuleBase):
    """Base of every reuse method: reads the policies' inputs, writes ``policy_index``, ``action``.

    Subclasses implement :meth:`current_index` (the ``[*B]`` policy index to act with) and the
    hooks they need. See the module docstring for the protocol the harness follows.

    Args:
        policies: a :class:`~torchrl_bpr.PolicyLibrary` or a sequence of policy modules, each
            reading its ``in_keys`` and writing ``action_key``.

    Keyword Args:
        policy_index_key: the key written with the chosen policy's index.
        action_key: the key written with the action.
    """

    #: the name the harness and results files use for the method.
    name: str = "reuse"

    def __init__(
        self,
        policies,
        *,
        policy_index_key: NestedKey = "policy_index",
        action_key: NestedKey = "action",
    ):
        super().__init__()
        policies = policies_of(policies)
        for i, p in enumerate(policies):
            if action_key not in getattr(p, "out_keys", ()):
                raise ValueError(
                    f"source policy {i} does not write {action_key!r} (out_keys "
                    f"{getattr(p, 'out_keys', None)})"
                )
        self.policies = nn.ModuleList(policies)
        produced = {k for p in policies for k in p.out_keys}
        policy_in: list[NestedKey] = []
        for p in policies:
            for k in p.in_keys:
                if k not in produced and k not in policy_in:
                    policy_in.append(k)
        self._policy_in_keys = policy_in
        self.in_keys = list(policy_in)
        self.out_keys = [policy_index_key, action_key]
        self.policy_index_key = policy_index_key
        self.action_key = action_key
        self._actions = _PolicyActions(self.policies, action_key, policy_in)
        self.batch_size: torch.Size | None = None
        self.rows: torch.Tensor | None = None

    @property
    def num_policies(self) -> int:
        return len(self.policies)

    # -- protocol ------------------------------------------------------------------------
    def make_transform(self) -> Transform | None:
        """The env transform this method needs (appended to the target env), or ``None``."""
        return None

    def reset(self, batch_size: torch.Size | Sequence[int], *, seed: int | None = None) -> None:
        """Fresh state for ``batch_size`` envs on new target tasks; ``seed`` seeds its draws."""
        self.batch_size = torch.Size(batch_size)
        self.rows = None
        self.generator = torch.Generator()
        self.generator.manual_seed(0 if seed is None else int(seed))

    def select_rows(self, rows: torch.Tensor | None) -> None:
        """The envs the next tensordicts hold: ``[m]`` indices into the (1-D) batch, ascending,
        or ``None`` for all of them (the default after :meth:`reset`).

        The harness's episode loop steps only the envs whose K episodes are not over; the
        state keeps one row per env and :meth:`current_index` reads the selected rows.
        """
        self.rows = None if rows is None else torch.as_tensor(rows, dtype=torch.long)

    def begin_episode(self, mask: torch.Tensor) -> None:
        """Choose the policy of the next episode of the envs where ``mask`` (``[*B]``) is True."""

    def end_episode(self, mask: torch.Tensor, returns: torch.Tensor) -> None:
        """Learn from ``returns`` (``[mask.sum()]``, in mask order) of the episodes that ended."""

    def current_index(self, tensordict: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    # -- acting --------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = self.current_index(tensordict)
        action = self._actions.act(tensordict, index)
        tensordict.set(self.policy_index_key, index)
        tensordict.set(self.action_key, action)
        return tensordict

    def _check_state(self, tensordict: TensorDictBase) -> None:
        if self.batch_size is None:
            raise RuntimeError(
                f"{type(self).__name__}: call reset(batch_size) and begin_episode(mask) before "
                "acting (the harness does)"
            )
        expected = self.batch_size if self.rows is None else self.rows.shape
        if tensordict.batch_size != expected:
            raise ValueError(
                f"{type(self).__name__} acts for batch {tuple(expected)} (state for "
                f"{tuple(self.batch_size)}) but got a tensordict of batch "
                f"{tuple(tensordict.batch_size)}"
            )


class EpisodicSelector(ReuseSelector):
    """A method that picks one source policy per env per episode and keeps it for the episode.

    Subclasses implement :meth:`choose` (``[m]`` indices for the envs starting an episode) and
    :meth:`update` (learn from the returns of the policies in use). The current choice is the
    ``index`` buffer (``[*B]``), ``-1`` before the first :meth:`begin_episode`.

    Keyword Args:
        tie_break: ``"random"`` (default) or ``"first"``; see :func:`argmax_with_ties`.
    """

    def __init__(self, policies, *, tie_break: str = "random", **keys):
        super().__init__(policies, **keys)
        if tie_break not in ("random", "first"):
            raise ValueError(f"tie_break must be 'random' or 'first', got {tie_break!r}")
        self.tie_break = tie_break
        self.register_buffer("index", torch.empty(0, dtype=torch.long), persistent=False)

    def reset(self, batch_size, *, seed: int | None = None) -> None:
        super().reset(batch_size, seed=seed)
        self.index = torch.full(self.batch_size, -1, dtype=torch.long)
        self._reset_state()

    def _reset_state(self) -> None:
        """Fresh per-env learning state (gains, belief); ``self.batch_size`` is set."""

    def begin_episode(self, mask: torch.Tensor) -> None:
        mask = self._mask(mask)
        if mask.any():
            self.index[mask] = self.choose(mask).to(torch.long)

    def end_episode(self, mask: torch.Tensor, returns: torch.Tensor) -> None:
        mask = self._mask(mask)
        if not mask.any():
            return
        used = self.index[mask]
        if (used < 0).any():
            raise RuntimeError("end_episode for an env whose episode never began")
        returns = torch.as_tensor(returns, dtype=torch.float64).reshape(-1)
        if returns.shape[0] != int(mask.sum()):
            raise ValueError(
                f"end_episode got {returns.shape[0]} returns for {int(mask.sum())} envs"
            )
        self.update(mask, used, returns)

    def choose(self, mask: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def update(self, mask: torch.Tensor, used: torch.Tensor, returns: torch.Tensor) -> None:
        raise NotImplementedError

    def current_index(self, tensordict: TensorDictBase) -> torch.Tensor:
        self._check_state(tensordict)
        index = self.index.clone() if self.rows is None else self.index[self.rows]
        if (index < 0).any():
            raise RuntimeError(f"{type(self).__name__}: begin_episode was not called for every env")
        return index

    def _mask(self, mask: torch.Tensor) -> torch.Tensor:
        if self.batch_size is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(batch_size) first")
        mask = torch.as_tensor(mask, dtype=torch.bool)
        if mask.shape != self.batch_size:
            mask = mask.reshape(self.batch_size)
        return mask

    def _argmax(self, scores: torch.Tensor) -> torch.Tensor:
        return argmax_with_ties(scores, tie_break=self.tie_break, generator=self.generator)


class FixedSelector(EpisodicSelector):
    """Acts with a fixed source policy per env: the oracle, and the evaluation of one policy.

    Args:
        policies: the source policies.

    Keyword Args:
        index: ``[*B]`` policy index per env (or an int for all envs); can be set later with
            :meth:`set_index`, before :meth:`reset`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> p = TensorDictModule(lambda o: o, ["observation"], ["action"])
        >>> sel = FixedSelector([p, p], index=1)
        >>> sel.reset([3]); sel.begin_episode(torch.ones(3, dtype=torch.bool)); sel.index
        tensor([1, 1, 1])
    """

    name = "fixed"

    def __init__(self, policies, *, index: torch.Tensor | int | None = None, **kwargs):
        super().__init__(policies, **kwargs)
        self._fixed = None
        if index is not None:
            self.set_index(index)

    def set_index(self, index: torch.Tensor | int) -> None:
        index = torch.as_tensor(index, dtype=torch.long)
        if index.numel() and (index.min() < 0 or index.max() >= self.num_policies):
            raise ValueError(f"policy indices must lie in [0, {self.num_policies}), got {index}")
        self._fixed = index

    def choose(self, mask: torch.Tensor) -> torch.Tensor:
        if self._fixed is None:
            raise RuntimeError("FixedSelector: no index set (set_index)")
        return self._fixed.expand(self.batch_size)[mask]

    def update(self, mask, used, returns) -> None:
        pass  # nothing to learn: the choice is fixed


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
        belief: the belief's settings (:class:`~torchrl_bpr.BeliefConfig`, kept as
            ``belief_config``; default: the paper's filter with the evidence cap).
        **belief_kwargs: the settings as keywords instead (``update_every=3``, which build
            ``belief``; both at once are refused), and the transform's ``log_likelihood_key``
            and ``dtype``.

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

    name = "ours"

    def __init__(
        self,
        policies,
        likelihood: TransitionLikelihood | None = None,
        *,
        selection: Literal["argmax", "sample"] = "argmax",
        carry_belief: bool = True,
        belief_key: NestedKey = "belief",
        belief: BeliefConfig | None = None,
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
        self.belief_config, self._transform_keys = _belief_settings(belief, belief_kwargs)
        self.actor = BPRActorSelector(
            list(self.policies), selection=selection, belief_key=belief_key,
            policy_index_key=self.policy_index_key, action_key=self.action_key,
        )
        self.in_keys = list(self.actor.in_keys)

    def make_transform(self) -> BeliefTransform:
        return BeliefTransform(
            self.likelihood, config=self.belief_config, carry_over=self.carry_belief,
            belief_key=self.belief_key, **self._transform_keys,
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


#: The :class:`~torchrl_bpr.BeliefTransform` keywords a :class:`BeliefSelector` passes on beside
#: the belief's settings (it sets ``carry_over`` and ``belief_key`` itself).
_TRANSFORM_KEYS = ("log_likelihood_key", "dtype")


def _belief_settings(belief: BeliefConfig | None, kwargs: dict) -> tuple[BeliefConfig, dict]:
    """``(the belief's settings, the transform's other keywords)`` of a :class:`BeliefSelector`."""
    fields = BeliefConfig.field_names()
    unknown = sorted(k for k in kwargs if k not in fields and k not in _TRANSFORM_KEYS)
    if unknown:
        raise TypeError(f"BeliefSelector got unknown keyword arguments {unknown}; the belief's "
                        f"settings are {list(fields)} and the transform's keys "
                        f"{list(_TRANSFORM_KEYS)} (carry_belief and belief_key set the others)")
    settings = {k: v for k, v in kwargs.items() if k in fields}
    keys = {k: v for k, v in kwargs.items() if k in _TRANSFORM_KEYS}
    return BeliefConfig.resolve(belief, settings), keys
