"""The MLP likelihood's heteroscedastic networks and ensembles (``variance="heteroscedastic"``,
``ensemble=E``): fit, batched evaluation, states, settings."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch.nn import functional as F

from torchrl_bpr import PolicyLibrary, make_policy
from torchrl_bpr.likelihoods import MLPConfig, MLPTransitionLikelihood, TransitionSignal, fit_mlp
from torchrl_bpr.testing.synthetic import linear_gaussian_transitions

SIG = TransitionSignal(2, 2, targets=("reward", "next_observation"))
MATRICES = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]])]
SMALL = dict(num_cells=(16, 16), steps=40)


def datasets(n=120):
    return [linear_gaussian_transitions(A, n, seed=i) for i, A in enumerate(MATRICES)]


def probe():
    return linear_gaussian_transitions(MATRICES[1], 11, seed=77)


def member_moments(state, e, members, hetero, x):
    """Member e's mean and variance of y from its task state alone, by ``F.linear``, float64."""
    pick = (lambda t: t[e]) if members > 1 else (lambda t: t)
    h = ((x - state["x_mean"]) / state["x_std"]).double()
    layers = list(zip(state["weights"], state["biases"]))
    for i, (w, b) in enumerate(layers):
        h = F.linear(h, pick(w).double(), pick(b).double())
        if i < len(layers) - 1:
            h = torch.relu(h)
    y_std, y_mean = state["y_std"].double(), state["y_mean"].double()
    d = y_std.numel()
    mean = h[:, :d] * y_std + y_mean
    if not hetero:
        return mean, pick(state["variance"]).double().expand_as(mean)
    low, high = pick(state["logvar_min"]).double(), pick(state["logvar_max"]).double()
    logvar = high - F.softplus(high - h[:, d:])
    logvar = low + F.softplus(logvar - low)
    return mean, logvar.exp() * y_std**2


