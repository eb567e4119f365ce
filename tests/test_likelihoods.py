from __future__ import annotations

import dataclasses
import json
import math

import gpytorch
import pytest
import torch
from contract import assert_close_regrouped
from tensordict import TensorDict

from torchrl_bpr.likelihoods import (
    GPConfig,
    GPTransitionLikelihood,
    MLPConfig,
    MLPTransitionLikelihood,
    TransitionSignal,
    fit_mlp,
)
from torchrl_bpr.likelihoods.mlp_fit import student_t_scale
from torchrl_bpr.testing.synthetic import linear_gaussian_transitions

SIG = TransitionSignal(2, 2, targets=("reward", "next_observation"))
MATRICES = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]])]


def datasets(n=60, seed=0):
    return [linear_gaussian_transitions(A, n, seed=seed + i) for i, A in enumerate(MATRICES)]


def closed_form(x_train, y_train, x_test, outputscale, lengthscale, cond_noise, pred_noise):
    """GP posterior by the textbook formulas (Rasmussen & Williams Eq. 2.25-2.26), float64."""
    def k(a, b):
        return outputscale * torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / (2 * lengthscale**2))
    K = k(x_train, x_train) + cond_noise * torch.eye(len(x_train), dtype=torch.float64)
    ks = k(x_test, x_train)
    mean = ks @ torch.linalg.solve(K, y_train)
    var = outputscale - (ks @ torch.linalg.solve(K, ks.T)).diagonal() + pred_noise
    return mean, var


@pytest.mark.parametrize("noise_at", ["conditioning", "prediction"])
def test_gp_matches_closed_form_and_gpytorch(noise_at):
    gp = GPTransitionLikelihood.from_datasets(SIG, datasets(), noise_at=noise_at)
    x = torch.randn(9, SIG.input_dim, dtype=torch.float64)
    mean, var = gp.predict(x)
    cond = 0.1 if noise_at == "conditioning" else 1e-6
    for j in range(3):
        s = gp.task_state(j)
        m_ref, v_ref = closed_form(s["train_x"], s["train_y"], x, 1.0, 2.0, cond, 0.1)
        torch.testing.assert_close(mean[j], m_ref, atol=1e-8, rtol=0)
        torch.testing.assert_close(var[j], v_ref[:, None].expand_as(var[j]), atol=1e-8, rtol=0)
        model, likelihood = gp.gpytorch_model(j)
        xe = x.expand(SIG.target_dim, *x.shape)
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
            if noise_at == "conditioning":
                pred = likelihood(model(xe))
                g_mean, g_var = pred.mean.mT, pred.variance.mT
            else:
                pred = model(xe)
                g_mean, g_var = pred.mean.mT, pred.variance.mT + 0.1
        torch.testing.assert_close(mean[j], g_mean, atol=1e-8, rtol=0)
        torch.testing.assert_close(var[j], g_var, atol=1e-8, rtol=0)


def test_gp_log_likelihood_is_the_gaussian_density():
    gp = GPTransitionLikelihood.from_datasets(SIG, datasets())
    td = linear_gaussian_transitions(MATRICES[1], 5, seed=42)
    ll = gp.log_likelihood(td)
    x, y = SIG.split(td, dtype=torch.float64)
    mean, var = gp.predict(x)
    ref = torch.distributions.Normal(mean, var.sqrt()).log_prob(y.expand_as(mean)).sum(-1).mT
    assert ll.shape == (5, 3) and ll.dtype == torch.float64
    torch.testing.assert_close(ll, ref, atol=1e-10, rtol=0)
    assert (ll.argmax(-1) == 1).all()


def test_gp_above_800_samples_stays_exact():
    """GPyTorch switches to CG past max_cholesky_size=800; the cached path never does."""
    sig = TransitionSignal(2, 2, targets=("reward",))
    gp = GPTransitionLikelihood.from_datasets(sig, [linear_gaussian_transitions(MATRICES[0], 900)])
    x = torch.randn(4, 4, dtype=torch.float64)
    mean, var = gp.predict(x)
    s = gp.task_state(0)
    m_ref, v_ref = closed_form(s["train_x"], s["train_y"], x, 1.0, 2.0, 0.1, 0.1)
    torch.testing.assert_close(mean[0], m_ref, atol=1e-8, rtol=0)
    torch.testing.assert_close(var[0, :, 0], v_ref, atol=1e-8, rtol=0)


def test_gp_fitted_hyperparameters_match_gpytorch():
    gp = GPTransitionLikelihood.from_datasets(
        SIG, datasets(40)[:1], fit_hyperparameters=True, fit_iterations=30
    )
    s = gp.task_state(0)
    assert s["lengthscale"].shape == (SIG.target_dim,)
    assert not torch.allclose(s["lengthscale"], torch.full_like(s["lengthscale"], 2.0))
    x = torch.randn(6, SIG.input_dim, dtype=torch.float64)
    mean, var = gp.predict(x)
    model, likelihood = gp.gpytorch_model(0)
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
        pred = likelihood(model(x.expand(SIG.target_dim, *x.shape)))
    torch.testing.assert_close(mean[0], pred.mean.mT, atol=1e-8, rtol=0)
    torch.testing.assert_close(var[0], pred.variance.mT, atol=1e-8, rtol=0)


def test_gp_tasks_of_different_sizes():
    data = [linear_gaussian_transitions(A, n, seed=i) for i, (A, n) in enumerate(
        zip(MATRICES, (30, 50, 30)))]
    together = GPTransitionLikelihood.from_datasets(SIG, data)
    td = linear_gaussian_transitions(MATRICES[2], 7, seed=9)
    ll = together.log_likelihood(td)
    for j, d in enumerate(data):
        alone = GPTransitionLikelihood.from_datasets(SIG, [d]).log_likelihood(td)
        torch.testing.assert_close(ll[:, j : j + 1], alone, atol=1e-10, rtol=0)


