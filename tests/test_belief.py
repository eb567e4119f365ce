from __future__ import annotations

import functools
import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    InitTracker,
    ObservationNorm,
    ParallelEnv,
    RewardScaling,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from torchrl_bpr import (
    BeliefConfig,
    BeliefTransform,
    BPRActorSelector,
    GPTransitionLikelihood,
    MLPTransitionLikelihood,
    TransformOrderWarning,
    TransitionLikelihood,
    TransitionSignal,
)
from torchrl_bpr.testing.synthetic import LinearGaussianEnv, linear_gaussian_transitions

MATRICES = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]]),
            0.5 * torch.eye(2)]
SIG = TransitionSignal(2, 2, targets=("next_observation",))


def random_actor(seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDictModule(lambda obs: torch.rand(obs.shape, generator=g) * 2 - 1,
                            in_keys=["observation"], out_keys=["action"])


@functools.lru_cache(maxsize=None)
def synthetic_likelihood(kind: str):
    data = [linear_gaussian_transitions(A, 300, seed=i) for i, A in enumerate(MATRICES)]
    if kind == "gp":
        return GPTransitionLikelihood.from_datasets(SIG, data, noise=0.01)
    return MLPTransitionLikelihood.from_datasets(SIG, data, num_cells=(32,), steps=600,
                                                 variance=0.01)


class ConstantLikelihood(TransitionLikelihood):
    """Returns fixed log-likelihoods: drives the Bayes step to its edge cases."""

    kind = "constant"

    def __init__(self, values):
        super().__init__(TransitionSignal(3, 1, targets=("reward",)))
        self.values = torch.as_tensor(values, dtype=torch.float64)

    num_tasks = property(lambda self: self.values.numel())
    _dtype = torch.float32

    def _log_likelihood_xy(self, x, y):
        return self.values.expand(x.shape[0], -1)

    def task_state(self, index):
        return {}

    def config(self):
        return {}

    def expand(self, model):
        raise NotImplementedError

    @classmethod
    def from_task_states(cls, signal, states, **config):
        raise NotImplementedError


@pytest.mark.parametrize("kind", ["gp", "mlp"])
@pytest.mark.parametrize("true_task", [0, 2])
def test_belief_concentrates_on_generating_task(kind, true_task):
    env = TransformedEnv(LinearGaussianEnv(MATRICES[true_task], noise_std=0.05),
                         BeliefTransform(synthetic_likelihood(kind)))
    env.set_seed(1)
    belief = env.rollout(5, random_actor())["next", "belief"]
    assert belief[-1, true_task] > 0.99, belief
    torch.testing.assert_close(belief.sum(-1), torch.ones(5, dtype=torch.float64))


def test_sequential_updates_equal_one_batched_product():
    lik = synthetic_likelihood("gp")
    env = TransformedEnv(LinearGaussianEnv(MATRICES[3], noise_std=0.3),
                         BeliefTransform(lik, evidence_cap=None))  # the paper's exact rule
    env.set_seed(3)
    traj = env.rollout(8, random_actor())
    log_lik = lik.log_likelihood(traj)  # [T, n], scored offline from the stored transitions
    torch.testing.assert_close(log_lik, traj["next", "transition_log_likelihood"])
    product = torch.softmax(torch.full((4,), 0.25, dtype=torch.float64).log() + log_lik.sum(0), -1)
    torch.testing.assert_close(traj["next", "belief"][-1], product, atol=1e-12, rtol=0)


def test_update_every_n0_steps():
    lik = synthetic_likelihood("gp")
    env = TransformedEnv(LinearGaussianEnv(MATRICES[3], noise_std=0.3, max_steps=7),
                         BeliefTransform(lik, update_every=3, evidence_cap=None))
    check_env_specs(env, seed=0)
    env.set_seed(3)
    traj = env.rollout(7, random_actor())
    belief, log_lik = traj["next", "belief"], traj["next", "transition_log_likelihood"]
    prior = torch.full((4,), 0.25, dtype=torch.float64)
    assert torch.equal(belief[0], prior) and torch.equal(belief[1], prior)
    after3 = torch.softmax(prior.log() + log_lik[:3].sum(0), -1)
    torch.testing.assert_close(belief[2], after3)
    assert torch.equal(belief[3], belief[2]) and torch.equal(belief[4], belief[2])
    # the episode ends at step 7: the partial block (step 7) is applied then.
    torch.testing.assert_close(belief[6], torch.softmax(prior.log() + log_lik.sum(0), -1))


@pytest.mark.parametrize(
    "values",
    [[-1e6, -1e6 + 3, -1e6], [-1e6, 0.0, -2e6], [-1e300, -1e300, -1e300],
     [float("-inf"), float("-inf"), float("-inf")], [float("-inf"), -5.0, float("-inf")]],
)
def test_belief_never_nan_and_sums_to_one(values):
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(ConstantLikelihood(values)))
    belief = env.rollout(20)["next", "belief"]
    assert torch.isfinite(belief).all()
    torch.testing.assert_close(belief.sum(-1), torch.ones(20, dtype=torch.float64))
    v = torch.tensor(values, dtype=torch.float64)
    if torch.isinf(v).all() or (v == v[0]).all():  # all equally (un)likely: nothing learned
        torch.testing.assert_close(belief[-1], torch.full((3,), 1 / 3, dtype=torch.float64))
    else:
        assert belief[-1].argmax() == v.argmax()


