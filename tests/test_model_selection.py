"""The observation model chosen on source data: the GP's standardised and Student's t options,
the selection, refitting a library, and the train_sources step that applies it."""

from __future__ import annotations

import json
import math

import gpytorch
import pytest
import torch
from tensordict import TensorDict

from torchrl_bpr import PolicyLibrary, sources
from torchrl_bpr.experiments import toy_library
from torchrl_bpr.likelihoods import (
    GPConfig,
    GPTransitionLikelihood,
    ModelCandidate,
    TransitionSignal,
    default_candidates,
    select_model,
)
from torchrl_bpr.presets import SourceTraining

SIG = TransitionSignal(2, 2, targets=("next_observation",))


def small_scale_data(slope: float, n: int, seed: int) -> TensorDict:
    """Transitions whose targets vary on a scale of 1e-2, far below the paper's eps^2 = 0.1."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g) * torch.tensor([1.0, 0.05])
    a = torch.rand(n, 2, generator=g) * 2 - 1
    ns = s + 0.02 * slope * a + 0.002 * torch.randn(n, 2, generator=g)
    return TensorDict(observation=s, action=a,
                      next=TensorDict(observation=ns, batch_size=[n]), batch_size=[n])


def datasets(n=160):
    return [small_scale_data(slope, n, seed) for seed, slope in enumerate((1.0, -1.0, 0.3))]


@pytest.mark.parametrize("fit", [False, True])
def test_standardised_gp_is_gpytorch_on_standardised_data_with_the_jacobian(fit):
    data = datasets(80)
    gp = GPTransitionLikelihood.from_datasets(SIG, data, standardise=True,
                                              fit_hyperparameters=fit, fit_iterations=20)
    test = small_scale_data(1.0, 30, seed=9)
    ll = gp.log_likelihood(test)
    x, y = SIG.split(test, dtype=torch.float64)
    for j in range(3):
        state = gp.task_state(j)
        model, likelihood = gp.gpytorch_model(j)
        xs, ys = x / state["x_scale"], (y - state["y_mean"]) / state["y_std"]
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6), \
                gpytorch.settings.fast_pred_var(False):
            pred = likelihood(model(xs.unsqueeze(0).expand(2, *xs.shape)))
        ref = torch.distributions.Normal(pred.mean, pred.variance.sqrt()).log_prob(ys.mT).sum(0)
        torch.testing.assert_close(ll[:, j], ref - state["y_std"].log().sum(), rtol=0,
                                   atol=1e-8)
        # predict() is in raw units and is the density the likelihood uses
        mean, var = gp.predict(x)
        raw = torch.distributions.Normal(mean[j], var[j].sqrt()).log_prob(y).sum(-1)
        torch.testing.assert_close(ll[:, j], raw, rtol=0, atol=1e-9)


def test_unstandardised_gp_numbers_are_unchanged_by_the_option():
    data = datasets(60)
    test = small_scale_data(1.0, 20, seed=5)
    default = GPTransitionLikelihood.from_datasets(SIG, data).log_likelihood(test)
    explicit = GPTransitionLikelihood.from_datasets(
        SIG, data, standardise=False, df=None).log_likelihood(test)
    assert torch.equal(default, explicit)


def test_student_t_scoring_is_the_t_density_around_the_gp_predictive():
    data = datasets(60)
    test = small_scale_data(-1.0, 20, seed=6)
    gp = GPTransitionLikelihood.from_datasets(SIG, data, df=4.0)
    x, y = SIG.split(test, dtype=torch.float64)
    mean, var = gp.predict(x)
    ref = torch.distributions.StudentT(4.0, mean, var.sqrt()).log_prob(y).sum(-1).mT
    torch.testing.assert_close(gp.log_likelihood(test), ref, rtol=0, atol=1e-10)
    # an outlier costs the t model logarithmically, the Gaussian quadratically
    step = test[:1].clone()
    step["next", "observation"] = step["next", "observation"] + 5.0
    gauss = GPTransitionLikelihood.from_datasets(SIG, data).log_likelihood(step)
    t = gp.log_likelihood(step)
    assert (t > gauss + 100).all()


def test_gp_config_refuses_bad_new_settings():
    with pytest.raises(ValueError, match="df"):
        GPConfig(df=0.0)
    with pytest.raises(ValueError, match="fast mode"):
        GPConfig(df=4.0, variance_rank="auto")
    gp = GPTransitionLikelihood.from_datasets(SIG, datasets(40), standardise=True)
    state = gp.task_state(0)
    plain = GPTransitionLikelihood.from_datasets(SIG, datasets(40))
    with pytest.raises(ValueError, match="standardis"):
        plain.expand(state)  # a standardised state into an unstandardised module
    bad = dict(state, y_std=torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="y_std"):
        gp.expand(bad)
    partial = {k: v for k, v in state.items() if k != "y_mean"}
    with pytest.raises(KeyError, match="standardisation"):
        gp.expand(partial)


@pytest.mark.slow
def test_selection_leaves_the_paper_gp_on_small_scale_targets():
    cands = default_candidates("gp")
    choice = select_model(SIG, datasets(), cands, fit_samples=80, heldout_samples=80,
                          task_names=["a", "b", "c"])
    record = choice.to_dict()
    # eps^2 = 0.1 floors a variance of targets that vary by 1e-2: the fitted models win
    assert record["chosen"]["config"].get("fit_hyperparameters") is True
    assert [c["name"] for c in record["candidates"]] == [c.name for c in cands]
    paper = record["candidates"][0]
    assert paper["name"] == "paper"
    assert record["tasks"] == ["a", "b", "c"] and record["heldout_samples"] == 80
    # the rule: the best held-out log-likelihood among the candidates that identify best
    chosen = next(c for c in record["candidates"] if c["name"] == record["chosen"]["name"])
    best_rate = max(c["identification"]["correct_rate"] for c in record["candidates"])
    eligible = [c for c in record["candidates"] if c["eligible"]]
    assert all(c["identification"]["correct_rate"] >= best_rate - 0.01 for c in eligible)
    assert chosen["eligible"] and chosen["score"] == max(c["score"] for c in eligible)
    assert math.isfinite(chosen["score"]) and chosen["identification"]["windows"] == 3 * 8
    assert chosen["name"] in choice.reason()


def test_a_model_that_identifies_less_is_left_out_however_high_its_density():
    # Task 1's model is the sharpest but confuses the tasks; the rule must skip it.
    data = datasets()
    twin = [data[0], data[0].clone(), data[2]]  # tasks 0 and 1 are the same task
    cands = [ModelCandidate("paper", "gp", {}),
             ModelCandidate("fitted", "gp", {"fit_hyperparameters": True, "fit_iterations": 30})]
    record = select_model(SIG, twin, cands, fit_samples=80, heldout_samples=80,
                          rate_tolerance=0.0).to_dict()
    rates = {c["name"]: c["identification"]["correct_rate"] for c in record["candidates"]}
    for c in record["candidates"]:
        assert c["eligible"] == (rates[c["name"]] >= max(rates.values()))
    json.dumps(record)  # the record is JSON


def test_a_model_that_ranks_another_task_first_is_left_out_however_well_it_identifies():
    """The capped windows can identify a task whose own held-out data are likelier under
    another task's model; such a candidate is not chosen, and the record says so."""
    from torchrl_bpr.likelihoods import selection

    def record(name, rate, score, own_first):
        return {"name": name, "score": score, "own_task_first": own_first,
                "identification": {"correct_rate": rate}}

    scores = [record("sharp", 0.95, 5.0, False), record("calibrated", 0.80, 1.0, True),
              record("broad", 0.70, 0.5, True)]
    # no candidate near the best identification ranks the tasks: the rule among those that do
    assert selection._choose(scores, 0.01) == 1
    assert [s["eligible"] for s in scores] == [False, True, False]
    # one that does within the tolerance wins over a sharper one that does not
    scores = [record("sharp", 0.95, 5.0, False), record("ok", 0.945, 1.0, True)]
    assert selection._choose(scores, 0.01) == 1
    # none ranks the tasks: the rule as before, among all
    scores = [record("a", 0.9, 1.0, False), record("b", 0.5, 2.0, False)]
    assert selection._choose(scores, 0.01) == 0
    # the per-task check itself: task 1's data likelier under model 0
    lls = [torch.tensor([[0.0, -5.0]] * 3), torch.tensor([[-1.0, -2.0]] * 3)]
    assert not selection._own_task_first(lls)
    assert selection._own_task_first([lls[0], torch.tensor([[-3.0, -2.0]] * 3)])
    assert not selection._own_task_first([lls[0], torch.tensor([[-3.0, float("nan")]] * 3)])


