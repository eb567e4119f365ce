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
from test_belief import MATRICES, ConstantLikelihood, synthetic_likelihood
from torchrl.envs import GymEnv, SerialEnv, Transform, TransformedEnv

from torchrl_bpr import BeliefTransform, PolicyLibrary, TransitionSignal, bayes_update, envs
from torchrl_bpr.belief import DEFAULT_EVIDENCE_CAP, EXCLUSION_PATIENCE
from torchrl_bpr.testing.synthetic import LinearGaussianEnv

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


def glitched_rollout(paper_rule: bool, steps: int = 40, glitch_step: int = 1,
                     library: PolicyLibrary | None = None):
    """The first step's reward is a glitch; the belief is carried over the target's episodes."""
    library = library or nav2d_library()
    source = 0
    kwargs = {"carry_over": True, **({"evidence_cap": None} if paper_rule else {})}
    env = TransformedEnv(envs.make("nav2d", **envs.get_domain("nav2d").sources[source]))
    env.append_transform(GlitchAt(glitch_step))
    env.append_transform(BeliefTransform(library.likelihood(), **kwargs))
    env.set_seed(0)
    policy = library.policies[source]
    with torch.no_grad():
        traj = env.rollout(steps, policy, break_when_any_done=False)
    return traj["next", "belief"], source


def test_one_outlier_reading_does_not_lock_the_belief_by_default():
    belief, source = glitched_rollout(paper_rule=False)
    assert torch.isfinite(belief).all()
    assert belief[0].argmax() != source  # the glitch favoured another task...
    # ...and the next ordinary steps of the true task bring it back for good.
    assert (belief[3:].argmax(-1) == source).all(), belief[:5]


def test_the_papers_exact_rule_stays_available_and_is_locked_by_the_outlier():
    # Under a Gaussian model (the paper's GP) the glitch costs every task ~1e60 nats, and the
    # differences between tasks rule the true one out; the committed library's Student's t
    # scoring costs it only logarithmically, which is part of why it was selected.
    gaussian = nav2d_library().refit_models("gp", {}, samples=200)
    belief, source = glitched_rollout(paper_rule=True, library=gaussian)
    assert belief[0, source] == 0  # the glitch ruled the true task out...
    assert (belief[:, source] == 0).all()  # ...for good: the reason the default has a cap


def test_default_evidence_cap_is_the_documented_one():
    transform = BeliefTransform(ConstantLikelihood([0.0, 0.0]))
    assert transform.evidence_cap == DEFAULT_EVIDENCE_CAP == 100.0 and transform.floor == 0


# -- the action the env applied ------------------------------------------------------------------
def test_an_out_of_range_action_is_scored_as_the_env_applies_it():
    library = nav2d_library()
    goal = envs.get_domain("nav2d").sources[0]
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


@functools.lru_cache(maxsize=None)
def cartpole_likelihood():
    from torchrl_bpr import GPTransitionLikelihood

    sig = TransitionSignal(4, 2, targets=("next_observation",), discrete=True)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    data = env.rollout(30).reshape(-1)
    return GPTransitionLikelihood.from_datasets(sig, [data, data])


@pytest.mark.parametrize("action", [torch.tensor(1), torch.tensor([1])])
def test_an_index_action_on_a_one_hot_env_is_refused(action):
    # CartPole's OneHot spec would apply an index 1 as action 0 while the likelihood scored 1.
    env = TransformedEnv(GymEnv("CartPole-v1"), BeliefTransform(cartpole_likelihood()))
    td = env.reset()
    td["action"] = action
    with pytest.raises(ValueError, match="the env takes one-hot actions of 2 entries"):
        env.step(td)
    td["action"] = torch.tensor([0, 1])  # the one-hot form is scored as applied
    assert env.step(td)["next", "belief"].isfinite().all()


def test_a_bool_action_on_a_continuous_env_is_refused():
    library = nav2d_library()
    env = TransformedEnv(envs.make("nav2d", **envs.get_domain("nav2d").sources[0]),
                         BeliefTransform(library.likelihood()))
    td = env.reset()
    td["action"] = torch.tensor([True, False])
    with pytest.raises(ValueError, match="floating-point tensor, got dtype torch.bool"):
        env.step(td)