def test_floor_and_temperature():
    lik = ConstantLikelihood([0.0, -50.0])
    floored = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik, floor=0.02))
    assert floored.rollout(30)["next", "belief"][:, 1].min() >= 0.01 - 1e-12
    tempered = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik, temperature=0.01))
    b = tempered.rollout(1)["next", "belief"][0]
    torch.testing.assert_close(b, torch.softmax(torch.tensor([0.0, -0.5], dtype=torch.float64), -1))


def test_prior_is_used_and_validated():
    lik = ConstantLikelihood([0.0, 0.0])
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik, prior=torch.tensor([3.0, 1.0])))
    torch.testing.assert_close(env.reset()["belief"], torch.tensor([0.75, 0.25], dtype=torch.float64))
    with pytest.raises(ValueError, match="prior"):
        BeliefTransform(lik, prior=torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="prior"):
        BeliefTransform(lik, prior=torch.tensor([1.0, 1.0, 1.0]))


def nan_env(on_nonfinite):
    lik = GPTransitionLikelihood.from_datasets(
        SIG, [linear_gaussian_transitions(A, 30) for A in MATRICES[:2]])
    return TransformedEnv(LinearGaussianEnv(MATRICES[0]), BeliefTransform(lik, on_nonfinite=on_nonfinite))


def test_nan_observation_raises_by_name():
    env = nan_env("raise")
    td = env.reset()
    td["observation"][0] = float("nan")
    td["action"] = torch.zeros(2)
    with pytest.raises(ValueError, match="NaN or inf in the transition's observation"):
        env.step(td)


def test_nan_observation_skipped_with_warning():
    env = nan_env("skip")
    td = env.reset()
    td["observation"][1] = float("inf")
    td["action"] = torch.zeros(2)
    with pytest.warns(UserWarning, match="left unchanged"):
        out = env.step(td)
    assert torch.equal(out["next", "belief"], td["belief"])
    assert torch.equal(out["next", "transition_log_likelihood"], torch.zeros(2, dtype=torch.float64))


def test_dimension_mismatch_with_env_specs_is_named():
    lik = synthetic_likelihood("gp")  # built for 2-D observations and actions
    with pytest.raises(ValueError, match="observation_dim 2"):
        _ = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(lik)).observation_spec
    wrong_action = GPTransitionLikelihood.from_datasets(
        TransitionSignal(3, 2, targets=("reward",)),
        [linear_gaussian_transitions(torch.ones(3, 2), 10)])
    with pytest.raises(ValueError, match="action_dim 2"):
        _ = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(wrong_action)).input_spec