def test_selection_records_whether_each_candidate_ranks_the_tasks():
    # the paper's eps^2 = 0.1 floors targets that vary by 1e-2: its models tell the tasks apart
    # no better than chance; the fitted ones do
    cands = [c for c in default_candidates("gp") if c.name in ("paper", "fitted")]
    record = select_model(SIG, datasets(), cands, fit_samples=80, heldout_samples=40).to_dict()
    assert [c["own_task_first"] for c in record["candidates"]] == [False, True]
    assert "rank each task's own model first" in record["criterion"]


@pytest.mark.slow
def test_selection_is_deterministic_and_reads_no_target():
    a = select_model(SIG, datasets(), default_candidates("gp"), fit_samples=80,
                     heldout_samples=40).to_dict()
    b = select_model(SIG, datasets(), default_candidates("gp"), fit_samples=80,
                     heldout_samples=40).to_dict()
    for r in (a, b):
        for c in r["candidates"]:
            c.pop("fit_seconds")
    assert a == b


def test_selection_refuses_what_it_cannot_score():
    with pytest.raises(ValueError, match="none left"):
        select_model(SIG, datasets(50), default_candidates("gp"), fit_samples=50)
    with pytest.raises(ValueError, match="candidate"):
        select_model(SIG, datasets(50), [], fit_samples=20)
    with pytest.raises(ValueError, match="gp' or 'mlp"):
        ModelCandidate("x", "tree")