@pytest.mark.parametrize("kind", ["gp", "mlp"])
@pytest.mark.parametrize("targets", [("reward",), ("next_observation",), ("reward", "next_observation")])
def test_expand_leaves_existing_tasks(kind, targets):
    """Adding tasks (1 -> 2 -> 3) changes neither the first task's state (bit for bit) nor its
    numbers (to within the last bits: batched products over 1, 2 or 3 tasks may be blocked
    differently by the CPU's kernels, which is exact on some CPUs and not on others)."""
    sig = TransitionSignal(2, 2, targets=targets)
    data = datasets(80)
    if kind == "gp":
        lik = GPTransitionLikelihood.from_datasets(sig, data[:1])
    else:
        lik = MLPTransitionLikelihood.from_datasets(sig, data[:1], num_cells=(16,), steps=20)
    probes = [linear_gaussian_transitions(MATRICES[0], b, seed=5) for b in (1, 11)]
    before = [lik.log_likelihood(p) for p in probes]
    state = lik.task_state(0)
    for d in data[1:]:
        lik.expand(d)
        for p, b in zip(probes, before):
            assert_close_regrouped(lik.log_likelihood(p)[:, :1], b)
    assert lik.num_tasks == 3
    for k, v in state.items():
        new = lik.task_state(0)[k]
        assert all(map(torch.equal, v, new)) if isinstance(v, list) else torch.equal(v, new), k


def test_mlp_batched_equals_loop_over_models():
    data = datasets(200)
    lik = MLPTransitionLikelihood.from_datasets(SIG, data, num_cells=(32, 32), steps=30)
    x = torch.randn(13, SIG.input_dim)
    batched = lik.predict(x)
    for j in range(3):
        s = lik.task_state(j)
        h = (x - s["x_mean"]) / s["x_std"]
        for i, (w, b) in enumerate(zip(s["weights"], s["biases"])):
            h = torch.nn.functional.linear(h, w, b)
            if i < len(s["weights"]) - 1:
                h = torch.relu(h)
        torch.testing.assert_close(batched[j], h * s["y_std"] + s["y_mean"], atol=1e-5, rtol=1e-5)


def test_mlp_fixed_and_learned_variance():
    x = torch.randn(400, 3)
    y = x[:, :1] * 2 + 0.3 * torch.randn(400, 1)
    fixed = fit_mlp(x, y, num_cells=(16,), steps=50, variance=0.1)
    learned = fit_mlp(x, y, num_cells=(16,), steps=1500, variance="learned")
    assert torch.equal(fixed["variance"], torch.tensor([0.1]))
    assert 0.03 < learned["variance"].item() < 0.3  # close to the true 0.09


def test_mlp_identifies_generating_task():
    data = datasets(500)
    lik = MLPTransitionLikelihood.from_datasets(SIG, data, num_cells=(32,), steps=400)
    for j, A in enumerate(MATRICES):
        td = linear_gaussian_transitions(A, 20, seed=100 + j)
        assert (lik.log_likelihood(td).sum(0).argmax() == j).item()


def test_discrete_actions_enter_one_hot():
    sig = TransitionSignal(3, 2, targets=("next_observation",), discrete=True)
    obs = torch.zeros(4, 3)
    index = torch.tensor([0, 1, 1, 0])
    one_hot = torch.nn.functional.one_hot(index, 2)
    x_index, x_hot = sig.inputs(obs, index), sig.inputs(obs, one_hot.bool())
    assert torch.equal(x_index, x_hot)
    assert torch.equal(x_index[:, 3:], one_hot.float())
    with pytest.raises(ValueError, match="out of range"):
        sig.inputs(obs, torch.tensor([0, 2, 1, 0]))


def test_signal_targets_delta_and_raw():
    obs, nxt, r = torch.ones(2, 2), torch.full((2, 2), 3.0), torch.tensor([1.0, 2.0])
    delta = TransitionSignal(2, 1, targets=("next_observation", "reward"))
    raw = TransitionSignal(2, 1, targets=("next_observation",), delta=False)
    assert torch.equal(delta.targets_of(obs, r, nxt), torch.tensor([[2.0, 2, 1], [2, 2, 2]]))
    assert torch.equal(raw.targets_of(obs, None, nxt), nxt)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: SIG.inputs(torch.zeros(4, 3), torch.zeros(4, 2)), "observation has shape"),
        (lambda: SIG.inputs(torch.zeros(4, 2), torch.zeros(4, 3)), "action has shape"),
        (lambda: SIG.targets_of(torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4, 2)),
         "reward has shape"),
        (lambda: TransitionSignal(2, 2, targets=("state",)), "targets must be"),
        (lambda: GPTransitionLikelihood(SIG, []), "empty"),
        (lambda: MLPTransitionLikelihood.from_datasets(SIG, []), "empty"),
        (lambda: GPTransitionLikelihood.from_datasets(SIG, datasets(10), noise_at="both"),
         "noise_at"),
        (lambda: GPTransitionLikelihood.from_datasets(
            TransitionSignal(3, 2), datasets(10)), "observation has shape"),
    ],
)
def test_bad_input_is_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_missing_keys_are_named():
    gp = GPTransitionLikelihood.from_datasets(SIG, datasets(10))
    td = linear_gaussian_transitions(MATRICES[0], 3).exclude(("next", "reward"))
    with pytest.raises(KeyError, match="reward"):
        gp.log_likelihood(td)
    with pytest.raises(KeyError, match="lacks"):
        GPTransitionLikelihood.from_datasets(SIG, [td])


