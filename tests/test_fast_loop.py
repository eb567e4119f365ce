"""The reuse loop's fast paths: the source policies as plain functions of the observation, and
the harness's raw-tensor episode step, each against the tensordict modules bit for bit."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_bpr import BPRActorSelector, make_policy
from torchrl_bpr.policies import _action_function
from torchrl_bpr.selector import _PolicyActions, act_with

CONFIGS = [
    {"kind": "deterministic", "observation_dim": 3, "action_dim": 2, "low": [-1.0, -3.0],
     "high": [1.0, 2.0], "num_cells": [16, 16]},
    {"kind": "deterministic", "observation_dim": 2, "action_dim": 1, "low": [-1.0],
     "high": [1.0], "num_cells": [8], "activation": "tanh"},
    {"kind": "qvalue", "observation_dim": 4, "num_actions": 3, "num_cells": [16],
     "activation": "elu"},
]


def policies(config, n=3):
    torch.manual_seed(0)
    return [make_policy(config).eval() for _ in range(n)]


@pytest.mark.parametrize("config", CONFIGS)
def test_a_policy_function_is_its_module_bit_for_bit(config):
    for policy in policies(config, 1):
        function = _action_function(policy)
        for shape in ((), (1,), (7,), (2, 5)):
            obs = torch.randn(*shape, config["observation_dim"]) * 4
            expected = policy(TensorDict(observation=obs, batch_size=shape))["action"]
            got = function(obs)
            assert got.dtype == expected.dtype and torch.equal(got, expected)


def test_other_modules_have_no_function():
    lam = TensorDictModule(lambda o: o * 2, ["observation"], ["action"])
    assert _action_function(lam) is None
    policy = policies(CONFIGS[0], 1)[0]
    policy.module[0].module[0].register_forward_hook(lambda m, i, o: o * 0)
    assert _action_function(policy) is None  # a hook changes the layer: the module runs


@pytest.mark.parametrize("config", CONFIGS)
def test_the_selector_acts_as_act_with(config):
    pols = policies(config)
    selector = BPRActorSelector(pols)
    g = torch.Generator().manual_seed(1)
    for B in (1, 6):
        obs = torch.randn(B, config["observation_dim"], generator=g)
        belief = torch.softmax(torch.randn(B, 3, generator=g, dtype=torch.float64), -1)
        td = TensorDict(observation=obs, belief=belief, batch_size=[B])
        expected = act_with(pols, td.clone(), belief.argmax(-1), "action", ["observation"])
        for _ in range(2):  # the first call checks the functions, the next ones use them
            out = selector(td.clone())
            assert torch.equal(out["action"], expected) and out["action"].dtype == expected.dtype
            assert set(out.keys()) == {"observation", "belief", "policy_index", "action"}
    assert all(entry[1] is not None for entry in selector._actions.functions.values())


def test_a_function_that_differs_from_its_module_is_dropped(monkeypatch):
    import torchrl_bpr.selector as selector_module

    pols = policies(CONFIGS[0], 1)
    monkeypatch.setattr(selector_module, "_action_function", lambda p: (lambda obs: obs[..., :2]))
    actions = _PolicyActions(pols, "action", ["observation"])
    obs = torch.randn(4, 3)
    expected = pols[0](TensorDict(observation=obs, batch_size=[4]))["action"]
    for _ in range(2):
        assert torch.equal(actions.policy_action(0, obs), expected)
    assert actions.functions[0][1] is None  # the module runs from now on


def test_policy_actions_survive_a_copy_and_a_replaced_policy():
    import copy

    pols = torch.nn.ModuleList(policies(CONFIGS[2]))
    actions = _PolicyActions(pols, "action", ["observation"])
    obs = torch.randn(5, 4)
    actions.act_rows(obs, torch.tensor([0, 1, 2, 0, 1]))
    clone = copy.deepcopy(actions)
    assert clone.functions == {}
    pols[1] = make_policy(CONFIGS[2])  # a new policy at index 1: its function is rebuilt
    expected = pols[1](TensorDict(observation=obs, batch_size=[5]))["action"]
    assert torch.equal(actions.policy_action(1, obs), expected)