def test_step_without_reset_names_the_belief():
    env = TransformedEnv(LinearGaussianEnv(MATRICES[0]), BeliefTransform(synthetic_likelihood("gp")))
    td = env.reset().exclude("belief")
    td["action"] = torch.zeros(2)
    with pytest.raises(KeyError, match="belief"):
        env.step(td)


# -- torchrl integration ---------------------------------------------------------------------
def pendulum_likelihood():
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    data = env.rollout(60).reshape(-1)
    sig = TransitionSignal(3, 1, targets=("reward", "next_observation"))
    return GPTransitionLikelihood.from_datasets(sig, [data[:30], data[30:]])


def make_pendulum():
    return GymEnv("Pendulum-v1")


def make_pendulum_with_belief(likelihood):
    return TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(likelihood))


def test_check_env_specs_single_env():
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(pendulum_likelihood()))
    check_env_specs(env, seed=0)
    assert "belief" in env.full_state_spec.keys()
    assert "belief" in env.observation_spec.keys()


@pytest.mark.slow
@pytest.mark.torchrl_batched_env
def test_parallel_env_inside_outside_and_serial_agree():
    lik = pendulum_likelihood()
    outside = TransformedEnv(ParallelEnv(2, make_pendulum), BeliefTransform(lik))
    inside = ParallelEnv(2, functools.partial(make_pendulum_with_belief, lik))
    serial = TransformedEnv(SerialEnv(2, make_pendulum), BeliefTransform(lik))
    beliefs = []
    try:
        for env in (outside, inside, serial):
            check_env_specs(env, seed=0)
            env.set_seed(7)
            torch.manual_seed(0)
            actions = torch.rand(10, 2, 1) * 4 - 2
            td = env.reset()
            traj = []
            for t in range(10):
                td["action"] = actions[t]
                td = env.step(td)
                traj.append(td["next", "belief"])
                td = td["next"].clone()
            beliefs.append(torch.stack(traj))
    finally:
        for env in (outside, inside, serial):
            if not env.is_closed:
                env.close()
    torch.testing.assert_close(beliefs[0], beliefs[2], atol=1e-9, rtol=0)
    torch.testing.assert_close(beliefs[1], beliefs[2], atol=1e-9, rtol=0)
    assert not torch.allclose(beliefs[2][-1], beliefs[2][0])  # the belief moved