def test_as_tensordict_module_writes_the_key():
    gp = GPTransitionLikelihood.from_datasets(SIG, datasets(20))
    td = linear_gaussian_transitions(MATRICES[0], 4)
    out = gp(td)
    assert out["next", "transition_log_likelihood"].shape == (4, 3)
    batched = TensorDict({k: v.reshape(2, 2, *v.shape[1:]) for k, v in td.items(True, True)},
                         batch_size=[2, 2])
    torch.testing.assert_close(gp.log_likelihood(batched).reshape(4, 3), gp.log_likelihood(td))


def test_low_rank_variance_mode():
    """variance_rank: exact when r >= N; close on smooth low-dimensional data; mean unchanged."""
    sig = TransitionSignal(2, 2, targets=("next_observation",))
    data = [linear_gaussian_transitions(A, 300, seed=i) for i, A in enumerate(MATRICES)]
    exact = GPTransitionLikelihood.from_datasets(sig, data)
    td = linear_gaussian_transitions(MATRICES[1], 50, seed=7)
    ref = exact.log_likelihood(td)
    full_rank = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=300)
    assert torch.equal(full_rank.log_likelihood(td), ref)
    fast = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=60)
    x, _ = sig.split(td, dtype=torch.float64)
    torch.testing.assert_close(fast.predict(x)[0], exact.predict(x)[0], rtol=0, atol=1e-12)
    assert (fast.log_likelihood(td) - ref).abs().max() < 0.01
    for bad in (0, 2.5, "fast", True):
        with pytest.raises(ValueError, match="variance_rank"):
            GPTransitionLikelihood.from_datasets(sig, data, variance_rank=bad)
    with pytest.raises(ValueError, match="variance_tolerance"):
        GPTransitionLikelihood.from_datasets(sig, data, variance_rank=8, variance_tolerance=0)


@pytest.mark.parametrize("noise", [0.1, 1e-3])
def test_low_rank_error_bound_holds_and_tolerance_is_kept(noise):
    """The fast mode's error bound covers its true error; with a tolerance the error stays under it
    (transitions whose bound exceeds it are recomputed exactly, and report a bound of 0)."""
    sig = TransitionSignal(2, 2, targets=("reward", "next_observation"))
    data = [linear_gaussian_transitions(A, 400, seed=i) for i, A in enumerate(MATRICES)]
    kw = dict(noise=noise)
    exact = GPTransitionLikelihood.from_datasets(sig, data, **kw)
    td = linear_gaussian_transitions(MATRICES[2], 200, seed=11)
    x, y = sig.split(td, dtype=torch.float64)
    ref = exact.log_likelihood_xy(x, y)
    recomputed_at = {}
    for rank in (4, 16, 48):
        loose = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=rank,
                                                     variance_tolerance=None, **kw)
        ll, bound = loose.log_likelihood_and_error_bound_xy(x, y)
        torch.testing.assert_close(ll, loose.log_likelihood_xy(x, y), rtol=0, atol=0)
        assert ((ll - ref).abs() <= bound + 1e-9).all()
        assert (bound > 0).all()
        certified = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=rank,
                                                         variance_tolerance=0.01, **kw)
        ll, bound = certified.log_likelihood_and_error_bound_xy(x, y)
        assert (ll - ref).abs().max() <= 0.01
        assert (bound <= 0.01).all()
        recomputed = loose.log_likelihood_and_error_bound_xy(x, y)[1] > 0.01
        torch.testing.assert_close(ll[recomputed], ref[recomputed], rtol=0, atol=1e-9)
        recomputed_at[rank] = recomputed.float().mean().item()
    # At rank 4 the bound is loose enough that transitions are recomputed; a higher rank needs
    # fewer, and with noise 0.1 almost none. With tiny noise (1e-3) the weight interval of the
    # rest of the spectrum, [1 / lam_{r+1}, 1 / noise], stays wide and most are recomputed.
    assert recomputed_at[4] > 0.5 and recomputed_at[48] <= recomputed_at[16] <= recomputed_at[4]
    if noise == 0.1:
        assert recomputed_at[48] < 0.1


def _far_apart_datasets():
    """Two tasks whose inputs lie far apart relative to the lengthscale: the spectrum of K is
    flat, and no low rank captures it."""
    g = torch.Generator().manual_seed(0)
    sig = TransitionSignal(8, 2, targets=("reward",), delta=False)
    return sig, [TensorDict(observation=4 * torch.randn(200, 8, generator=g),
                            action=torch.rand(200, 2, generator=g),
                            next=TensorDict(reward=torch.randn(200, 1, generator=g),
                                            observation=torch.zeros(200, 8), batch_size=[200]),
                            batch_size=[200]) for _ in range(2)]