def test_candidates_that_differ_in_scoring_share_one_fit(monkeypatch):
    # Counted, not timed: the t candidate reuses the Gaussian one's fitted task states.
    fits = []
    original = GPTransitionLikelihood.from_datasets.__func__
    monkeypatch.setattr(GPTransitionLikelihood, "from_datasets", classmethod(
        lambda cls, *a, **k: fits.append(k.get("config")) or original(cls, *a, **k)))
    fit = {"fit_hyperparameters": True, "fit_iterations": 5}
    cands = [ModelCandidate("g", "gp", fit), ModelCandidate("t", "gp", {**fit, "df": 4.0})]
    choice = select_model(SIG, datasets(60), cands, fit_samples=30, heldout_samples=30)
    assert len(fits) == 1 and fits[0].df is None
    monkeypatch.undo()
    g, t = choice.scores
    assert g["score"] != t["score"]  # scored differently...
    # ...from the same hyperparameters: the chosen model carries the shared fit
    shared = GPTransitionLikelihood.from_datasets(
        SIG, [d[:30] for d in datasets(60)], **fit).task_state(0)
    for k, v in choice.model.task_state(0).items():
        assert torch.equal(v, shared[k]), k


def test_refit_models_keeps_policies_and_changes_only_the_models():
    lib = toy_library(samples=60)
    before = [t.policy.state_dict() for t in lib.tasks]
    lib.refit_models("gp", {"standardise": True}, samples=40)
    assert lib.likelihood_config.standardise
    assert all(t.model["train_x"].shape[0] == 40 and "y_std" in t.model for t in lib.tasks)
    for t, state in zip(lib.tasks, before):
        for k, v in t.policy.state_dict().items():
            assert torch.equal(v, state[k])
    assert lib.likelihood().num_tasks == 4
    with pytest.raises(ValueError, match="fewer transitions"):
        lib.refit_models("gp", {}, samples=61)