@pytest.mark.torchrl_batched_env
def test_collector_auto_resets_restore_the_prior():
    lik = synthetic_likelihood("gp")
    env = TransformedEnv(SerialEnv(2, functools.partial(LinearGaussianEnv, MATRICES[1],
                                                        max_steps=6)), BeliefTransform(lik))
    actor = BPRActorSelector([random_actor(i) for i in range(4)])
    collector = Collector(env, actor, frames_per_batch=40, total_frames=40,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    starts = batch["step_count"].squeeze(-1) == 0
    prior = torch.full((4,), 0.25, dtype=torch.float64)
    assert starts.sum() >= 6
    assert torch.equal(batch["belief"][starts], prior.expand(int(starts.sum()), 4))
    # within an episode the belief has moved on to the true task
    assert (batch["next", "belief"][batch["step_count"].squeeze(-1) == 5][:, 1] > 0.99).all()


@pytest.mark.torchrl_batched_env
def test_partial_reset_keeps_other_envs_belief():
    lik = synthetic_likelihood("gp")
    env = TransformedEnv(SerialEnv(2, functools.partial(LinearGaussianEnv, MATRICES[0])),
                         BeliefTransform(lik))
    td = env.reset()
    td["action"] = torch.rand(2, 2)
    td = env.step(td)["next"].clone()
    moved = td["belief"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert torch.equal(td["belief"][0], torch.full((4,), 0.25, dtype=torch.float64))
    assert torch.equal(td["belief"][1], moved[1])


@pytest.mark.torchrl_batched_env
def test_carry_over_keeps_the_belief_across_collector_auto_resets():
    lik = synthetic_likelihood("gp")
    transform = BeliefTransform(lik, carry_over=True)
    env = TransformedEnv(SerialEnv(2, functools.partial(LinearGaussianEnv, MATRICES[1],
                                                        max_steps=6)), transform)
    collector = Collector(env, BPRActorSelector([random_actor(i) for i in range(4)]),
                          frames_per_batch=40, total_frames=40,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    steps = batch["step_count"].squeeze(-1)
    for env_index in range(2):
        starts = (steps[env_index] == 0).nonzero().reshape(-1)[1:]  # later episodes' first steps
        assert len(starts) >= 2
        for t in starts.tolist():
            assert torch.equal(batch["belief"][env_index, t], batch["next", "belief"][env_index, t - 1])
    transform.forget()
    assert torch.equal(env.reset()["belief"], torch.full((2, 4), 0.25, dtype=torch.float64))


# -- the step's fused checks and the Bayes step's op count ----------------------------------------
def reference_bayes(belief, log_likelihood, evidence_cap, floor=0.0, temperature=1.0):
    """The update as written before its ops were cut (the rule every stored result was made with)."""
    if evidence_cap is not None:
        top = log_likelihood.amax(-1, keepdim=True)
        capped = (log_likelihood - top).clamp_(min=-evidence_cap)
        log_likelihood = torch.where(torch.isfinite(top), capped, log_likelihood)
    log_belief = belief.log()
    logits = log_belief + (log_likelihood if temperature == 1 else temperature * log_likelihood)
    impossible = logits.amax(-1, keepdim=True) == float("-inf")
    posterior = torch.softmax(torch.where(impossible, log_belief, logits), dim=-1)
    if floor > 0:
        posterior = (1 - floor) * posterior + floor / posterior.shape[-1]
    return posterior


@pytest.mark.parametrize("evidence_cap", [100.0, 5.0, None])
@pytest.mark.parametrize("temperature", [1.0, 0.3])
def test_bayes_update_is_the_reference_rule_bit_for_bit(evidence_cap, temperature):
    from torchrl_bpr import bayes_update

    g = torch.Generator().manual_seed(0)
    B, n = 4000, 5
    belief = torch.softmax(torch.randn(B, n, dtype=torch.float64, generator=g) * 5, -1)
    belief[torch.rand(B, n, generator=g) < 0.2] = 0  # ruled-out tasks, and some all-zero rows
    scale = torch.tensor([1.0, 100.0, 1e4, 1e30], dtype=torch.float64)
    ll = torch.randn(B, n, dtype=torch.float64, generator=g) * scale[torch.randint(0, 4, (B, 1),
                                                                                   generator=g)]
    ll[torch.rand(B, n, generator=g) < 0.2] = float("-inf")
    ll[torch.rand(B, generator=g) < 0.1] = float("-inf")  # rows without evidence
    ll[torch.rand(B, generator=g) < 0.02, 0] = float("nan")
    ll[torch.rand(B, generator=g) < 0.02, 1] = float("inf")
    for floor in (0.0, 0.01):
        new = bayes_update(belief, ll, evidence_cap=evidence_cap, floor=floor,
                           temperature=temperature)
        old = reference_bayes(belief, ll.clone(), evidence_cap, floor, temperature)
        assert torch.equal(new.isnan(), old.isnan())
        assert torch.equal(new.nan_to_num(), old.nan_to_num())


def pendulum_constant_env(values, **kwargs):
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(ConstantLikelihood(values), **kwargs))
    env.set_seed(0)
    return env


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_nan_or_plus_inf_likelihood_is_refused(bad):
    env = pendulum_constant_env([bad, 0.0])
    td = env.reset()
    td["action"] = torch.zeros(1)
    with pytest.raises(ValueError, match="returned NaN or \\+inf"):
        env.step(td)


def test_a_nan_observation_is_named_when_the_likelihood_ignores_it():
    # The likelihood's numbers stay finite: the step's one check still looks at the inputs.
    env = pendulum_constant_env([0.0, -1.0])
    td = env.reset()
    td["observation"][2] = float("nan")
    td["action"] = torch.zeros(1)
    with pytest.raises(ValueError, match="NaN or inf in the transition's observation"):
        env.step(td)
    td = env.reset()
    td["action"] = torch.full((1,), float("nan"))  # (an inf action is clipped into the box)
    with pytest.raises(ValueError, match="NaN or inf in the transition's action"):
        env.step(td)


def test_no_evidence_keeps_the_belief_and_huge_finite_inputs_are_scored():
    env = pendulum_constant_env([float("-inf"), float("-inf")], prior=torch.tensor([0.3, 0.7]))
    td = env.reset()
    td["action"] = torch.zeros(1)
    out = env.step(td)["next"]
    torch.testing.assert_close(out["belief"], torch.tensor([0.3, 0.7], dtype=torch.float64))
    # Inputs whose sum overflows but are all finite are no error (the check's slow path).
    td = env.reset()
    td["observation"] = torch.full((3,), 3e38)
    td["action"] = torch.zeros(1)
    assert torch.isfinite(env.step(td)["next", "belief"]).all()


def _norm(**kwargs):
    return ObservationNorm(loc=torch.tensor([0.5, -0.5, 0.0]), scale=torch.tensor(2.0),
                           in_keys=["observation"], **kwargs)


@pytest.mark.parametrize("make, order, key", [
    (lambda: RewardScaling(loc=0.0, scale=2.0), "before", "reward"),
    (_norm, "before", "observation"),
    # the observation at t is read from the root tensordict, after every transform
    (_norm, "after", "observation"),
], ids=["reward-scaling-before", "observation-norm-before", "observation-norm-after"])
def test_a_transform_that_changes_what_the_belief_scores_warns_once(make, order, key,
                                                                   monkeypatch):
    belief = BeliefTransform(ConstantLikelihood([0.0, -1.0]))
    checks = []
    check = belief._check_order
    monkeypatch.setattr(belief, "_check_order", lambda: checks.append(1) or check())
    chain = [make(), belief] if order == "before" else [belief, make()]
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*chain))
    name = type(chain[0 if order == "before" else 1]).__name__
    with pytest.warns(TransformOrderWarning,
                      match=f"{name} {order} it in the env's transforms changes '{key}'.*"
                            "Put the BeliefTransform first") as record:
        env.rollout(2)
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", TransformOrderWarning)
        before = len(checks)
        env.append_transform(StepCounter())  # the specs are rebuilt: the chain checked again
        env.rollout(2)
        assert len(checks) > before