def test_auto_rank_is_low_on_smooth_data_and_exact_on_rough_data():
    sig = TransitionSignal(2, 2, targets=("next_observation",))
    smooth = [linear_gaussian_transitions(A, 400, seed=i) for i, A in enumerate(MATRICES)]
    auto = GPTransitionLikelihood.from_datasets(sig, smooth, variance_rank="auto")
    ranks = [g["key"][2] for g in auto._groups]
    assert all(r is not None and r < 400 // 4 for r in ranks)
    td = linear_gaussian_transitions(MATRICES[0], 50, seed=3)
    exact = GPTransitionLikelihood.from_datasets(sig, smooth)
    assert (auto.log_likelihood(td) - exact.log_likelihood(td)).abs().max() <= 0.01
    # Inputs spread far apart relative to the lengthscale: the spectrum of K is flat, no low
    # rank captures it, so the tasks stay exact (bit for bit).
    rough_sig, rough = _far_apart_datasets()
    auto = GPTransitionLikelihood.from_datasets(rough_sig, rough, variance_rank="auto")
    assert [g["key"][2] for g in auto._groups] == [None]
    exact = GPTransitionLikelihood.from_datasets(rough_sig, rough)
    assert torch.equal(auto.log_likelihood(rough[0][:20]), exact.log_likelihood(rough[0][:20]))


def _float32_pair(sig, data, **kw):
    """The exact module and the float32-factor ones (certified, and without a tolerance)."""
    exact = GPTransitionLikelihood.from_datasets(sig, data, **kw)
    states = [exact.task_state(j) for j in range(exact.num_tasks)]
    config = exact.config().to_dict()
    certified = GPTransitionLikelihood(sig, states, **{**config, "factor_dtype": "float32"})
    loose = GPTransitionLikelihood(sig, states, **{**config, "factor_dtype": "float32",
                                                   "variance_tolerance": None})
    return exact, certified, loose


@pytest.mark.parametrize("kw", [dict(), dict(df=4.0), dict(standardise=True), dict(noise=0.01)])
def test_float32_factor_agrees_within_its_bound(kw):
    """factor_dtype="float32": the mean is the exact one; the log-likelihood error stays under its
    bound (which holds with a margin), and, certified, under the tolerance. With a small noise,
    transitions are certified by each stage: the first bound, the second, float64."""
    sig = TransitionSignal(2, 2, targets=("reward", "next_observation"))
    data = [linear_gaussian_transitions(A, 400, seed=i) for i, A in enumerate(MATRICES)]
    exact, certified, loose = _float32_pair(sig, data, **kw)
    td = linear_gaussian_transitions(MATRICES[2], 200, seed=11)
    x, y = sig.split(td, dtype=torch.float64)
    ref = exact.log_likelihood_xy(x, y)
    mean, var = certified.predict(x)
    assert torch.equal(mean, exact.predict(x)[0])
    torch.testing.assert_close(var, exact.predict(x)[1], rtol=1e-3, atol=0)  # the estimate
    ll, first = loose.log_likelihood_and_error_bound_xy(x, y)
    assert ll.dtype == torch.float64 and (first > 0).all()
    assert torch.equal(ll, loose.log_likelihood_xy(x, y))
    error = (ll - ref).abs()
    assert (error <= first).all() and (error <= first / 10).float().mean() > 0.99
    ll, bound = certified.log_likelihood_and_error_bound_xy(x, y)
    # (transitions recomputed in float64 carry a bound of 0 and float64 rounding)
    assert ((ll - ref).abs() <= bound + 1e-9).all() and (bound <= 0.01).all()
    over = first > 0.01
    assert torch.equal(ll[~over], loose.log_likelihood_xy(x, y)[~over])
    if "noise" in kw:
        assert (~over).any() and (over & (bound > 0)).any() and (bound == 0).any()
    recomputed = bound == 0
    torch.testing.assert_close(ll[recomputed], ref[recomputed], rtol=0, atol=1e-9)
    assert torch.equal(ll, certified.log_likelihood(td).double())
    for model in (certified, loose):
        (group,) = model._groups
        assert group["L32_T"].dtype == torch.float32
        assert "L_T" not in group  # certified, rebuilt when a transition needs it


def test_float32_factor_keeps_half_the_memory_and_rebuilds_the_float64_factor():
    """Certified, the float32 mode stores the float32 factor and its probes alone (about half the
    exact mode's bytes); the float64 factor of the exact recomputation is rebuilt on first use,
    bit for bit the exact mode's, kept, and gives the exact mode's numbers. Rebuilding leaves
    the task states, the state_dict (the task states), ``.to()`` and ``expand`` as they were."""
    from torchrl_bpr.likelihoods.gp import FLOAT32_PROBES

    sig = TransitionSignal(2, 2, targets=("reward", "next_observation"))
    data = [linear_gaussian_transitions(A, 400, seed=i) for i, A in enumerate(MATRICES)]
    exact, certified, loose = _float32_pair(sig, data, noise=0.01)
    N, n = 400, exact.num_tasks
    assert exact.factor_nbytes() == [8 * N * N] * n
    assert certified.factor_nbytes() == loose.factor_nbytes() == [
        4 * N * N + 8 * N * FLOAT32_PROBES] * n  # 0.66x here, 0.53x at N = 2000
    assert certified.rebuilt_float64_factors == []
    before = {k: v.clone() for k, v in certified.state_dict().items()}
    states = [certified.task_state(j) for j in range(n)]

    x, y = sig.split(linear_gaussian_transitions(MATRICES[2], 200, seed=11), dtype=torch.float64)
    ref = exact.log_likelihood_xy(x, y)
    ll, bound = certified.log_likelihood_and_error_bound_xy(x, y)
    recomputed = bound == 0
    assert recomputed.any() and (bound <= 0.01).all()
    rebuilt = certified.rebuilt_float64_factors
    assert rebuilt == sorted(set(recomputed.any(0).nonzero().flatten().tolist()))
    (g_exact,), (g32,) = exact._groups, certified._groups
    for j in rebuilt:
        assert torch.equal(certified._exact_factor(g32, j), g_exact["L_T"][j])
    assert certified.factor_nbytes() == [
        4 * N * N + 8 * N * FLOAT32_PROBES + (8 * N * N if j in rebuilt else 0) for j in range(n)]
    # (a solve of some of the rows may round unlike one of all of them: 1e-12 nat apart)
    torch.testing.assert_close(ll[recomputed], ref[recomputed], rtol=0, atol=1e-9)
    # The exact recomputation of every transition (the float32 bounds all skipped): the exact
    # mode's numbers, from rebuilt factors.
    everything = certified._groups[0]
    over = torch.ones(n, x.shape[0], dtype=torch.bool)
    kx = certified._kernel(everything, x)
    res2 = (y - certified._mean(everything, kx)).square()
    out, err = torch.empty(n, x.shape[0], dtype=torch.float64), torch.ones(n, x.shape[0],
                                                                          dtype=torch.float64)
    certified._recompute({k: v for k, v in everything.items() if k != "L32_T"}, over, kx, res2,
                         None, None, out, err)
    assert certified.rebuilt_float64_factors == list(range(n)) and (err == 0).all()
    torch.testing.assert_close(out.mT, ref, rtol=0, atol=1e-9)
    # One transition at a time (the probes read only for tasks the largest |K^-1 k| leaves
    # over): the transitions certified, and the numbers, of the probes everywhere.
    for i in range(0, 200, 7):
        one = certified.log_likelihood_and_error_bound_xy(x[i: i + 1], y[i: i + 1])[0]
        assert torch.equal(certified.log_likelihood_xy(x[i: i + 1], y[i: i + 1]), one)
    # A second call uses the kept factors: the same numbers.
    assert torch.equal(certified.log_likelihood_and_error_bound_xy(x, y)[0], ll)
    # What a checkpoint holds is unchanged, and rebuilds the same module.
    assert certified.state_dict().keys() == before.keys()
    for j in range(n):
        assert all(torch.equal(v, states[j][k]) for k, v in certified.task_state(j).items())
    again = GPTransitionLikelihood.from_task_states(sig, states, config=certified.config())
    assert again.rebuilt_float64_factors == []
    assert torch.equal(again.log_likelihood_and_error_bound_xy(x, y)[0], ll)
    assert torch.equal(certified.to(torch.float64).to("cpu").log_likelihood_xy(x, y),
                       certified.log_likelihood_xy(x, y))
    # Expanding keeps the rebuilt factors with their tasks.
    certified.expand(states[0])
    assert certified.rebuilt_float64_factors == list(range(n))
    assert torch.equal(certified.log_likelihood_and_error_bound_xy(x, y)[0][:, :n], ll)


def test_float32_factor_falls_back_to_float64_on_ill_conditioned_data():
    """Clusters of nearly equal inputs with a tiny noise: the float32 error bound is far too wide
    everywhere, so (certified) the tasks keep the float64 factor alone, and the result is the
    exact one."""
    g = torch.Generator().manual_seed(0)
    sig = TransitionSignal(2, 1, targets=("reward",), delta=False)
    centres = torch.randn(30, 3, generator=g, dtype=torch.float64)
    states = []
    for j in range(2):
        x = centres.repeat(10, 1) + 1e-3 * torch.randn(300, 3, generator=g, dtype=torch.float64)
        states.append({"train_x": x, "train_y": torch.sin(x[:, :1] + j),
                       "outputscale": torch.ones(1), "lengthscale": torch.tensor([2.0]),
                       "noise": torch.tensor([1e-6])})
    x = centres[:20] + 0.01
    y = torch.sin(x[:, :1])
    exact = GPTransitionLikelihood(sig, states)
    certified = GPTransitionLikelihood(sig, states, factor_dtype="float32")
    loose = GPTransitionLikelihood(sig, states, factor_dtype="float32", variance_tolerance=None)
    ref = exact.log_likelihood_xy(x, y)
    ll, bound = loose.log_likelihood_and_error_bound_xy(x, y)
    assert (bound > 0.01).all() and ((ll - ref).abs() <= bound).all()
    assert [("L32_T" in g, "L_T" in g) for g in certified._groups] == [(False, True)]
    ll, bound = certified.log_likelihood_and_error_bound_xy(x, y)
    assert (bound == 0).all() and torch.equal(ll, ref)


def test_float32_factor_stacks_with_variance_rank():
    """Both fast modes: transitions whose low-rank bound is too wide are first recomputed with the
    float32 factor (fewer need the float64 one), all within the tolerance; tasks the auto rank
    keeps exact use the float32 factor."""
    sig = TransitionSignal(2, 2, targets=("reward", "next_observation"))
    data = [linear_gaussian_transitions(A, 400, seed=i) for i, A in enumerate(MATRICES)]
    td = linear_gaussian_transitions(MATRICES[2], 200, seed=11)
    x, y = sig.split(td, dtype=torch.float64)
    ref = GPTransitionLikelihood.from_datasets(sig, data).log_likelihood_xy(x, y)
    rank = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=4)
    both = GPTransitionLikelihood.from_datasets(sig, data, variance_rank=4,
                                                factor_dtype="float32")
    assert all("U_top" in g and "L32_T" in g and "L_T" not in g for g in both._groups)
    exact_rows = {}
    for name, model in (("rank", rank), ("both", both)):
        ll, bound = model.log_likelihood_and_error_bound_xy(x, y)
        assert ((ll - ref).abs() <= bound + 1e-9).all() and (bound <= 0.01).all()
        exact_rows[name] = (bound == 0).float().mean().item()
    assert exact_rows["rank"] > 0.5 and exact_rows["both"] < 0.1 * exact_rows["rank"]
    torch.testing.assert_close(both.predict(x)[0], rank.predict(x)[0], rtol=0, atol=0)
    # Far-apart inputs: no low rank fits, the tasks stay "exact", here with the float32 factor.
    rough_sig, rough = _far_apart_datasets()
    auto = GPTransitionLikelihood.from_datasets(rough_sig, rough, variance_rank="auto",
                                                factor_dtype="float32")
    assert [("U_top" in g, "L32_T" in g) for g in auto._groups] == [(False, True)]
    exact = GPTransitionLikelihood.from_datasets(rough_sig, rough)
    ll, bound = auto.log_likelihood_and_error_bound_xy(*rough_sig.split(rough[0][:20],
                                                                        dtype=torch.float64))
    assert (ll - exact.log_likelihood(rough[0][:20])).abs().max() <= 0.01 and (
        bound <= 0.01).all()


