"""Source-policy architectures, rebuilt from a plain config so that a library can be saved as
weights plus JSON and loaded without pickling modules.

A policy config is a JSON-serialisable dict. Two kinds exist:

- ``{"kind": "deterministic", "observation_dim": d, "action_dim": a, "low": [...], "high": [...],
  "num_cells": [256, 256], "activation": "relu"}``: the TD3 actor (MLP then
  :class:`~torchrl.modules.TanhModule` into the action bounds), as in torchrl's TD3 example.
- ``{"kind": "qvalue", "observation_dim": d, "num_actions": k, "num_cells": [...],
  "activation": "relu"}``: a greedy Q-value actor writing a one-hot ``action`` (what torchrl's
  ``GymEnv("CartPole-v1")`` expects).

Every policy reads ``"observation"`` and writes ``"action"``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_bpr.policies import make_policy
    >>> policy = make_policy({"kind": "deterministic", "observation_dim": 3, "action_dim": 1,
    ...                       "low": [-2.0], "high": [2.0], "num_cells": [8]})
    >>> policy(TensorDict(observation=torch.zeros(3)))["action"].shape
    torch.Size([1])
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, OneHot
from torchrl.modules import MLP, QValueActor, TanhModule

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
_REQUIRED = {
    "deterministic": ("observation_dim", "action_dim", "low", "high"),
    "qvalue": ("observation_dim", "num_actions"),
}


def _check_config(config: dict) -> None:
    kind = config.get("kind")
    if kind not in _REQUIRED:
        raise ValueError(
            f"policy config kind must be one of {sorted(_REQUIRED)}, got {kind!r} in {config}"
        )
    missing = [k for k in _REQUIRED[kind] if k not in config]
    if missing:
        raise ValueError(f"policy config of kind {kind!r} lacks {missing}: {config}")
    if config.get("activation", "relu") not in _ACTIVATIONS:
        raise ValueError(
            f"unknown activation {config['activation']!r}; choose from {sorted(_ACTIVATIONS)}"
        )


def make_policy(config: dict) -> TensorDictModule:
    """Build the (untrained) policy module described by ``config``; see the module docstring."""
    _check_config(config)
    num_cells = list(config.get("num_cells", [256, 256]))
    activation = _ACTIVATIONS[config.get("activation", "relu")]
    obs_dim = int(config["observation_dim"])
    if config["kind"] == "deterministic":
        act_dim = int(config["action_dim"])
        low = torch.as_tensor(config["low"], dtype=torch.float32)
        high = torch.as_tensor(config["high"], dtype=torch.float32)
        if low.shape != (act_dim,) or high.shape != (act_dim,):
            raise ValueError(f"low/high must have shape ({act_dim},), got {low.shape}, {high.shape}")
        spec = Bounded(low=low, high=high, shape=(act_dim,))
        net = MLP(
            in_features=obs_dim, out_features=act_dim, num_cells=num_cells,
            activation_class=activation,
        )
        return TensorDictSequential(
            TensorDictModule(net, in_keys=["observation"], out_keys=["param"]),
            TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
        )
    num_actions = int(config["num_actions"])
    net = MLP(
        in_features=obs_dim, out_features=num_actions, num_cells=num_cells,
        activation_class=activation,
    )
    actor = QValueActor(net, in_keys=["observation"], spec=OneHot(num_actions))
    # torchrl's one-hot marks every tied maximum (value == max): on an exact tie of Q-values
    # the action is [1, 1], no action at all. The first maximum, as argmax, is an action.
    actor.module[-1].action_func_mapping["one_hot"] = _first_max_one_hot
    return actor


def _first_max_one_hot(value: torch.Tensor) -> torch.Tensor:
    """The one-hot of the first largest action value (ties go to the lowest index)."""
    return torch.nn.functional.one_hot(value.argmax(-1), value.shape[-1]).to(torch.long)


def policy_from_state(config: dict, state_dict: dict, *, name: str = "policy") -> TensorDictModule:
    """Rebuild a policy from its config and load ``state_dict`` strictly, naming the policy on error."""
    policy = make_policy(config)
    try:
        policy.load_state_dict(state_dict, strict=True)
    except RuntimeError as err:
        raise ValueError(f"{name}: weights do not match its config {config}: {err}") from err
    return policy


def _action_function(policy):
    """The action of a policy :func:`make_policy` builds as a plain function of the observation
    tensor (the same torch ops on the same tensors, without the tensordict modules around
    them), or ``None`` for any other module.

    The selectors use it (:class:`torchrl_bpr.selector._PolicyActions`), checking it against
    the module on its first call before relying on it.
    """
    if not isinstance(policy, (QValueActor, TensorDictSequential)):
        return None
    modules = list(policy.module)
    if isinstance(policy, QValueActor) and len(modules) == 2:
        head, qvalue = modules
        if not (type(head) is TensorDictModule and list(head.in_keys) == ["observation"]
                and qvalue.action_mask_key is None and qvalue.out_keys[0] == "action"
                and list(qvalue.in_keys) == list(head.out_keys)):
            return None
        net = _layers(head.module)
        choose = qvalue.action_func_mapping.get(qvalue.action_space)
        if net is None or choose is None:
            return None
        return lambda obs: choose(net(obs))
    if type(policy) is TensorDictSequential and len(modules) == 2:
        head, tanh = modules
        if not (type(head) is TensorDictModule and type(tanh) is TanhModule
                and list(head.in_keys) == ["observation"] and len(head.out_keys) == 1
                and list(tanh.in_keys) == list(head.out_keys)
                and list(tanh.out_keys) == ["action"]):
            return None
        net = _layers(head.module)
        if net is None:
            return None
        def act(obs):  # TanhModule.forward's arithmetic
            feature = net(obs).tanh()
            if tanh.clamp:
                eps = torch.finfo(feature.dtype).resolution
                feature = feature.clamp(-1 + eps, 1 - eps)
            if tanh.non_trivial:
                low, high = tanh.action_low, tanh.action_high  # read now: .to() replaces them
                feature = low + (high - low) * (feature + 1) / 2
            return feature

        return act
    return None


def _layers(net):
    """An :class:`~torchrl.modules.MLP` of linear layers and activations as a function, or
    ``None`` for anything else."""
    if type(net) is not MLP or net._reshape_out:
        return None
    layers = list(net)
    if not all(type(m) in (nn.Linear, *_ACTIVATIONS.values()) for m in layers):
        return None
    if any(m._forward_hooks or m._forward_pre_hooks for m in [net, *layers]):
        return None
    calls = [m.forward for m in layers]  # each layer's own computation, without its hooks

    def run(x):
        for call in calls:
            x = call(x)
        return x

    return run
