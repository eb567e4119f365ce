"""The evaluation harness and the reuse / sample-size recipes end to end on a tiny library."""

from __future__ import annotations

import copy
import importlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_bpr.experiments import (
    identification_steps,
    nearest_source,
    reuse_experiment,
    selection_rates,
    summarise,
    summarise_returns,
    toy_library,
)
from torchrl_bpr.experiments.results import load_targets, validate_results

ROOT = Path(__file__).resolve().parents[1]
TARGETS = [[10.5, 10.0], [-7.0, -7.5]]
FAST = ["--episodes", "2", "--trials", "2", "--bpr-model-episodes", "2", "--oracle-episodes", "1",
        "--quiet"]
TIMING = {"wall_seconds", "seconds", "stage_seconds", "fit_seconds"}


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def strip_timing(obj):
    if isinstance(obj, dict):
        return {k: strip_timing(v) for k, v in obj.items() if k not in TIMING and k != "command"}
    if isinstance(obj, list):
        return [strip_timing(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def library_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("zoo") / "nav2d"
    toy_library(samples=60).save(path)
    return path


@pytest.fixture(scope="module")
def targets_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("targets") / "targets.json"
    path.write_text(json.dumps(TARGETS))
    return path


@pytest.fixture(scope="module")
def reuse_results(library_dir, targets_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("reuse")
    argv = ["--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets_file),
            "--out", str(out), *FAST]
    return load_recipe("reuse").main(argv), out, argv


# -- the reuse recipe ---------------------------------------------------------------------------
def test_reuse_writes_results_in_the_design_shape(reuse_results):
    results, out, _ = reuse_results
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk, required_methods=["ours", "bpr", "pr_drl", "ops_drl", "oracle"])
    assert on_disk["domain"] == "nav2d" and on_disk["recipe"] == "reuse"
    assert on_disk["episodes"] == 2 and on_disk["trials"] == 2 and on_disk["targets"] == TARGETS
    ours = on_disk["methods"]["ours"]
    assert len(ours["per_episode_mean"]) == 2
    assert 0.0 <= ours["correct_source_rate"] <= 1.0
    assert len(ours["identification_steps"]) == 4  # 2 targets x 2 trials
    assert on_disk["correct_source"] == on_disk["oracle_choice"] == [0, 2]
    assert on_disk["nearest_source"] == [0, 2]
    oracle = on_disk["methods"]["oracle"]
    assert oracle["correct_policy_step_rate"] == 1.0
    # No reuse method beats the oracle's hindsight choice on these deterministic tasks.
    for name in ("ours", "bpr", "pr_drl", "ops_drl"):
        assert on_disk["methods"][name]["mean_return"] <= oracle["mean_return"] + 1e-6
        assert "vs_ours" in on_disk["methods"][name] or name == "ours"
    assert (out / "beliefs.pt").is_file()
    if importlib.util.find_spec("matplotlib") is not None:
        assert (out / "returns.png").is_file() and (out / "belief.png").is_file()
    assert results["wall_seconds"] > 0


def test_reuse_same_seed_reproduces_exactly(reuse_results, tmp_path):
    results, _, argv = reuse_results
    argv = list(argv)
    argv[argv.index("--out") + 1] = str(tmp_path)
    again = load_recipe("reuse").main(argv + ["--no-plots"])
    assert strip_timing(again["methods"]) == strip_timing(results["methods"])
    assert again["belief_example"] == results["belief_example"]
    assert again["bpr_performance_model"] == results["bpr_performance_model"]


@pytest.mark.slow
def test_reuse_units_in_worker_processes_give_the_in_process_results(reuse_results, tmp_path):
    """--workers 2: the oracle's, BPR's and each method's units in two spawned processes (the
    library loaded there from --library), the same results.json but for the timings."""
    results, out, argv = reuse_results
    argv = list(argv)
    argv[argv.index("--out") + 1] = str(tmp_path)
    load_recipe("reuse").main(argv + ["--workers", "2"])
    here, there = (json.loads((d / "results.json").read_text()) for d in (out, tmp_path))
    assert there["config"]["executor"] == {"kind": "processes", "workers": 2, "threads": 1}
    assert here["config"]["executor"]["kind"] == "serial"
    for d in (here, there):
        del d["config"]["executor"], d["figures"]
    assert strip_timing(here) == strip_timing(there)


def test_reuse_method_subset_and_missing_library(library_dir, targets_file, tmp_path, capsys):
    recipe = load_recipe("reuse")
    results = recipe.main(["--domain", "nav2d", "--library", str(library_dir), "--targets",
                           str(targets_file), "--out", str(tmp_path / "a"), "--methods", "ours",
                           "pr_drl", "--no-plots", *FAST])
    assert sorted(results["methods"]) == ["ours", "pr_drl"]
    assert results["bpr_performance_model"] is None
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:  # a usage error, before any work
        recipe.main(["--domain", "nav2d", "--library", str(tmp_path / "nope"),
                     "--out", str(tmp_path / "b"), *FAST])
    assert exit_info.value.code == 2
    assert "train_sources.py --domain nav2d" in capsys.readouterr().err


@pytest.mark.slow
def test_reuse_runs_as_a_script(library_dir, targets_file, tmp_path):
    # Any warning but a third-party deprecation is an error in the script's run.
    proc = subprocess.run(
        [sys.executable, "-W", "error", "-W", "ignore::DeprecationWarning",
         str(ROOT / "recipes" / "reuse.py"), "--domain", "nav2d", "--library",
         str(library_dir), "--targets", str(targets_file), "--out", str(tmp_path), "--episodes",
         "1", "--trials", "1", "--methods", "ours", "oracle", "--no-plots"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Our method" in proc.stdout and "2-D Navigation" in proc.stdout
    validate_results(json.loads((tmp_path / "results.json").read_text()))


# -- the sample-size recipe ---------------------------------------------------------------------
def test_sample_size_refits_and_writes_results(library_dir, targets_file, tmp_path, capsys):
    recipe = load_recipe("sample_size")
    argv = ["--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets_file),
            "--sizes", "20", "60", "--out", str(tmp_path), "--episodes", "2", "--trials", "2",
            "--oracle-episodes", "1", "--quiet"]
    results = recipe.main(argv)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    validate_results(on_disk, required_methods=["ours_n20", "ours_n60", "oracle"])
    if importlib.util.find_spec("matplotlib") is not None:  # drawn from results.json
        assert on_disk["figures"] == {"returns": "returns.png"}
        assert (tmp_path / "returns.png").read_bytes()[:4] == b"\x89PNG"
    assert on_disk["recipe"] == "sample_size" and on_disk["sample_sizes"] == [20, 60]
    assert results["methods"]["ours_n60"]["num_samples"] == 60
    # N = all stored samples is the library's own model: the reuse recipe's "ours".
    with pytest.raises(SystemExit):
        recipe.main(argv[:argv.index("--sizes")] + ["--sizes", "61"] + argv[argv.index("--out"):])
    assert "stores" in capsys.readouterr().err


# -- harness pieces -----------------------------------------------------------------------------
@pytest.mark.slow
def test_harness_reproducible_and_paired(library_dir):
    from torchrl_bpr import PolicyLibrary

    lib = PolicyLibrary.load(library_dir)
    targets = [{"goal": (10.0, 9.5)}, {"goal": (8.0, -7.5)}]
    kw = dict(episodes=3, trials=2, bpr_model_episodes=2, oracle_episodes=1, seed=7)
    a = reuse_experiment("nav2d", lib, targets, **kw)
    b = reuse_experiment("nav2d", lib, targets, **kw)
    for m in a.logs:
        assert torch.equal(a.logs[m].returns, b.logs[m].returns)
        assert torch.equal(a.logs[m].policy_index, b.logs[m].policy_index)
    assert torch.equal(a.logs["ours"].belief.nan_to_num(), b.logs["ours"].belief.nan_to_num())
    assert strip_timing(summarise(a)) == strip_timing(summarise(b))
    assert a.returns("ours").shape == (2, 2, 3)


def test_reuse_protocol_and_belief_configs_run_what_the_keywords_run(library_dir):
    from torchrl_bpr import BeliefConfig, PolicyLibrary
    from torchrl_bpr.experiments import ReuseProtocol
    from torchrl_bpr.experiments.results import recorded_belief, without_timings

    lib = PolicyLibrary.load(library_dir)
    targets = [{"goal": (10.0, 9.5)}, {"goal": (8.0, -7.5)}]
    settings = dict(episodes=2, trials=2, oracle_episodes=1, seed=3, correct_source="nearest")
    belief = {"evidence_cap": None, "floor": 1e-3, "update_every": 2}
    old = reuse_experiment("nav2d", lib, targets, methods=("ours", "oracle"),
                           belief_kwargs=belief, **settings)
    new = reuse_experiment("nav2d", lib, targets, methods=("ours", "oracle"),
                           protocol=ReuseProtocol(**settings), belief=BeliefConfig(**belief))
    assert without_timings(summarise(old)) == without_timings(summarise(new))
    assert torch.equal(old.logs["ours"].belief.nan_to_num(), new.logs["ours"].belief.nan_to_num())
    assert old.config == new.config
    # each setting recorded once, and each config read back from the record
    config = new.config
    assert config["belief"] == BeliefConfig(**belief).to_dict() == recorded_belief(config)
    assert not {"belief_kwargs", "belief_evidence_cap", "belief_floor"} & set(config)
    fields = ReuseProtocol.field_names()
    assert ReuseProtocol.from_dict({k: config[k] for k in fields}) == ReuseProtocol(**settings)
    assert BeliefConfig.from_dict(config["belief"]) == BeliefConfig(**belief)


def test_reuse_experiment_takes_a_config_or_its_keywords_not_both(library_dir):
    from torchrl_bpr import BeliefConfig, PolicyLibrary
    from torchrl_bpr.experiments import ReuseProtocol, sample_size_experiment

    lib, targets = PolicyLibrary.load(library_dir), [{"goal": (10.0, 9.5)}]
    with pytest.raises(TypeError, match="protocol= or as keywords"):
        reuse_experiment("nav2d", lib, targets, protocol=ReuseProtocol(), episodes=1)
    with pytest.raises(TypeError, match="belief= or as belief_kwargs="):
        reuse_experiment("nav2d", lib, targets, belief=BeliefConfig(), belief_kwargs={"floor": 0.1})
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['episdes'\]"):
        reuse_experiment("nav2d", lib, targets, episdes=1)
    with pytest.raises(TypeError, match=r"belief_kwargs got unknown keyword arguments \['flor'\]"):
        sample_size_experiment("nav2d", lib, targets, [20], belief_kwargs={"flor": 0.1})
    with pytest.raises(ValueError, match="correct_source must be 'oracle' or 'nearest'"):
        reuse_experiment("nav2d", lib, targets, correct_source="closest")


@pytest.mark.parametrize("settings, message", [
    ({"episodes": 0}, "episodes must be a positive integer"),
    ({"trials": 2.5}, "trials must be a positive integer"),
    ({"oracle_episodes": True}, "oracle_episodes must be a positive integer"),
    ({"seed": 0.5}, "seed must be an integer"),
    ({"gamma": 0.0}, r"gamma must be a number in \(0, 1\]"),
    ({"eps_u": -1.0}, "eps_u must be None, 'auto' or a finite number > 0"),
    ({"eps_u": "none"}, "eps_u must be None, 'auto' or a finite number > 0"),
    ({"bpr_selection": "best"}, "bpr_selection must be 'expected_return', "),
    ({"tie_break": "last"}, "tie_break must be 'random' or 'first'"),
    ({"compact": "yes"}, "compact must be None, True or False"),
])
def test_reuse_protocol_refuses_settings_out_of_range(settings, message):
    from torchrl_bpr.experiments import ReuseProtocol

    with pytest.raises(ValueError, match=message):
        ReuseProtocol(**settings)


def test_every_committed_results_file_has_a_belief_reader():
    """The reuse and sample-size files of docs/results hold the belief in every shape it has
    had; each reads back as a BeliefConfig's record."""
    from torchrl_bpr import BeliefConfig
    from torchrl_bpr.experiments.results import recorded_belief

    read = {}
    for path in sorted((ROOT / "docs" / "results").glob("*/results.json")):
        results = json.loads(path.read_text())
        if results.get("recipe") in ("reuse", "sample_size"):
            read[path.parent.name] = BeliefConfig.from_dict(recorded_belief(results["config"]))
    assert read["reuse-nav2d"] == BeliefConfig()
    assert read["floor-nav2d"] == BeliefConfig(evidence_cap=None, floor=1e-6)
    assert read["paper-rule-nav2d"] == BeliefConfig(evidence_cap=None)
    # a Humanoid reuse file written before the cap existed (kept as test data)
    old = json.loads((ROOT / "tests" / "data" / "reuse_results_before_the_cap.json").read_text())
    assert BeliefConfig.from_dict(recorded_belief(old["config"])) == BeliefConfig(evidence_cap=None)


def test_summary_statistics_by_hand():
    returns = torch.tensor([[[-60.0, -50.0], [-40.0, -50.0]], [[-10.0, -10.0], [-30.0, -30.0]]])
    s = summarise_returns(returns, seed=0)
    run_means = torch.tensor([-55.0, -45.0, -10.0, -30.0])
    assert s["mean_return"] == pytest.approx(-35.0)
    assert s["stderr"] == pytest.approx(run_means.std().item() / 2)
    assert s["per_episode_mean"] == [-35.0, -35.0]
    assert s["per_target_mean"] == [-50.0, -20.0]
    assert s["ci95"][0] <= -35.0 <= s["ci95"][1]
    assert summarise_returns(returns, seed=0) == s  # the bootstrap is seeded


def test_identification_and_selection_rates_by_hand():
    # Run 0: argmax 0, 1, 1 | 1 (two episodes) with correct 1 -> identified at step 2.
    # Run 1: argmax 1, 0 and then the run ends (padding) with correct 1 -> not identified.
    b = torch.tensor([[[0.9, 0.1], [0.2, 0.8], [0.3, 0.7], [0.1, 0.9]],
                      [[0.4, 0.6], [0.7, 0.3], [float("nan")] * 2, [float("nan")] * 2]])
    episode = torch.tensor([[0, 0, 0, 1], [0, 0, -1, -1]])
    steps = identification_steps(b, episode >= 0, torch.tensor([1, 1]))
    assert steps[0].item() == 2.0 and steps[1].isnan()
    index = torch.tensor([[0, 0, 1, 1], [1, 1, -1, -1]])
    rates = selection_rates(index, episode, 2, torch.tensor([1, 0]))
    assert rates["correct_policy_step_rate"] == pytest.approx(2 / 6)
    assert rates["first_episode_step_rate"] == pytest.approx(1 / 5)
    assert rates["final_correct_rate"] == pytest.approx(0.5)


def test_targets_file_formats_and_nearest_source(tmp_path):
    assert load_targets("nav2d")[0] == {"goal": (10.5, 10.0)}
    f = tmp_path / "t.json"
    f.write_text(json.dumps([[1.1, 1.1, 60], {"goal": [0.9, 0.9], "gear": 40}]))
    assert load_targets("ant", f) == [{"goal": (1.1, 1.1), "gear": 60.0},
                                      {"goal": (0.9, 0.9), "gear": 40}]
    f.write_text(json.dumps([[1.0]]))
    with pytest.raises(ValueError, match="3 numbers"):
        load_targets("ant", f)
    from torchrl_bpr import envs

    ant = envs.get_domain("ant")
    assert nearest_source("ant", ant.near_targets, ant.sources).tolist() == [0, 0, 1, 1, 2, 2, 3, 3,
                                                                            0, 1, 2, 3]
    nav = envs.get_domain("nav2d")
    assert nearest_source("nav2d", nav.near_targets, nav.sources).tolist() == [0, 0, 1, 1, 2, 2, 3,
                                                                              3, 0, 1, 2, 3]


def test_targets_file_refuses_unknown_and_non_finite_parameters(tmp_path):
    f = tmp_path / "t.json"
    f.write_text(json.dumps([{"goal": [1, 2], "gaol": 3}]))
    with pytest.raises(ValueError, match=r"target 0 .*unknown \['gaol'\]"):
        load_targets("nav2d", f)
    f.write_text(json.dumps([{"goal": [1, 2]}, {"goal": [1, 2], "goal_tolerance": 5}]))
    with pytest.raises(ValueError, match=r"target 1 .*unknown \['goal_tolerance'\]"):
        load_targets("nav2d", f)
    f.write_text('[[NaN, 1.0]]')
    with pytest.raises(ValueError, match="'goal' must be 2 finite numbers"):
        load_targets("nav2d", f)
    f.write_text(json.dumps([[1.0, "x", 60]]))
    with pytest.raises(ValueError, match="'goal' must be 2 finite numbers"):
        load_targets("ant", f)


def test_reuse_experiment_refuses_a_target_with_an_unknown_parameter(library_dir):
    from torchrl_bpr import PolicyLibrary

    with pytest.raises(ValueError, match=r"unknown \['gaol'\]"):
        reuse_experiment("nav2d", PolicyLibrary.load(library_dir),
                         [{"goal": (1.0, 2.0), "gaol": 3}], episodes=1, trials=1)


def test_results_record_every_target_parameter_by_name(reuse_results, tmp_path):
    on_disk = json.loads((reuse_results[1] / "results.json").read_text())
    assert on_disk["target_params"] == [{"goal": t} for t in TARGETS]
    assert on_disk["targets"] == TARGETS  # the flat vectors stay as they were
    from torchrl_bpr.experiments.results import target_params

    assert target_params("ant", [{"goal": (1.1, 1.1), "gear": 60}]) == [
        {"goal": [1.1, 1.1], "gear": 60.0}]
    bad = copy.deepcopy(on_disk)
    bad["target_params"] = bad["target_params"][:1]
    with pytest.raises(ValueError, match="target_params"):
        validate_results(bad)


def test_validate_results_names_the_problems(reuse_results):
    results = copy.deepcopy(reuse_results[0])
    validate_results(results, required_methods=["ours"])
    del results["methods"]["ours"]["correct_source_rate"]
    results["methods"]["bpr"]["per_episode_mean"] = [1.0]
    del results["wall_seconds"]
    with pytest.raises(ValueError) as err:
        validate_results(results, required_methods=["ours", "ops_drl"])
    message = str(err.value)
    for part in ("wall_seconds", "correct_source_rate", "per_episode_mean has 1 entries"):
        assert part in message


@pytest.mark.parametrize("name", ["experiments.protocol", "experiments.reuse",
                                  "experiments.protocol_config", "experiments.observation_model",
                                  "experiments.stats", "experiments.results",
                                  "experiments.plots", "testing.toy", "experiments.cli"])
def test_docstring_examples(name):
    import doctest

    module = importlib.import_module(f"torchrl_bpr.{name}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_reuse_results_record_their_host_and_comparisons_leave_it_out(reuse_results):
    from torchrl_bpr.experiments.results import without_timings

    _, out, _ = reuse_results
    recorded = json.loads((out / "results.json").read_text())
    assert recorded["host"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    other = {**recorded, "host": {**recorded["host"], "cpu_capability": "AVX512"}}
    assert without_timings(other) == without_timings(recorded)
    assert "host" not in without_timings(recorded)


def test_beliefs_file_is_tied_to_its_results_json(reuse_results, tmp_path, monkeypatch):
    from torchrl_bpr.experiments import results as results_module
    from torchrl_bpr.experiments.results import read_results_file, write_results

    _, out, _ = reuse_results
    recorded = json.loads((out / "results.json").read_text())["files"]
    assert set(recorded) == {"beliefs.pt"}
    beliefs = read_results_file(out, "beliefs.pt")
    assert beliefs["belief"].ndim == 3 and beliefs["trials"] == 2
    # a second run killed after its beliefs.pt but before its results.json
    run = tmp_path / "run"
    first = json.loads((out / "results.json").read_text())
    write_results(first, run, files={"beliefs.pt": {"belief": torch.zeros(2)}})
    monkeypatch.setattr(results_module, "atomic_write_text",
                        lambda *a: (_ for _ in ()).throw(KeyboardInterrupt("killed")))
    with pytest.raises(KeyboardInterrupt):
        write_results(first, run, files={"beliefs.pt": {"belief": torch.ones(2)}})
    monkeypatch.undo()
    assert sorted(p.name for p in run.iterdir()) == ["beliefs.pt", "results.json"]
    with pytest.raises(ValueError, match="written by another run"):
        read_results_file(run, "beliefs.pt")
