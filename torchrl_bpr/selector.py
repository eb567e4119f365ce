"""Acting with the source policy of the most probable source task (paper Alg. 1, line 5)."""

from __future__ import annotations

from typing import Literal, Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from .library import PolicyLibrary
from .policies import _action_function


def act_with(
    policies: Sequence[TensorDictModuleBase],
    tensordict: TensorDictBase,
    index: torch.Tensor,
    action_key: NestedKey = "action",
    in_keys: Sequence[NestedKey] | None = None,
) -> torch.Tensor:
    """The action of policy ``index[b]`` for every batch element b (each chosen policy runs once)."""
    # A shallow selection: the policies' intermediate keys ("param") stay out of the caller's td.
    inputs = tensordict.select(*(in_keys if in_keys is not None else tensordict.keys(True, True)),
                               strict=False)
    if tensordict.batch_dims == 0:
        return policies[int(index)](inputs).get(action_key)
    flat_index = index.reshape(-1)
    flat_inputs = inputs if inputs.batch_dims == 1 else inputs.reshape(-1)
    # The policies chosen, ascending: a set of the indices costs less than torch.unique.
    chosen = sorted(set(flat_index.tolist()))
    if len(chosen) == 1:
        action = policies[chosen[0]](flat_inputs).get(action_key)
    else:
        action = None
        for j in chosen:
            rows = flat_index == j
            out = policies[j](flat_inputs[rows]).get(action_key)
            if action is None:
                action = out.new_empty((flat_index.shape[0], *out.shape[1:]))
            action[rows] = out
    return action.reshape(*tensordict.batch_size, *action.shape[1:])