@pytest.mark.slow
def test_fit_observation_model_records_the_choice_and_round_trips(tmp_path):
    lib = toy_library(samples=60)
    training = SourceTraining(frames=1000, samples=60, model_samples=30)
    record = sources.fit_observation_model("nav2d", lib, training, "selected", progress=None)
    assert record["setting"] == "selected" and record["tasks"] == lib.names
    assert record["samples"] == 30 and record["candidates"]
    assert lib.metadata["observation_model"] is record
    # once applied, the same setting on the same tasks refits nothing
    assert sources.fit_observation_model("nav2d", lib, training, "selected",
                                         progress=None) is None
    lib.save(tmp_path / "lib")
    loaded = PolicyLibrary.load(tmp_path / "lib")
    assert loaded.metadata["observation_model"]["chosen"] == record["chosen"]
    assert loaded.likelihood_config == lib.likelihood_config
    step = lib.tasks[0].transitions[:5]
    torch.testing.assert_close(loaded.likelihood().log_likelihood(step),
                               lib.likelihood().log_likelihood(step))
    # the paper's setting: the family's paper_model on its 2000 samples, which this library
    # does not store
    with pytest.raises(ValueError, match="2000 samples requested"):
        sources.fit_observation_model("nav2d", loaded, training, "paper", progress=None)
    family = sources.fit_observation_model("nav2d", loaded, training, "family", progress=None)
    assert family["setting"] == "family"
    assert family["config"]["fit_hyperparameters"] is True  # nav2d's likelihood_config


def test_mlp_candidates_are_scored_and_recorded():
    data = []
    for seed, slope in enumerate((1.0, -1.0)):
        d = small_scale_data(slope, 200, seed)
        done = torch.zeros(200, 1, dtype=torch.bool)
        done[::25] = True
        d["next", "done"] = done
        data.append(d)
    cands = default_candidates("mlp", {"num_cells": (16,), "steps": 40, "variance": 0.1})
    record = select_model(SIG, data, cands, fit_samples=120, heldout_samples=80).to_dict()
    names = [c["name"] for c in record["candidates"]]
    assert names == [c.name for c in cands]
    assert "heteroscedastic-ensemble" in names
    assert all(c.get("score") is not None for c in record["candidates"]), record["candidates"]
    ens = record["candidates"][names.index("heteroscedastic-ensemble")]
    assert ens["config"]["ensemble"] == 5 and ens["config"]["num_cells"] == [16]


def test_run_observation_model_records_the_model_a_run_uses():
    from torchrl_bpr.experiments import run_observation_model

    lib = toy_library(samples=60)
    model, record = run_observation_model("nav2d", lib)
    assert model is None and record["setting"] == "library" and record["samples"] == 60
    assert record["gp_mode"] == "exact" and "selection" not in record
    fast, record = run_observation_model("nav2d", lib, gp_mode="fast")
    assert record["config"]["variance_rank"] == "auto" and record["gp_mode"] == "fast"
    step = lib.tasks[0].transitions[:8]
    ll, bound = fast.log_likelihood_and_error_bound_xy(*lib.signal.split(step))
    torch.testing.assert_close(ll, lib.likelihood().log_likelihood(step), rtol=0, atol=0.01)
    assert (bound <= 0.01).all()
    with pytest.raises(ValueError, match="2000 samples requested"):
        run_observation_model("nav2d", lib, "paper")
    light = toy_library(samples=60)
    light.tasks[1].transitions = None  # as a library saved with transitions=False loads
    with pytest.raises(ValueError, match=r"tasks \['goal\(-9,9\)'\] store none"):
        run_observation_model("nav2d", light, "paper")
    with pytest.raises(ValueError, match="one of"):
        run_observation_model("nav2d", lib, "target-tuned")
    # a selected library's record says how it was chosen
    training = SourceTraining(frames=1000, samples=60, model_samples=30)
    sources.fit_observation_model("nav2d", lib, training, progress=None)
    _, record = run_observation_model("nav2d", lib)
    assert record["library_setting"] == "selected"
    assert record["selection"]["chosen"] == lib.metadata["observation_model"]["chosen"]
