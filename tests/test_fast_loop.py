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


# -- the harness's raw-tensor episode step -------------------------------------------------------
from pathlib import Path  # noqa: E402

from torchrl_bpr.baselines import (  # noqa: E402
    BeliefSelector,
    BPRSelector,
    FixedSelector,
    OPSDRLSelector,
    ReuseSelector,
)
from torchrl_bpr.experiments import toy_library  # noqa: E402
from torchrl_bpr.experiments.results import load_library, load_targets  # noqa: E402
from torchrl_bpr.rollout import make_batched_env, play_episodes, run_episodes  # noqa: E402

ZOO = Path(__file__).resolve().parents[1] / "zoo"
NAV_TASKS = [{"goal": g} for g in [(3.0, 0.0), (10.5, 10.0), (-7.0, -7.5), (0.5, 0.5),
                                   (8.0, -8.0)]]
FIELDS = ("returns", "discounted", "lengths", "policy_index", "episode", "executed")


def same_logs(a, b):
    for field in FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        assert (torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y), field
    if a.belief is None or b.belief is None:
        assert a.belief is None and b.belief is None
    else:  # NaN after each env's last step
        assert torch.equal(a.belief.isnan(), b.belief.isnan())
        assert torch.equal(a.belief.nan_to_num(), b.belief.nan_to_num())


def runs(domain, make_selector, tasks, episodes, seed=3, **loop):
    stats = {}
    env = make_batched_env(domain, tasks, seed=seed)
    log = run_episodes(env, make_selector(), episodes, seed=seed, **loop)
    return log, stats


def toy_selectors():
    library = toy_library(samples=40)
    perf = torch.tensor([[-10.0, -300.0, -300.0, -300.0]] * 4)
    return {
        "ours": lambda: BeliefSelector(library),
        "ours_sample": lambda: BeliefSelector(library, selection="sample"),
        "ours_floor": lambda: BeliefSelector(library, floor=0.01, temperature=0.5),
        "bpr": lambda: BPRSelector(library, perf, eps_u=50.0),
        "ops_drl": lambda: OPSDRLSelector(library),
        "fixed": lambda: FixedSelector(library, index=torch.tensor([0, 1, 2, 3, 0])),
    }


@pytest.mark.parametrize("method", list(toy_selectors()))
def test_the_raw_step_is_the_collector_loop_bit_for_bit_on_nav2d(method):
    make = toy_selectors()[method]
    # The Collector calls its policy once when it is built: that draw moves the sampling
    # selector's generator, so its reference is the compacted loop's tensordict step.
    reference = {"fast": False} if method == "ours_sample" else {"compact": False}
    collector = run_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3, seed=3,
                             **reference)
    stats = {}
    env = make_batched_env("nav2d", NAV_TASKS, seed=3)
    for _ in play_episodes(env, make(), 3, seed=3, fast=True, stats=stats):
        pass
    assert stats["fast"] and stats["compact"]
    fast = run_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3, seed=3,
                        fast=True)
    for field in ("returns", "discounted", "lengths", "policy_index", "episode"):
        assert torch.equal(getattr(fast, field), getattr(collector, field)), field
    if collector.belief is not None:
        assert torch.equal(fast.belief.isnan(), collector.belief.isnan())
        assert torch.equal(fast.belief.nan_to_num(), collector.belief.nan_to_num())
    # The envs that finished stop stepping; the models see only the live ones under "live",
    # where the raw step is the tensordict step's bit for bit too.
    assert fast.executed_steps == fast.recorded_steps
    live = {f: run_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3, seed=3,
                            fast=f, model_rows="live") for f in (False, True)}
    same_logs(live[True], live[False])


def test_the_raw_step_is_the_collector_loop_on_cartpole():
    library = load_library("cartpole", ZOO / "cartpole")
    tasks = [load_targets("cartpole")[i] for i in (0, 3, 5)] * 2
    logs = {}
    for name, loop in {"collector": {"compact": False}, "fast": {"fast": True},
                       "tensordict": {"fast": False}}.items():
        env = make_batched_env("cartpole", tasks, seed=0)
        logs[name] = run_episodes(env, BeliefSelector(library), 3, seed=0, **loop)
    for field in ("returns", "discounted", "lengths", "policy_index", "episode"):
        assert torch.equal(logs["fast"].__dict__[field], logs["collector"].__dict__[field]), field
    assert torch.equal(logs["fast"].belief.nan_to_num(), logs["collector"].belief.nan_to_num())
    same_logs(logs["fast"], logs["tensordict"])