# -- the heteroscedastic fit ---------------------------------------------------------------------
def _noisy_identity(n, seed):
    """y = s + noise of std 0.05 where s < 0 and 0.5 where s > 0 (the action is irrelevant)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g) * 4 - 2
    std = torch.where(x[:, :1] < 0, 0.05, 0.5)
    return x, x[:, :1] + std * torch.randn(n, 1, generator=g), std


@pytest.mark.slow
def test_heteroscedastic_variance_tracks_input_dependent_noise():
    sig = TransitionSignal(1, 1, targets=("reward",))
    x, y, _ = _noisy_identity(1000, seed=0)
    x_test, y_test, std_test = _noisy_identity(1000, seed=1)
    kw = dict(num_cells=(32,), steps=1000, lr=3e-3)
    het = MLPTransitionLikelihood(sig, [fit_mlp(x, y, variance="heteroscedastic", **kw)],
                                  variance="heteroscedastic", **kw)
    _, var = het.predict_moments(x_test)
    for region in (x_test[:, 0] < -0.25, x_test[:, 0] > 0.25):  # off the step at s = 0
        ratio = var[0, region, 0] / std_test[region, 0].square()
        # measured: median 0.86 and 0.96, region means 1.38 and 0.97
        assert 0.5 < ratio.median().item() < 2
        assert 0.5 < (var[0, region, 0].mean() / std_test[region, 0].square().mean()).item() < 2
    held_out = het.log_likelihood_xy(x_test, y_test).mean().item()
    for variance in (0.1, "learned"):
        homo = MLPTransitionLikelihood(sig, [fit_mlp(x, y, variance=variance, **kw)],
                                       variance=variance, **kw)
        # measured: 0.28 against -0.44 (0.1) and -0.43 (learned)
        assert held_out > homo.log_likelihood_xy(x_test, y_test).mean().item() + 0.3


def test_heteroscedastic_bounds_fixed_or_learned_and_start_at_unit_variance():
    x = torch.randn(200, 3)
    y = x[:, :2] + 0.1 * torch.randn(200, 2)
    fixed = fit_mlp(x, y, num_cells=(8,), steps=30, variance="heteroscedastic",
                    logvar_bounds=(-6.0, 1.0), learn_logvar_bounds=False)
    assert torch.equal(fixed["logvar_min"], torch.full((2,), -6.0))
    assert torch.equal(fixed["logvar_max"], torch.full((2,), 1.0))
    learned = fit_mlp(x, y, num_cells=(8,), steps=30, variance="heteroscedastic")
    assert not torch.equal(learned["logvar_max"], torch.full((2,), 0.5))
    # Before any update the log-variance outputs' biases give log-variance 0 (standardised).
    start = fit_mlp(x, y, num_cells=(8,), steps=0, variance="heteroscedastic")
    low, high, raw = start["logvar_min"], start["logvar_max"], start["biases"][-1][2:]
    logvar = low + F.softplus(high - F.softplus(high - raw) - low)
    torch.testing.assert_close(logvar, torch.zeros(2), atol=1e-6, rtol=0)


# -- batched evaluation ---------------------------------------------------------------------------
CONFIGS = [
    dict(variance="heteroscedastic"),
    dict(ensemble=3),
    dict(variance="learned", ensemble=2),
    dict(variance="heteroscedastic", ensemble=3),
    dict(ensemble=2, huber_delta=1.0),
]


@pytest.mark.parametrize("settings", CONFIGS, ids=str)
def test_each_task_scores_as_if_alone(settings):
    """A task's numbers do not depend on how many tasks the library holds."""
    lik = MLPTransitionLikelihood.from_datasets(SIG, datasets(), **SMALL, **settings)
    td = probe()
    together = lik.log_likelihood(td)
    assert together.shape == (11, 3) and together.dtype == torch.float64
    mean, var = lik.predict_moments(torch.ones(5, SIG.input_dim))
    assert mean.shape == var.shape == (3, 5, SIG.target_dim)
    for j in range(3):
        alone = MLPTransitionLikelihood(SIG, [lik.task_state(j)], config=lik.config())
        torch.testing.assert_close(together[:, j:j + 1], alone.log_likelihood(td),
                                   atol=1e-5, rtol=1e-6)
        m, v = alone.predict_moments(torch.ones(5, SIG.input_dim))
        torch.testing.assert_close(mean[j:j + 1], m, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(var[j:j + 1], v, atol=1e-6, rtol=1e-6)
    # expanding later appends the task's members and leaves the others' numbers bit for bit
    first = MLPTransitionLikelihood(SIG, [lik.task_state(0)], config=lik.config())
    before = first.log_likelihood(td)
    first.expand(lik.task_state(1)).expand(datasets()[2])
    assert torch.equal(first.log_likelihood(td)[:, :1], before)


@pytest.mark.parametrize("hetero", [False, True])
def test_ensemble_is_the_moment_matched_mixture_of_its_members(hetero):
    settings = dict(variance="heteroscedastic" if hetero else "learned", ensemble=3)
    lik = MLPTransitionLikelihood.from_datasets(SIG, datasets(), **SMALL, **settings)
    td = probe()
    x, y = lik.transition_xy(td["observation"], td["action"], td["next", "reward"],
                             td["next", "observation"])
    mean, var = lik.predict_moments(x)
    ll = lik.log_likelihood_xy(x, y)
    for j in range(3):
        state = lik.task_state(j)
        members = [member_moments(state, e, 3, hetero, x) for e in range(3)]
        m = sum(mu for mu, _ in members) / 3
        v = sum(var_e + mu**2 for mu, var_e in members) / 3 - m**2  # the definition
        torch.testing.assert_close(mean[j].double(), m, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(var[j].double(), v, atol=1e-5, rtol=1e-4)
        expected = torch.distributions.Normal(m, v.sqrt()).log_prob(y.double()).sum(-1)
        torch.testing.assert_close(ll[:, j], expected, atol=1e-4, rtol=1e-5)
        assert not torch.allclose(members[0][0], members[1][0])  # the members differ


@pytest.mark.parametrize("variance", [0.1, "heteroscedastic"])
def test_ensemble_members_are_the_single_fits_of_seeds_seed_plus_e(variance):
    x, y = SIG.split(datasets()[0])
    kw = dict(num_cells=(8,), steps=25, variance=variance, seed=4)
    ensemble = fit_mlp(x, y, ensemble=3, **kw)
    for e in range(3):
        single = fit_mlp(x, y, **{**kw, "seed": 4 + e})
        for k, v in single.items():
            got = ensemble[k]
            if isinstance(v, list):
                assert all(torch.equal(a[e], b) for a, b in zip(got, v)), k
            else:
                assert torch.equal(got[e] if got.ndim == 2 else got, v), k


@pytest.mark.parametrize("variance", [0.1, "learned", "heteroscedastic"])
def test_ensemble_of_identical_members_and_ensemble_of_one_are_the_plain_model(variance):
    plain = MLPTransitionLikelihood.from_datasets(SIG, datasets(), **SMALL, variance=variance)
    td = probe()
    states = [plain.task_state(j) for j in range(3)]
    copies = [{k: [torch.stack([t] * 3) for t in v] if isinstance(v, list)
               else torch.stack([v] * 3) if k in ("variance", "logvar_min", "logvar_max") else v
               for k, v in s.items()} for s in states]
    tripled = MLPTransitionLikelihood(SIG, copies, **SMALL, variance=variance, ensemble=3)
    torch.testing.assert_close(tripled.log_likelihood(td), plain.log_likelihood(td),
                               atol=1e-5, rtol=1e-6)
    x = torch.randn(4, SIG.input_dim)
    torch.testing.assert_close(tripled.predict_moments(x), plain.predict_moments(x),
                               atol=1e-6, rtol=1e-6)
    assert plain.config() == MLPConfig(**SMALL, variance=variance, ensemble=1)


def test_single_network_states_keep_their_layout():
    """ensemble=1 with a fixed or learned variance: the state of the paper's model, unchanged."""
    lik = MLPTransitionLikelihood.from_datasets(SIG, datasets()[:1], **SMALL, ensemble=1)
    state = lik.task_state(0)
    assert list(state) == ["weights", "biases", "x_mean", "x_std", "y_mean", "y_std", "variance"]
    assert [tuple(w.shape) for w in state["weights"]] == [(16, 4), (16, 16), (3, 16)]
    assert tuple(state["variance"].shape) == (3,)


# -- settings and states ---------------------------------------------------------------------------
@pytest.mark.parametrize("bad, match", [
    (dict(ensemble=0), r"ensemble \(networks per task\) must be an integer >= 1, got 0"),
    (dict(ensemble=2.5), "ensemble"),
    (dict(ensemble="3"), "ensemble"),
    (dict(variance="heteroscedastic", df=3.0), r"heteroscedastic.*Student's t \(df\)"),
    (dict(variance="heteroscedastic", huber_delta=1.0), "heteroscedastic.*huber_delta"),
    (dict(ensemble=3, df=3.0), "moment-matched Gaussian.*ensemble=1"),
    (dict(variance="noisy"), "'learned' or 'heteroscedastic'"),
    (dict(logvar_bounds=(1.0, -1.0)), "logvar_bounds.*min < max"),
    (dict(logvar_bounds=(-1.0,)), "logvar_bounds"),
])
def test_config_refuses_bad_noise_settings(bad, match):
    with pytest.raises(ValueError, match=match):
        MLPConfig(**bad)


def test_fit_refuses_heteroscedastic_huber_and_bad_ensembles():
    x, y = torch.randn(20, 2), torch.randn(20, 1)
    with pytest.raises(ValueError, match="huber_delta"):
        fit_mlp(x, y, steps=1, variance="heteroscedastic", huber_delta=1.0)
    with pytest.raises(ValueError, match="ensemble"):
        fit_mlp(x, y, steps=1, ensemble=0)


def test_new_settings_round_trip_through_json():
    config = MLPConfig(variance="heteroscedastic", ensemble=5, logvar_bounds=[-8, 1],
                       learn_logvar_bounds=False, num_cells=[32])
    data = json.loads(json.dumps(config.to_dict()))
    assert data["logvar_bounds"] == [-8.0, 1.0] and data["ensemble"] == 5
    assert MLPConfig.from_dict(data) == config and config.logvar_bounds == (-8.0, 1.0)
    # manifests written before these settings existed hold none of them
    old = {k: v for k, v in MLPConfig().to_dict().items()
           if k not in ("ensemble", "logvar_bounds", "learn_logvar_bounds")}
    assert MLPConfig.from_dict(old) == MLPConfig()


def test_a_state_of_another_config_is_refused():
    data = datasets()[:1]
    states = {name: MLPTransitionLikelihood.from_datasets(SIG, data, **SMALL, **kw).task_state(0)
              for name, kw in [("fixed", {}), ("hetero", dict(variance="heteroscedastic")),
                               ("ens3", dict(ensemble=3)),
                               ("hetero3", dict(variance="heteroscedastic", ensemble=3))]}

    def load(name, **settings):
        return MLPTransitionLikelihood(SIG, [states[name]], **SMALL, **settings)

    with pytest.raises(ValueError, match="state is of a heteroscedastic network"):
        load("hetero")
    with pytest.raises(ValueError, match="state is of a heteroscedastic network"):
        load("hetero3", ensemble=3)
    with pytest.raises(ValueError, match="fixed or learned variance.*heteroscedastic"):
        load("fixed", variance="heteroscedastic")
    with pytest.raises(ValueError, match=r"one network: \[out, in\] per layer"):
        load("ens3")
    with pytest.raises(ValueError, match=r"ensemble=3: \[3, out, in\] per layer"):
        load("fixed", ensemble=3)
    with pytest.raises(ValueError, match=r"ensemble=2: \[2, out, in\].*needs \[\(2, 16, 4\)"):
        load("ens3", ensemble=2)
    bad_variance = {**states["ens3"], "variance": states["ens3"]["variance"][:2]}
    with pytest.raises(ValueError, match=r"variance has shape \(2, 3\); ensemble=3 needs \(3, 3\)"):
        MLPTransitionLikelihood(SIG, [bad_variance], **SMALL, ensemble=3)
    without_bounds = {k: v for k, v in states["hetero"].items() if k != "logvar_min"}
    with pytest.raises(KeyError, match="logvar_min"):
        MLPTransitionLikelihood(SIG, [without_bounds], **SMALL, variance="heteroscedastic")
    # each loads under its own config
    assert load("hetero3", variance="heteroscedastic", ensemble=3).num_tasks == 1


# -- the library --------------------------------------------------------------------------------
def test_heteroscedastic_ensemble_library_round_trip(tmp_path):
    policy_config = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2,
                     "low": [-1.0, -1.0], "high": [1.0, 1.0], "num_cells": [8]}
    settings = {"variance": "heteroscedastic", "ensemble": 3, "num_cells": [16], "steps": 20}
    lib = PolicyLibrary(SIG, likelihood="mlp", likelihood_config=settings, domain="synthetic")
    for j in range(2):
        lib.expand(f"task{j}", {}, make_policy(policy_config), policy_config,
                   linear_gaussian_transitions(MATRICES[j], 60, seed=j))
    td = probe()
    ll = lib.likelihood().log_likelihood(td)
    assert ll.shape == (11, 2) and torch.isfinite(ll).all()
    lib.save(tmp_path / "lib")
    loaded = PolicyLibrary.load(tmp_path / "lib")
    assert loaded.likelihood_config == MLPConfig(**settings)
    assert torch.equal(loaded.likelihood().log_likelihood(td), ll)
    state, again = lib.likelihood().task_state(1), loaded.likelihood().task_state(1)
    assert set(state) == set(again)
    for k, v in state.items():
        assert all(map(torch.equal, v, again[k])) if isinstance(v, list) else torch.equal(v, again[k])
    assert tuple(again["weights"][0].shape) == (3, 16, 4)
    assert tuple(again["logvar_max"].shape) == (3, 3)
    # the loaded library keeps growing
    loaded.expand("task2", {}, make_policy(policy_config), policy_config,
                  linear_gaussian_transitions(MATRICES[2], 60, seed=2))
    assert torch.equal(loaded.likelihood().log_likelihood(td)[:, :2], ll)
    assert math.isfinite(loaded.likelihood().log_likelihood(td)[:, 2].sum().item())
