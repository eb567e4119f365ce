"""The belief under bad readings: outliers, actions the env clips, invalid discrete actions,
partial resets, a prior that rules out the true task; and property tests of the update."""

from __future__ import annotations

import functools
import math
import warnings
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import GymEnv, SerialEnv, Transform, TransformedEnv

from torchrl_bpr import BeliefTransform, PolicyLibrary, TransitionSignal, bayes_update, envs
from torchrl_bpr.belief import DEFAULT_FLOOR, EXCLUSION_PATIENCE
from torchrl_bpr.synthetic import LinearGaussianEnv

from test_belief import MATRICES, ConstantLikelihood, synthetic_likelihood

ZOO = Path(__file__).resolve().parents[1] / "zoo"


@functools.lru_cache(maxsize=None)
def nav2d_library() -> PolicyLibrary:
    return PolicyLibrary.load(ZOO / "nav2d")


class GlitchAt(Transform):
    """Replaces the reward of one step by a huge finite reading (a sensor glitch)."""

    def __init__(self, step: int, value: float = 1e30):
        super().__init__()
        self.step, self.value, self.count = step, value, 0

    def _step(self, tensordict, next_tensordict):
        self.count += 1
        if self.count == self.step:
            next_tensordict.set("reward", torch.full_like(next_tensordict["reward"], self.value))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset


def glitched_rollout(floor: float | None, steps: int = 40, glitch_step: int = 1):
    """The first step's reward is a glitch; the belief is carried over the target's episodes."""
    library = nav2d_library()
    source = 0
    kwargs = {"carry_over": True} if floor is None else {"carry_over": True, "floor": floor}
    env = TransformedEnv(envs.make("nav2d", **envs.DOMAINS["nav2d"].sources[source]))
    env.append_transform(GlitchAt(glitch_step))
    env.append_transform(BeliefTransform(library.likelihood(), **kwargs))
    env.set_seed(0)
    policy = library.policies[source]
    with torch.no_grad():
        traj = env.rollout(steps, policy, break_when_any_done=False)
    return traj["next", "belief"], source


def test_one_outlier_reading_does_not_lock_the_belief_by_default():
    belief, source = glitched_rollout(floor=None)
    assert torch.isfinite(belief).all()
    assert belief[0].argmax() != source  # the glitch favoured another task...
    # ...and the next ordinary steps of the true task bring it back for good.
    assert (belief[3:].argmax(-1) == source).all(), belief[:5]


def test_the_papers_exact_rule_stays_available_and_is_locked_by_the_outlier():
    belief, source = glitched_rollout(floor=0.0)
    assert belief[0, source] == 0  # the glitch ruled the true task out...
    assert (belief[:, source] == 0).all()  # ...for good: the reason the default has a floor


def test_default_floor_is_the_documented_one():
    assert BeliefTransform(ConstantLikelihood([0.0, 0.0])).floor == DEFAULT_FLOOR > 0


# -- the action the env applied ------------------------------------------------------------------
def test_an_out_of_range_action_is_scored_as_the_env_applies_it():
    library = nav2d_library()
    goal = envs.DOMAINS["nav2d"].sources[0]
    scores = []
    for action in ((50.0, 50.0), (1.0, 1.0)):
        env = TransformedEnv(envs.make("nav2d", **goal), BeliefTransform(library.likelihood()))
        env.set_seed(0)
        td = env.reset()
        td["action"] = torch.tensor(action)
        scores.append(env.step(td)["next", "transition_log_likelihood"])
    torch.testing.assert_close(scores[0], scores[1], rtol=0, atol=0)


@pytest.mark.parametrize("action", [[1.0, 1.0], [0.5, 0.5], [0.0, 0.0], [2.0, -1.0]])
def test_an_invalid_one_hot_action_is_refused(action):
    sig = TransitionSignal(4, 2, targets=("next_observation",), discrete=True)
    with pytest.raises(ValueError, match="one-hot"):
        sig.inputs(torch.zeros(1, 4), torch.tensor([action]))


def test_a_valid_one_hot_action_is_accepted():
    sig = TransitionSignal(4, 2, targets=("next_observation",), discrete=True)
    x = sig.inputs(torch.zeros(2, 4), torch.tensor([[0, 1], [1, 0]], dtype=torch.bool))
    assert x[:, 4:].tolist() == [[0.0, 1.0], [1.0, 0.0]]


def test_an_invalid_one_hot_action_in_the_env_is_refused():
    sig = TransitionSignal(4, 2, targets=("next_observation",), discrete=True)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    data = env.rollout(30).reshape(-1)
    from torchrl_bpr import GPTransitionLikelihood

    lik = GPTransitionLikelihood.from_datasets(sig, [data, data])
    env = TransformedEnv(GymEnv("CartPole-v1"), BeliefTransform(lik))
    td = env.reset()
    td["action"] = torch.tensor([True, True])
    with pytest.raises(ValueError, match="one-hot"):
        env.step(td)