def test_float32_factor_per_output_hyperparameters():
    """Each output its own hyperparameters (and factor): the bounds hold per output."""
    sig = TransitionSignal(2, 2, targets=("reward", "next_observation"))
    data = [linear_gaussian_transitions(A, 300, seed=i) for i, A in enumerate(MATRICES)]
    states = []
    for d in data:
        x, y = sig.split(d, dtype=torch.float64)
        states.append({"train_x": x, "train_y": y,
                       "outputscale": torch.tensor([1.0, 2.0, 0.5]),
                       "lengthscale": torch.tensor([2.0, 1.0, 3.0]),
                       "noise": torch.tensor([0.1, 0.05, 0.2])})
    exact = GPTransitionLikelihood(sig, states)
    loose = GPTransitionLikelihood(sig, states, factor_dtype="float32", variance_tolerance=None)
    certified = GPTransitionLikelihood(sig, states, factor_dtype="float32")
    x, y = sig.split(linear_gaussian_transitions(MATRICES[0], 100, seed=5), dtype=torch.float64)
    ref = exact.log_likelihood_xy(x, y)
    ll, bound = loose.log_likelihood_and_error_bound_xy(x, y)
    assert ((ll - ref).abs() <= bound).all()
    ll, bound = certified.log_likelihood_and_error_bound_xy(x, y)
    assert ((ll - ref).abs() <= bound + 1e-9).all() and (bound <= 0.01).all()