def test_a_transform_inserted_before_the_belief_later_warns():
    env = TransformedEnv(GymEnv("Pendulum-v1"), BeliefTransform(ConstantLikelihood([0.0, -1.0])))
    env.rollout(2)
    env.insert_transform(0, RewardScaling(loc=1.0, scale=1.0))
    with pytest.warns(TransformOrderWarning, match="RewardScaling before it.*'reward'"):
        env.rollout(2)
    # an inner TransformedEnv kept as the base env is before the belief too
    inner = TransformedEnv(GymEnv("Pendulum-v1"), RewardScaling(loc=1.0, scale=1.0))
    with pytest.warns(TransformOrderWarning, match="RewardScaling before it.*'reward'"):
        TransformedEnv(inner, BeliefTransform(ConstantLikelihood([0.0, -1.0])),
                       auto_unwrap=False).rollout(2)


@pytest.mark.parametrize("chain", [
    lambda b: [StepCounter(), RewardSum(), InitTracker(), b],  # keys of their own
    lambda b: [DoubleToFloat(), b],  # a cast keeps the values
    lambda b: [b, RewardScaling(loc=0.0, scale=2.0)],  # the reward is read before it
    lambda b: [_norm(out_keys=["observation_norm"]), b, _norm(out_keys=["obs_after"])],
], ids=["counters-before", "cast-before", "reward-scaling-after", "norm-to-own-key"])
def test_transforms_that_leave_the_scored_keys_alone_do_not_warn(chain):
    belief = BeliefTransform(ConstantLikelihood([0.0, -1.0]))
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*chain(belief)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", TransformOrderWarning)
        td = env.rollout(3)
    assert td["next", "belief"].shape == (3, 2)