class ActsItsOwnWay(FixedSelector):
    def forward(self, tensordict):
        return super().forward(tensordict)


class NoBelief(ReuseSelector):
    def current_index(self, tensordict):
        return torch.zeros(tensordict.batch_size, dtype=torch.long)


@pytest.mark.parametrize("case, match", [
    ("update_every", "update_every=2"),
    ("selector", "overrides forward"),
    ("reuse_selector", "neither a BeliefSelector nor an EpisodicSelector"),
    ("full_batch", "compacted loop"),
    ("serial", "compacted loop"),
])
def test_what_the_raw_step_cannot_reproduce_is_refused(case, match):
    library = toy_library(samples=20)
    selector = {"update_every": lambda: BeliefSelector(library, update_every=2),
                "selector": lambda: ActsItsOwnWay(library, index=0),
                "reuse_selector": lambda: NoBelief(library)}.get(case, lambda: FixedSelector(
                    library, index=0))()
    env = make_batched_env("nav2d", NAV_TASKS[:2], seed=0,
                           backend="serial" if case == "serial" else "vector")
    loop = {"compact": False} if case == "full_batch" else {}
    with pytest.raises(ValueError, match=f"fast=True: .*{match}"):
        next(play_episodes(env, selector, 1, fast=True, **loop))
    # Without fast=True the loop runs it the tensordict way.
    stats = {}
    env = make_batched_env("nav2d", NAV_TASKS[:2], seed=0,
                           backend="serial" if case == "serial" else "vector")
    next(play_episodes(env, selector, 1, stats=stats, **loop))
    assert not stats["fast"]


@pytest.mark.filterwarnings("ignore::UserWarning:gymnasium.utils.passive_env_checker")
def test_a_nan_in_the_raw_step_is_named():
    library = toy_library(samples=20)
    nan = TensorDictModule(lambda o: torch.full((*o.shape[:-1], 2), float("nan")),
                           ["observation"], ["action"])
    selector = BeliefSelector([nan] * 4, library.likelihood())
    env = make_batched_env("nav2d", NAV_TASKS[:2], seed=0)
    with pytest.raises(ValueError, match="NaN or inf in the transition's action"):
        next(play_episodes(env, selector, 1, fast=True))


def test_a_module_policy_sees_the_batch_of_a_many_dimensional_observation():
    def total(obs, sign):
        return sign * obs.sum((-1, -2)).unsqueeze(-1)

    pols = [TensorDictModule(lambda o, s=s: total(o, s), ["observation"], ["action"])
            for s in (-1.0, 1.0)]
    obs = torch.randn(4, 2, 3)
    belief = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.6, 0.4], [0.3, 0.7]])
    out = BPRActorSelector(pols)(TensorDict(observation=obs, belief=belief, batch_size=[4]))
    sign = torch.tensor([-1.0, 1.0, -1.0, 1.0]).unsqueeze(-1)
    assert torch.equal(out["action"], sign * obs.sum((-1, -2)).unsqueeze(-1))


@pytest.mark.parametrize("fast", [True, False])
def test_the_compacted_loop_runs_without_autograd_and_leaves_grad_mode_to_its_caller(fast):
    library = toy_library(samples=40)
    seen = []
    policy = library.policies[0]
    hook = policy.register_forward_hook(lambda *_: seen.append(torch.is_grad_enabled()))
    try:
        env = make_batched_env("nav2d", NAV_TASKS, seed=3)
        # the first policy's module runs on its first call, before its plain function is trusted
        for ended in play_episodes(env, BeliefSelector(library), 2, seed=3, fast=fast):
            assert torch.is_grad_enabled()  # the caller's mode between the loop's steps
            for e in ended:
                assert e.belief is None or not e.belief.requires_grad
    finally:
        hook.remove()
    assert seen and not any(seen)