def test_mlp_constant_feature_is_only_centred():
    """A feature constant in a task's data (a goal in the observation) keeps scale 1: another
    value of it moves the prediction by O(1), not by 1e6."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 3, generator=g)
    x[:, 2] = 0.7  # constant input
    y = torch.cat([x[:, :1] * 2, torch.full((300, 1), -1.0)], 1)  # second output constant
    state = fit_mlp(x, y, num_cells=(16,), steps=200)
    assert state["x_std"][2].item() == 1.0 and state["y_std"][1].item() == 1.0
    assert state["x_std"][0].item() != 1.0
    sig = TransitionSignal(2, 1, targets=("next_observation",), delta=False)
    lik = MLPTransitionLikelihood(sig, [state], num_cells=(16,))
    shifted = x[:5].clone()
    shifted[:, 2] += 1.0
    moved = (lik.predict(shifted) - lik.predict(x[:5])).abs().max().item()
    assert 0 < moved < 10



def _constant_mlp_state(value: float, variance: float = 1.0) -> dict:
    """A linear network of (s, a) in R^2 that predicts the reward ``value`` everywhere."""
    return {"weights": [torch.zeros(1, 2)], "biases": [torch.tensor([value])],
            "x_mean": torch.zeros(2), "x_std": torch.ones(2), "y_mean": torch.zeros(1),
            "y_std": torch.ones(1), "variance": torch.tensor([variance])}


@pytest.mark.parametrize("df,variance", [(1.0, 0.001), (3.0, 2.0)])
def test_mlp_student_t_likelihood_matches_torch(df, variance):
    sig = TransitionSignal(1, 1, targets=("reward",))
    model = MLPTransitionLikelihood(sig, [_constant_mlp_state(0.5, variance)], num_cells=(),
                                    df=df)
    y = torch.tensor([[-1000.0], [0.0], [0.5], [0.53], [4.0]])
    ours = model.log_likelihood_xy(torch.zeros(5, 2), y)[:, 0]
    expected = torch.distributions.StudentT(df, 0.5, variance**0.5).log_prob(y[:, 0].double())
    torch.testing.assert_close(ours, expected, rtol=1e-5, atol=1e-5)
    assert model.config().df == df


def test_a_learned_student_t_scale_is_its_maximum_likelihood_and_ignores_rare_outliers():
    # Residuals 0.1 t_4 and 1% of them 1000 (a bonus no model predicts): the Gaussian's
    # maximum-likelihood variance (the mean square) is set by the 1%, Student's t scale by the rest.
    torch.manual_seed(0)
    t4 = torch.distributions.StudentT(4.0).sample((20000, 1))
    residual = 0.1 * t4
    residual[::100] = 1000.0
    assert residual.square().mean().item() > 1000.0
    assert student_t_scale(residual, 4.0).sqrt().item() == pytest.approx(0.1, rel=0.05)
    with pytest.raises(ValueError, match="df"):
        student_t_scale(residual, 0.0)
    # fit_mlp's learned variance with df is that scale of its own residuals, the network the
    # same as without df (df shapes the likelihood, not the fit)
    x = torch.randn(2000, 2)
    y = x[:, :1] + 0.1 * t4[:2000]
    y[::100] = 1000.0
    fit = dict(num_cells=(16,), steps=200, variance="learned", huber_delta=0.3)
    gauss, robust = fit_mlp(x, y, **fit), fit_mlp(x, y, df=4.0, **fit)
    for a, b in zip(gauss["weights"], robust["weights"]):
        assert torch.equal(a, b)
    sig = TransitionSignal(1, 1, targets=("reward",))
    model = MLPTransitionLikelihood(sig, [robust], num_cells=(16,), variance="learned", df=4.0)
    own = y - model.predict(x)[0]
    assert gauss["variance"].item() > 1000.0 > 100 * robust["variance"].item()

    def t_loglik(square):
        return torch.distributions.StudentT(4.0, 0.0, square.sqrt()).log_prob(own.double()).sum()

    best = robust["variance"].double()
    assert t_loglik(best) > max(t_loglik(best * 1.01), t_loglik(best / 1.01))


def test_mlp_student_t_bounds_one_outliers_evidence():
    # Two tasks' models predict 0.0 and 0.4; a goal bonus of 1000 arrives that neither predicts.
    # Under the Gaussian (variance 1) that one step is worth 400 nats to the second model, about
    # what 5000 everyday steps 0.4 apart give; under Cauchy noise (df 1) it is worth 0.0008.
    sig = TransitionSignal(1, 1, targets=("reward",))
    states = [_constant_mlp_state(0.0), _constant_mlp_state(0.4)]
    x, y = torch.zeros(1, 2), torch.tensor([[1000.0]])
    gauss = MLPTransitionLikelihood(sig, states, num_cells=()).log_likelihood_xy(x, y)[0]
    cauchy = MLPTransitionLikelihood(sig, states, num_cells=(), df=1.0)
    robust = cauchy.log_likelihood_xy(x, y)[0]
    assert (gauss[1] - gauss[0]).item() == pytest.approx(399.92, rel=1e-4)
    assert 0 < (robust[1] - robust[0]).item() < 1e-3
    # an everyday step still favours the model that predicts it
    near = cauchy.log_likelihood_xy(x, torch.tensor([[0.05]]))[0]
    assert (near[0] - near[1]).item() == pytest.approx(math.log1p(0.35**2) - math.log1p(0.05**2),
                                                       rel=1e-4)
    with pytest.raises(ValueError, match="df"):
        MLPTransitionLikelihood(sig, states, num_cells=(), df=0.0)


def test_mlp_can_fit_without_the_steps_that_end_episodes():
    # A bonus of 1000 on every 20th step, the one that ends its episode (as Humanoid's goal):
    # left out of the fit, the model predicts the everyday reward there too.
    g = torch.Generator().manual_seed(0)
    s, a = torch.randn(400, 1, generator=g), torch.randn(400, 1, generator=g)
    done = (torch.arange(400) % 20 == 19).reshape(-1, 1)
    reward = s + a + 1000.0 * done.float()
    data = TensorDict(observation=s, action=a,
                      next=TensorDict(observation=s, reward=reward, done=done, batch_size=[400]),
                      batch_size=[400])
    sig = TransitionSignal(1, 1, targets=("reward",))
    kw = dict(num_cells=(16,), steps=300, huber_delta=1.0)
    model = MLPTransitionLikelihood.from_datasets(sig, [data], fit_episode_ends=False, **kw)
    expected = fit_mlp(*sig.split(data[~done[:, 0]]), **kw)
    assert torch.equal(model.task_state(0)["weights"][0], expected["weights"][0])
    assert torch.equal(model.fit_task(data)["weights"][0], expected["weights"][0])
    with torch.no_grad():
        at_ends = model.predict(sig.split(data[done[:, 0]])[0])[0, :, 0]
    assert at_ends.abs().max() < 10  # the everyday s + a, not the bonus
    with pytest.raises(KeyError, match="done"):
        model.fit_task(data.exclude(("next", "done")))
    with pytest.raises(ValueError, match="nothing left"):
        model.fit_task(data[done[:, 0]])


@pytest.mark.slow
def test_mlp_huber_fit_resists_rare_huge_targets():
    # 1% of the targets carry a +1000 bonus (as Humanoid's goal reward): MSE spends the fit on
    # them and leaves the everyday targets poorly fitted; Huber fits those far better.
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4000, 2, generator=g) * 4 - 2
    y = torch.sin(2 * x[:, :1]) + 0.5 * x[:, 1:]
    y_bonus = y + 1000.0 * (torch.rand(4000, 1, generator=g) < 0.01).float()
    clean_x = torch.rand(500, 2, generator=g) * 3.8 - 1.9
    clean_y = torch.sin(2 * clean_x[:, :1]) + 0.5 * clean_x[:, 1:]
    signal = TransitionSignal(1, 1, targets=("reward",))
    median_error = {}
    for delta in (None, 1.0):
        state = fit_mlp(x, y_bonus, num_cells=(32, 32), steps=1500, seed=0, huber_delta=delta)
        model = MLPTransitionLikelihood(signal, [state], num_cells=(32, 32), huber_delta=delta)
        with torch.no_grad():
            median_error[delta] = (model.predict(clean_x)[0] - clean_y).abs().median().item()
    assert median_error[1.0] < 0.25 and median_error[None] > 2.5  # measured: 0.099, 12.4
    assert model.config().huber_delta == 1.0
    with pytest.raises(ValueError, match="huber_delta"):
        fit_mlp(x, y, steps=1, huber_delta=0.0)


# -- the settings: frozen configs ----------------------------------------------------------------
@pytest.mark.parametrize("config", [
    GPConfig(), GPConfig(noise=0.05, noise_at="prediction", variance_rank="auto",
                         variance_tolerance=None, fit_hyperparameters=True),
    GPConfig(factor_dtype="float32", variance_rank=64),
    MLPConfig(), MLPConfig(num_cells=[32], variance="learned", huber_delta=1.0,
                           fit_episode_ends=False),
    MLPConfig(variance=0.01, df=1.0, num_cells=(128, 128)),
])
def test_configs_round_trip_through_json(config):
    data = json.loads(json.dumps(config.to_dict()))
    assert type(config).from_dict(data) == config
    assert set(data) == set(type(config).field_names())
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seed = 3


def test_configs_fill_missing_keys_and_refuse_unknown_ones():
    # What manifests written before the configs were typed hold: only the settings given.
    assert GPConfig.from_dict({"fit_hyperparameters": True, "fit_iterations": 200}) == GPConfig(
        fit_hyperparameters=True, fit_iterations=200)
    assert GPConfig.from_dict({}) == GPConfig()
    with pytest.raises(ValueError, match=r"unknown GPConfig keys \['lenghtscale'\]; the allowed "
                                         r"keys are \[.*'lengthscale'.*\]"):
        GPConfig.from_dict({"lenghtscale": 1.0})
    with pytest.raises(ValueError, match=r"unknown MLPConfig keys \['noise'\]"):
        MLPConfig.from_dict({"noise": 0.1, "variance": 0.1})


def test_configs_check_and_normalise_their_values():
    assert GPConfig(variance_rank=64.0).variance_rank == 64
    assert GPConfig(factor_dtype=torch.float32).factor_dtype == "float32"
    for bad in ("float16", "fp32", 32, None, torch.float16):
        with pytest.raises(ValueError, match="factor_dtype must be 'float64' or 'float32'"):
            GPConfig(factor_dtype=bad)
    assert type(GPConfig(noise=1).noise) is float
    assert MLPConfig(num_cells=[8, 8]).num_cells == (8, 8)
    for bad, match in [(dict(noise_at="both"), "noise_at"),
                       (dict(variance_rank=0), "variance_rank"),
                       (dict(noise=0.0), "noise must be positive"),
                       (dict(variance_tolerance=0.0), "variance_tolerance")]:
        with pytest.raises(ValueError, match=match):
            GPConfig(**bad)
    for bad, match in [(dict(activation="gelu"), "activation"), (dict(variance=-1.0), "variance"),
                       (dict(df=0.0), "df"),
                       (dict(variance="heteroscedastic", df=2.0), "heteroscedastic")]:
        with pytest.raises(ValueError, match=match):
            MLPConfig(**bad)


@pytest.mark.parametrize("cls, settings", [
    (GPTransitionLikelihood, dict(noise=0.05, lengthscale=1.5)),
    (MLPTransitionLikelihood, dict(num_cells=(16,), steps=30, variance=0.5)),
])
def test_keywords_and_config_build_the_same_module(cls, settings):
    config = cls.config_class(**settings)
    by_keywords = cls.from_datasets(SIG, datasets(40), **settings)
    by_config = cls.from_datasets(SIG, datasets(40), config=config)
    assert by_keywords.config() == by_config.config() == config
    td = linear_gaussian_transitions(MATRICES[1], 7, seed=5)
    assert torch.equal(by_keywords.log_likelihood(td), by_config.log_likelihood(td))
    states = [by_config.task_state(j) for j in range(3)]
    rebuilt = cls.from_task_states(SIG, states, config=by_config.config())
    assert torch.equal(rebuilt.log_likelihood(td), by_config.log_likelihood(td))
    by_state_keywords = cls(SIG, states, **settings)
    assert torch.equal(by_state_keywords.log_likelihood(td), by_config.log_likelihood(td))
    # the tensordict keys still go beside the config
    keyed = cls(SIG, states, config=config, out_key="ll")
    assert keyed.out_keys == ["ll"]


def test_likelihood_settings_are_given_one_way():
    states = [GPTransitionLikelihood.from_datasets(SIG, datasets(20)[:1]).task_state(0)]
    with pytest.raises(TypeError, match=r"pass \['noise'\] inside config=, or"):
        GPTransitionLikelihood(SIG, states, config=GPConfig(), noise=0.2)
    with pytest.raises(TypeError, match=r"unknown keyword arguments \['nosie'\]"):
        GPTransitionLikelihood(SIG, states, nosie=0.2)
    with pytest.raises(TypeError, match="config must be a GPConfig, got MLPConfig"):
        GPTransitionLikelihood(SIG, states, config=MLPConfig())
    with pytest.raises(TypeError, match="GPConfig.from_dict"):
        GPTransitionLikelihood(SIG, states, config={"noise": 0.2})


@pytest.mark.parametrize("cls", [GPTransitionLikelihood, MLPTransitionLikelihood])
def test_a_likelihood_with_its_own_keys_fits_and_scores_from_them(cls):
    """The signal reads the transition keys the likelihood is configured with."""

    sig = TransitionSignal(1, 1, targets=("next_observation",))
    keys = dict(observation_key="obs", action_key="act", next_observation_key=("next", "obs"))
    g = torch.Generator().manual_seed(0)

    def data(slope):
        s, a = torch.randn(40, 1, generator=g), torch.randn(40, 1, generator=g)
        return TensorDict(obs=s, act=a, next=TensorDict(obs=s + slope * a, batch_size=[40]),
                          batch_size=[40])

    extra = {"steps": 50} if cls is MLPTransitionLikelihood else {}
    lik = cls.from_datasets(sig, [data(1.0)], **keys, **extra)
    lik.expand(lik.fit_task(data(-1.0)))
    step = TensorDict(obs=torch.zeros(1), act=torch.ones(1), next=TensorDict(obs=torch.ones(1)))
    assert lik.log_likelihood(step).argmax().item() == 0


@pytest.mark.parametrize("kind", ["gp", "mlp"])
def test_log_likelihood_xy_takes_inputs_of_any_float_dtype(kind):
    """Tasks of two sizes (two GP groups, scattered into one output): float32 x and y score as
    the module's own dtype does, and x and y of other batch shapes are refused."""
    from torchrl_bpr import MLPTransitionLikelihood

    sig = TransitionSignal(2, 2, targets=("next_observation",))
    data = [linear_gaussian_transitions(MATRICES[0], 100, seed=0),
            linear_gaussian_transitions(MATRICES[1], 150, seed=1)]
    if kind == "gp":
        lik = GPTransitionLikelihood.from_datasets(sig, data)
        assert len(lik._groups) == 2
    else:
        lik = MLPTransitionLikelihood.from_datasets(sig, data, num_cells=(8,), steps=20)
    td = data[0][:5]
    x, y = lik.transition_xy(td["observation"], td["action"], None, td["next", "observation"])
    for other in (torch.float32, torch.float64):
        torch.testing.assert_close(lik.log_likelihood_xy(x.to(other), y.to(other)),
                                   lik.log_likelihood_xy(x, y))
    with pytest.raises(ValueError, match="batch shape"):
        lik.log_likelihood_xy(x, y[:4])