class _PolicyActions:
    """:func:`act_with` for a selector's policies, where each policy that :func:`make_policy
    <torchrl_bpr.make_policy>` builds runs as a plain function of the observation tensor
    (:func:`~torchrl_bpr.policies._action_function`: the same ops on the same tensors, without
    the tensordict modules). Its first call runs the module too and keeps the function only if
    the two actions are the same bits; any other policy runs as a module.

    ``act`` takes the tensordict, as :func:`act_with`; ``act_rows`` the observation rows and
    their policy indices (the harness's raw-tensor episode loop).
    """

    def __init__(self, policies: Sequence[TensorDictModuleBase], action_key: NestedKey,
                 in_keys: Sequence[NestedKey]):
        self.policies = policies  # the selector's ModuleList: a replaced entry is seen
        self.action_key = action_key
        self.in_keys = list(in_keys)
        self.functions: dict[int, tuple] = {}  # j -> (policy, its function, None or _UNCHECKED)

    def __getstate__(self):  # the functions are closures: rebuilt after a copy
        return {**self.__dict__, "functions": {}}

    def act(self, tensordict: TensorDictBase, index: torch.Tensor) -> torch.Tensor:
        if self.in_keys != ["observation"]:
            return act_with(self.policies, tensordict, index, self.action_key, self.in_keys)
        obs = tensordict.get("observation")
        if tensordict.batch_dims == 0:
            return self.policy_action(int(index), obs, torch.Size([]))
        batch = tensordict.batch_size
        action = self.act_rows(obs.reshape(-1, *obs.shape[len(batch):]), index.reshape(-1))
        return action.reshape(*batch, *action.shape[1:])

    def act_rows(self, obs: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``[M, ...]`` actions of the rows ``obs`` ``[M, d]`` whose policies are ``index``
        ``[M]``: each chosen policy runs once on its rows, as in :func:`act_with`."""
        chosen = sorted(set(index.tolist()))
        if len(chosen) == 1:
            return self.policy_action(chosen[0], obs)
        action = None
        for j in chosen:
            rows = index == j
            out = self.policy_action(j, obs[rows])
            if action is None:
                action = out.new_empty((index.shape[0], *out.shape[1:]))
            action[rows] = out
        return action

    def policy_action(self, j: int, obs: torch.Tensor, batch_size: torch.Size | None = None
                      ) -> torch.Tensor:
        """Policy ``j``'s action for ``obs`` (``batch_size``: its batch, default its first
        dimension)."""
        policy = self.policies[j]
        entry = self.functions.get(j)
        if entry is None or entry[0] is not policy:
            entry = (policy, _UNCHECKED if _action_function(policy) is not None else None)
            self.functions[j] = entry
        function = entry[1]
        if function is not None and function is not _UNCHECKED:
            return function(obs)
        td = TensorDict._new_unsafe({"observation": obs}, device=obs.device,
                                    batch_size=obs.shape[:1] if batch_size is None else batch_size)
        action = policy(td).get(self.action_key)
        if function is _UNCHECKED:
            function = _action_function(policy)
            same = function(obs)
            self.functions[j] = (policy, function if (
                same.shape == action.shape and same.dtype == action.dtype
                and torch.equal(same, action)) else None)
        return action


_UNCHECKED = object()


class BPRActorSelector(TensorDictModuleBase):
    """Reads ``belief``, writes ``policy_index`` and the chosen source policy's ``action``.

    Each batch element picks its own policy: ``argmax`` of its belief (the paper) or a draw from
    it (``selection="sample"``). Only the policies that were picked run, each once on the
    elements that picked it, so a single env costs one policy call.

    Ties: ``"argmax"`` gives an exact tie to the first index, as ``torch.argmax`` does. The
    belief starts at the uniform prior, where every task ties, so the first step on a target
    task plays policy 0; the recorded reuse and continual runs were made with this rule. (The
    baselines break their ties at random: :func:`~torchrl_bpr.reuse_selector.argmax_with_ties`.)

    Args:
        policies: a :class:`~torchrl_bpr.PolicyLibrary` or a sequence of policy modules (each
            reads its ``in_keys`` and writes ``action_key``), in the order of the belief.

    Keyword Args:
        selection: ``"argmax"`` or ``"sample"``.
        belief_key: tensordict key of the belief (read).
        policy_index_key: tensordict key of the chosen policy's index (written).
        action_key: tensordict key of the action (written).
        generator: a ``torch.Generator`` for ``selection="sample"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_bpr import BPRActorSelector
        >>> const = lambda v: TensorDictModule(lambda o: torch.full_like(o, v), ["observation"], ["action"])
        >>> actor = BPRActorSelector([const(-1.0), const(1.0)])
        >>> td = TensorDict(observation=torch.zeros(3, 1),
        ...                 belief=torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.6, 0.4]]), batch_size=[3])
        >>> actor(td)["action"].squeeze(-1)
        tensor([-1.,  1., -1.])
        >>> actor.select_index(torch.full((2, 2), 0.5))     # the uniform prior: policy 0
        tensor([0, 0])
    """

    def __init__(
        self,
        policies: PolicyLibrary | Sequence[TensorDictModuleBase],
        *,
        selection: Literal["argmax", "sample"] = "argmax",
        belief_key: NestedKey = "belief",
        policy_index_key: NestedKey = "policy_index",
        action_key: NestedKey = "action",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        policies = list(getattr(policies, "policies", policies))
        if not policies:
            raise ValueError("BPRActorSelector needs at least one source policy; the library is empty")
        if selection not in ("argmax", "sample"):
            raise ValueError(f"selection must be 'argmax' or 'sample', got {selection!r}")
        for i, p in enumerate(policies):
            if action_key not in getattr(p, "out_keys", ()):
                raise ValueError(f"source policy {i} does not write {action_key!r} (out_keys "
                                 f"{getattr(p, 'out_keys', None)})")
        self.policies = nn.ModuleList(policies)
        produced = {k for p in policies for k in p.out_keys}
        policy_in = []
        for p in policies:
            for k in p.in_keys:
                if k not in produced and k not in policy_in:
                    policy_in.append(k)
        self._policy_in_keys = policy_in
        self.in_keys = [belief_key, *policy_in]
        self.out_keys = [policy_index_key, action_key]
        self.selection = selection
        self.belief_key = belief_key
        self.policy_index_key = policy_index_key
        self.action_key = action_key
        self.generator = generator
        self._actions = _PolicyActions(self.policies, action_key, policy_in)

    def select_index(self, belief: torch.Tensor, *, sample: bool | None = None) -> torch.Tensor:
        """``[*B]`` source-task indices from a ``[*B, n]`` belief.

        ``selection="sample"`` draws from the belief only while exploring, as torchrl's
        exploration modules (``EGreedyModule``) do: under
        ``set_exploration_type(ExplorationType.RANDOM)`` or with no exploration type set (a
        collector's default is RANDOM); under ``DETERMINISTIC``, ``MODE`` or ``MEAN`` (an
        evaluation) it takes the argmax. ``sample`` overrides that choice (``True``: draw,
        ``False``: argmax, whatever the exploration type).

        Examples:
            >>> import torch
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
            >>> const = TensorDictModule(lambda o: o, ["observation"], ["action"])
            >>> actor = BPRActorSelector([const, const], selection="sample",
            ...                          generator=torch.Generator().manual_seed(0))
            >>> belief = torch.tensor([[0.1, 0.9]]).expand(1000, 2)
            >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
            ...     actor.select_index(belief).sum().item()
            1000
            >>> with set_exploration_type(ExplorationType.RANDOM):
            ...     0.85 < actor.select_index(belief).float().mean().item() < 0.95
            True
        """
        if belief.shape[-1] != len(self.policies):
            raise ValueError(
                f"belief has {belief.shape[-1]} entries but the selector holds "
                f"{len(self.policies)} policies"
            )
        if sample is None:
            sample = self.selection == "sample" and exploration_type() in (
                ExplorationType.RANDOM, None)
        if not sample:
            return belief.argmax(-1)
        flat = belief.reshape(-1, belief.shape[-1])
        return torch.multinomial(flat, 1, generator=self.generator).reshape(belief.shape[:-1])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(self.belief_key, None)
        if belief is None:
            raise KeyError(
                f"BPRActorSelector reads {self.belief_key!r}, not in the tensordict: append a "
                "BeliefTransform to the env"
            )
        return self.act(tensordict, self.select_index(belief))

    def act(self, tensordict: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
        """Write ``index`` (``[*B]`` policy indices) and the action of policy ``index[b]`` for
        every batch element b into ``tensordict``."""
        action = self._actions.act(tensordict, index)
        tensordict.set(self.policy_index_key, index)
        tensordict.set(self.action_key, action)
        return tensordict