# -- partial resets with carry_over ----------------------------------------------------------------
def test_a_partial_reset_without_the_belief_keeps_the_other_envs_carried_belief():
    transform = BeliefTransform(synthetic_likelihood("gp"), carry_over=True)
    env = TransformedEnv(SerialEnv(2, functools.partial(LinearGaussianEnv, MATRICES[1])), transform)
    td = env.reset()
    torch.manual_seed(0)
    for _ in range(3):
        td["action"] = torch.rand(2, 2) * 2 - 1
        td = env.step(td)["next"].clone()
    moved = td["belief"].clone()
    assert moved[1, 1] > 0.9
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    torch.testing.assert_close(transform._carried, moved, rtol=0, atol=0)


def test_an_incoming_belief_that_is_not_a_distribution_is_refused():
    env = TransformedEnv(LinearGaussianEnv(MATRICES[0]), BeliefTransform(synthetic_likelihood("gp")))
    td = env.reset()
    td["belief"] = torch.zeros(4, dtype=torch.float64)
    td["action"] = torch.zeros(2)
    with pytest.raises(ValueError, match="not a distribution"):
        env.step(td)


# -- a prior that rules out the true task ----------------------------------------------------------
def test_a_prior_that_rules_out_the_task_the_data_supports_warns_once():
    lik = ConstantLikelihood([0.0, -50.0])  # every step says task 0
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik, prior=torch.tensor([0.0, 1.0])))
    env.set_seed(0)
    with pytest.warns(UserWarning, match="ruled out the true task") as record:
        env.rollout(EXCLUSION_PATIENCE + 30)
    assert sum("ruled out the true task" in str(w.message) for w in record) == 1


def test_no_rule_out_warning_when_the_belief_follows_the_data():
    lik = ConstantLikelihood([0.0, -50.0])
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik, floor=0.0))
    env.set_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        env.rollout(EXCLUSION_PATIENCE + 30)  # task 1 underflows to 0, and the data agrees


# -- property tests of the update ------------------------------------------------------------------
EDGE = [0.0, -1.0, 1.0, -1e300, 1e300, float("-inf"), -1e6, 3.5]
log_lik_value = st.one_of(st.sampled_from(EDGE), st.floats(-1e3, 1e3))


def streams(max_steps=25):
    return st.integers(2, 5).flatmap(lambda n: st.lists(
        st.lists(log_lik_value, min_size=n, max_size=n), min_size=1, max_size=max_steps))


def run(stream, floor):
    n = len(stream[0])
    belief = torch.full((n,), 1.0 / n, dtype=torch.float64)
    out = []
    for row in stream:
        belief = bayes_update(belief, torch.tensor(row, dtype=torch.float64), floor=floor)
        out.append(belief)
    return out


def assert_distribution(belief):
    assert torch.isfinite(belief).all() and (belief >= 0).all(), belief
    assert abs(float(belief.sum()) - 1.0) < 1e-9, belief


@settings(max_examples=300, deadline=None, derandomize=True)
@given(streams(), st.sampled_from([0.0, DEFAULT_FLOOR, 0.01]))
def test_the_belief_stays_a_finite_distribution(stream, floor):
    for belief in run(stream, floor):
        assert_distribution(belief)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(streams())
def test_without_floor_the_belief_is_the_closed_form_product(stream):
    values = torch.tensor(stream, dtype=torch.float64)
    if not (values.abs() <= 1e3).all():
        return  # where defined: sums of huge or infinite terms have no finite product
    n = values.shape[1]
    product = torch.softmax(math.log(1.0 / n) + values.sum(0), -1)
    # Subnormal beliefs (below e^-708) keep fewer digits: relative, not bitwise, agreement.
    torch.testing.assert_close(run(stream, 0.0)[-1], product, atol=1e-9, rtol=1e-6)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(2, 5).flatmap(lambda n: st.tuples(
    st.lists(log_lik_value, min_size=n, max_size=n), st.integers(0, n - 1),
    st.lists(log_lik_value, min_size=n, max_size=n))))
def test_with_the_default_floor_the_belief_recovers_from_any_single_step(case):
    before, true_task, glitch = case
    n, margin = len(glitch), 1.0
    ordinary = [-margin] * n
    ordinary[true_task] = 0.0
    # However the belief stood and whatever one step said, ordinary evidence of `margin` nats a
    # step for the true task makes it the most probable within log(n / floor) / margin steps.
    bound = math.ceil(math.log(n / DEFAULT_FLOOR) / margin) + 2
    beliefs = run([before, glitch] + [ordinary] * bound, DEFAULT_FLOOR)
    for belief in beliefs:
        assert_distribution(belief)
    assert beliefs[-1].argmax() == true_task, beliefs[-1]