def test_a_reward_transform_does_not_warn_when_the_signal_ignores_the_reward():
    belief = BeliefTransform(synthetic_likelihood("gp"))  # scores the next observation only
    env = TransformedEnv(LinearGaussianEnv(MATRICES[0]),
                         Compose(RewardScaling(loc=0.0, scale=2.0), belief))
    with warnings.catch_warnings():
        warnings.simplefilter("error", TransformOrderWarning)
        env.rollout(2, random_actor())


def test_where_a_transform_sits_decides_what_the_belief_scores():
    """What the warning rests on, on the built-in nav2d library (a GP of the reward given the
    observation and action): a reward scaled before the belief changes it, after it does not;
    an observation normalised after it changes it too (the observation at t is read after
    every transform)."""
    from torchrl.envs.utils import step_mdp

    import torchrl_bpr as bpr

    library = bpr.zoo.load("nav2d")

    def beliefs(before=(), after=()):
        belief = BeliefTransform(library.likelihood())
        env = TransformedEnv(bpr.envs.make("nav2d", goal=(10.5, 10.0), seed=0),
                             Compose(*before, belief, *after))
        actions = torch.rand(8, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
        td, out = env.reset(), []
        for action in actions:
            td["action"] = action
            td = env.step(td)
            out.append(td["next", "belief"])
            td = step_mdp(td)
        return torch.stack(out)

    def norm():
        return ObservationNorm(loc=torch.tensor([1.0, -2.0]), scale=torch.tensor(0.5),
                               in_keys=["observation"])

    plain = beliefs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TransformOrderWarning)
        assert (beliefs(before=[RewardScaling(0.0, 2.0)]) - plain).abs().max() > 0.1
        assert (beliefs(after=[norm()]) - plain).abs().max() > 1e-4
    assert torch.equal(beliefs(after=[RewardScaling(0.0, 2.0)]), plain)


# -- BeliefConfig: the belief's settings --------------------------------------------------------
@pytest.mark.parametrize("settings, message", [
    ({"update_every": 0}, "update_every must be a positive integer"),
    ({"update_every": 1.5}, "update_every must be a positive integer"),
    ({"evidence_cap": 0.0}, "evidence_cap must be positive or None"),
    ({"floor": 1.0}, r"floor must be in \[0, 1\)"),
    ({"floor": -0.1}, r"floor must be in \[0, 1\)"),
    ({"temperature": 0.0}, "temperature must be positive"),
    ({"temperature": float("nan")}, "temperature must be positive"),
    ({"on_nonfinite": "ignore"}, "on_nonfinite must be 'raise' or 'skip'"),
    ({"prior": [0.5, -0.5]}, "prior must be non-negative finite numbers"),
    ({"prior": [0.0, 0.0]}, "prior must be non-negative finite numbers"),
    ({"prior": [float("nan"), 1.0]}, "prior must be non-negative finite numbers"),
    ({"prior": []}, "prior must be non-negative finite numbers"),
    ({"prior": "0.5"}, "prior must be a sequence of numbers"),
    ({"prior": torch.ones(2, 2)}, "prior must be a 1-D tensor"),
])
def test_belief_config_refuses_settings_out_of_range(settings, message):
    with pytest.raises(ValueError, match=message):
        BeliefConfig(**settings)