@pytest.mark.parametrize("update_every", [1, 2])
def test_an_incoming_belief_with_a_negative_entry_is_refused(update_every):
    transform = BeliefTransform(synthetic_likelihood("gp"), update_every=update_every)
    env = TransformedEnv(LinearGaussianEnv(MATRICES[0]), transform)
    td = env.reset()
    td["belief"] = torch.tensor([0.75, 0.5, -0.5, 0.25], dtype=torch.float64)
    td["action"] = torch.zeros(2)
    with pytest.raises(ValueError, match="has a negative entry"):
        env.step(td)


# -- partial resets with carry_over ----------------------------------------------------------------
@pytest.mark.torchrl_batched_env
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
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik))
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


def run(stream, evidence_cap=DEFAULT_EVIDENCE_CAP, floor=0.0):
    n = len(stream[0])
    belief = torch.full((n,), 1.0 / n, dtype=torch.float64)
    out = []
    for row in stream:
        belief = bayes_update(belief, torch.tensor(row, dtype=torch.float64),
                              evidence_cap=evidence_cap, floor=floor)
        out.append(belief)
    return out


def assert_distribution(belief):
    assert torch.isfinite(belief).all() and (belief >= 0).all(), belief
    assert abs(float(belief.sum()) - 1.0) < 1e-9, belief


@settings(max_examples=300, deadline=None, derandomize=True)
@given(streams(), st.sampled_from([None, DEFAULT_EVIDENCE_CAP, 5.0]), st.sampled_from([0.0, 0.01]))
def test_the_belief_stays_a_finite_distribution(stream, evidence_cap, floor):
    for belief in run(stream, evidence_cap, floor):
        assert_distribution(belief)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(streams())
def test_without_cap_the_belief_is_the_closed_form_product(stream):
    values = torch.tensor(stream, dtype=torch.float64)
    n = values.shape[1]
    log_posteriors = torch.log_softmax(math.log(1.0 / n) + values.cumsum(0), -1)
    if not (values.abs() <= 1e3).all() or log_posteriors.min() < -700:
        # Where defined: huge or infinite terms have no finite product, and a belief below
        # e^-708 is a subnormal float64 that keeps only some of its digits.
        return
    torch.testing.assert_close(run(stream, None)[-1], log_posteriors[-1].exp(), atol=1e-12,
                               rtol=1e-9)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(2, 5).flatmap(lambda n: st.tuples(
    st.lists(log_lik_value, min_size=n, max_size=n), st.integers(0, n - 1),
    st.lists(log_lik_value, min_size=n, max_size=n))))
def test_with_the_default_cap_the_belief_recovers_from_any_single_step(case):
    before, true_task, glitch = case
    n, margin = len(glitch), 1.0
    ordinary = [-margin] * n
    ordinary[true_task] = 0.0
    # Whatever one step said (after another arbitrary one), each moved the true task at most
    # `cap` nats behind: ordinary evidence of `margin` nats a step makes it the most probable
    # again within 2 * cap / margin steps.
    bound = math.ceil(2 * DEFAULT_EVIDENCE_CAP / margin) + 1
    beliefs = run([before, glitch] + [ordinary] * bound)
    for belief in beliefs:
        assert_distribution(belief)
    assert beliefs[-1].argmax() == true_task, beliefs[-1]


# -- offline: the belief along a stored rollout ----------------------------------------------------
@pytest.mark.parametrize("update_every", [1, 3])
@pytest.mark.parametrize("carry_over", [False, True])
def test_the_offline_forward_reproduces_the_online_belief(update_every, carry_over):
    lik = synthetic_likelihood("gp")
    kwargs = dict(update_every=update_every, carry_over=carry_over)
    online = TransformedEnv(LinearGaussianEnv(MATRICES[2], noise_std=0.3, max_steps=7),
                            BeliefTransform(lik, **kwargs))
    online.set_seed(5)
    torch.manual_seed(0)
    traj = online.rollout(20, break_when_any_done=False)  # three episodes, auto-reset
    assert traj["next", "done"].sum() >= 2
    stored = traj.exclude("belief", ("next", "belief"), ("next", "transition_log_likelihood"),
                          *[k for k in traj.keys(True, True) if "pending" in str(k)
                            or "steps_since" in str(k)])
    offline = BeliefTransform(lik, **kwargs)(stored.clone())
    for key in ("belief", ("next", "belief"), ("next", "transition_log_likelihood")):
        # One batched call against one per step: the same numbers up to rounding.
        torch.testing.assert_close(offline[key], traj[key], rtol=1e-9, atol=1e-9)


def test_the_offline_forward_needs_a_time_dimension():
    with pytest.raises(ValueError, match="'time'"):
        BeliefTransform(synthetic_likelihood("gp"))(TensorDict(batch_size=[3]))