def test_each_loop_records_the_log_likelihoods_the_belief_used():
    """``record_log_likelihood``: each step's ``log P_j`` as the belief's update computed it,
    the same numbers in every loop, and the belief is their Bayes update."""
    library = toy_library(samples=40)
    ends = {}
    for name, loop in {"collector": {"compact": False}, "fast": {"fast": True},
                       "tensordict": {"fast": False}, "live": {"model_rows": "live"}}.items():
        env = make_batched_env("nav2d", NAV_TASKS[:3], seed=3)
        selector = BeliefSelector(library, evidence_cap=None)  # the exact product rule
        ends[name] = [e for batch in play_episodes(env, selector, 2, seed=3,
                                                   record_log_likelihood=True, **loop)
                      for e in batch]
    reference = ends["fast"]
    assert len(reference) == 6
    for e in reference:
        assert e.log_likelihood.shape == (e.length, len(library)) == e.belief.shape
        assert e.log_likelihood.dtype == torch.float64 and torch.isfinite(e.log_likelihood).all()
        # belief_t ∝ belief_{t-1} P_j
        posterior = torch.softmax(e.belief[:-1].log() + e.log_likelihood[1:], -1)
        assert torch.allclose(posterior, e.belief[1:], atol=1e-9)
    for name in ("collector", "tensordict", "live"):
        key = {(e.env, e.episode): e for e in ends[name]}
        for e in reference:
            other = key[(e.env, e.episode)].log_likelihood
            if name == "live":  # other batch sizes: the same up to the last bits
                assert torch.allclose(other, e.log_likelihood, rtol=1e-6, atol=1e-6)
            else:
                assert torch.equal(other, e.log_likelihood), name
    plain = [e for batch in play_episodes(make_batched_env("nav2d", NAV_TASKS[:1], seed=3),
                                          BeliefSelector(library), 1, seed=3) for e in batch]
    assert plain[0].log_likelihood is None  # off by default
    with pytest.raises(ValueError, match="computes no likelihood"):
        next(play_episodes(make_batched_env("nav2d", NAV_TASKS[:1], seed=3),
                           FixedSelector(library, index=0), 1, record_log_likelihood=True))


# -- the switch of the fast paths -----------------------------------------------------------------
from torchrl_bpr.rollout import fast_paths, fast_paths_enabled  # noqa: E402


@pytest.mark.parametrize("method", ["ours", "bpr"])
def test_the_switch_off_runs_the_collector_loop_with_the_same_returns(method):
    make = toy_selectors()[method]
    logs, ran = {}, {}
    assert fast_paths_enabled()
    for on in (True, False):
        with fast_paths(on):
            stats = {}
            loop = play_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3, seed=3,
                                 stats=stats)
        # The switch is read when the loop is called, not when it first steps.
        assert len([e for batch in loop for e in batch]) == 3 * len(NAV_TASKS)
        ran[on] = (stats["compact"], stats["fast"])
        with fast_paths(on):
            logs[on] = run_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3,
                                    seed=3)
    assert fast_paths_enabled()  # set back at the end of each block
    assert ran == {True: (True, True), False: (False, False)}
    reference = run_episodes(make_batched_env("nav2d", NAV_TASKS, seed=3), make(), 3, seed=3,
                             compact=False)
    same_logs(logs[False], reference)
    for field in ("returns", "discounted", "lengths", "policy_index", "episode"):
        assert torch.equal(getattr(logs[True], field), getattr(reference, field)), field
    if reference.belief is not None:
        assert torch.equal(logs[True].belief.isnan(), reference.belief.isnan())
        assert torch.equal(logs[True].belief.nan_to_num(), reference.belief.nan_to_num())
    assert logs[True].executed_steps == logs[True].recorded_steps < reference.executed_steps


def test_the_switch_leaves_explicit_choices_alone():
    library = toy_library(samples=20)
    with fast_paths(False):
        for loop, expected in (({"fast": True}, (True, True)), ({"compact": True}, (True, False)),
                               ({"compact": False}, (False, False))):
            stats = {}
            next(play_episodes(make_batched_env("nav2d", NAV_TASKS[:2], seed=0),
                               FixedSelector(library, index=0), 1, stats=stats, **loop))
            assert (stats["compact"], stats["fast"]) == expected, loop
    fast_paths(False)  # called alone, it stays set
    try:
        assert not fast_paths_enabled()
    finally:
        fast_paths(True)
    assert fast_paths_enabled()