def test_belief_config_round_trips_through_json():
    import json

    config = BeliefConfig(prior=torch.tensor([3.0, 1.0]), update_every=2, temperature=0.5,
                          evidence_cap=None, floor=1e-6, on_nonfinite="skip")
    assert config.prior == (3.0, 1.0) and isinstance(config.update_every, int)
    record = json.loads(json.dumps(config.to_dict(), allow_nan=False))
    assert record == {"prior": [3.0, 1.0], "update_every": 2, "temperature": 0.5,
                      "evidence_cap": None, "floor": 1e-6, "on_nonfinite": "skip"}
    assert BeliefConfig.from_dict(record) == config
    assert BeliefConfig.from_dict({}) == BeliefConfig()
    assert BeliefConfig().evidence_cap == 100.0 and BeliefConfig().prior is None
    with pytest.raises(ValueError, match=r"unknown BeliefConfig keys \['flor'\]"):
        BeliefConfig.from_dict({"flor": 0.1})


@pytest.mark.parametrize("settings", [
    {},
    {"evidence_cap": None, "floor": 1e-3},
    {"prior": [0.1, 0.2, 0.3, 0.4], "temperature": 0.7},
    {"update_every": 3, "evidence_cap": 5.0},
])
def test_belief_transform_with_a_config_is_the_transform_with_keywords_bit_for_bit(settings):
    lik = synthetic_likelihood("gp")

    def rollout(transform):
        env = TransformedEnv(LinearGaussianEnv(MATRICES[1], noise_std=0.3, max_steps=7),
                             transform)
        env.set_seed(5)
        return env.rollout(7, random_actor())

    by_keywords = BeliefTransform(lik, **settings)
    by_config = BeliefTransform(lik, config=BeliefConfig(**settings))
    assert by_keywords.config == by_config.config == BeliefConfig(**settings)
    assert torch.equal(by_keywords.prior, by_config.prior)
    online = [rollout(t) for t in (by_keywords, by_config)]
    for key in (("next", "belief"), ("next", "transition_log_likelihood")):
        assert torch.equal(online[0][key], online[1][key])
    offline = [BeliefTransform(lik, **settings)(online[0].clone()),
               BeliefTransform(lik, config=BeliefConfig(**settings))(online[0].clone())]
    assert torch.equal(offline[0]["next", "belief"], offline[1]["next", "belief"])


def test_belief_transform_takes_a_config_or_keywords_not_both():
    lik = synthetic_likelihood("gp")
    with pytest.raises(TypeError, match="not both"):
        BeliefTransform(lik, config=BeliefConfig(floor=0.1), update_every=2)
    with pytest.raises(TypeError, match=r"unknown keyword arguments \['flor'\]"):
        BeliefTransform(lik, flor=0.1)
    with pytest.raises(TypeError, match="must be a BeliefConfig"):
        BeliefTransform(lik, config={"floor": 0.1})


def test_belief_selector_builds_its_transform_from_the_config():
    from torchrl_bpr.baselines import BeliefSelector
    from torchrl_bpr.testing.toy import toy_library

    library = toy_library(samples=20)
    config = BeliefConfig(evidence_cap=None, floor=1e-3, update_every=2)
    by_config = BeliefSelector(library, belief=config)
    by_keywords = BeliefSelector(library, evidence_cap=None, floor=1e-3, update_every=2,
                                 dtype=torch.float32)
    assert by_config.belief_config == by_keywords.belief_config == config
    for sel, dtype in ((by_config, torch.float64), (by_keywords, torch.float32)):
        transform = sel.make_transform()
        assert transform.config == config and transform.carry_over
        assert transform.prior.dtype == dtype
    assert BeliefSelector(library).belief_config == BeliefConfig()
    with pytest.raises(TypeError, match="not both"):
        BeliefSelector(library, belief=config, floor=0.1)
    with pytest.raises(TypeError, match=r"unknown keyword arguments \['carry_over'\]"):
        BeliefSelector(library, carry_over=False)

