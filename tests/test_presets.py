"""Task families as data: the TaskFamily contract, the registry and resolver, and every recipe end
to end on a family defined in a user's own module (Pendulum-v1 with two gravities)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

import torchrl_bpr
from torchrl_bpr import PolicyLibrary, envs
from torchrl_bpr.experiments.results import validate_results
from torchrl_bpr.presets import (
    SourceTraining,
    TaskFamily,
    domain_help,
    get_family,
    register_domain,
    registered_names,
    registry,
    same_family,
)

ROOT = Path(__file__).resolve().parents[1]
MODULE = "bpr_test_user_families"  # unique: an imported module stays in sys.modules
SPEC = f"{MODULE}:PENDULUM"
USER_MODULE = '''
from torchrl_bpr.presets import SourceTraining, TaskFamily

PENDULUM = TaskFamily(
    name="pendulum-gravity",
    env_id="Pendulum-v1",
    param_names=("g",),
    sources=[{"g": 2.0}, {"g": 20.0}],
    near_targets=[{"g": 2.5}, {"g": 18.0}],
    far_targets=[{"g": 10.0}],
    signal=("next_observation",),
    max_steps=50,
    training=SourceTraining(frames=400, init_random_frames=200, batch_size=32, num_cells=(16,),
                            samples=120, model_samples=60, eval_episodes=1,
                            trainer_eval_episodes=1),
)
NOT_A_FAMILY = 3
'''
FAST = ["--trials", "1", "--episodes", "2", "--oracle-episodes", "1", "--quiet", "--no-plots"]


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def user_dir(tmp_path_factory):
    """A folder holding the user's module and, trained there by the recipe, its library."""
    path = tmp_path_factory.mktemp("user")
    (path / f"{MODULE}.py").write_text(USER_MODULE)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(path)
        load_recipe("train_sources").main(["--domain", SPEC, "--out", "lib", "--no-progress"])
    yield path
    sys.modules.pop(MODULE, None)


# -- the contract -------------------------------------------------------------------------------
def test_dims_and_episode_limit_are_read_from_gymnasium():
    family = TaskFamily(name="p", env_id="Pendulum-v1", param_names=("g",),
                        sources=[{"g": 2.0}], signal=("next_observation",))
    assert (family.observation_dim, family.action_dim, family.discrete_actions) == (3, 1, False)
    assert family.max_steps == 200 and family.display_name == "p"
    assert family.near_targets == [] and family.eps_u is None and family.solved is None
    # max_steps of an id registered elsewhere becomes the TimeLimit of the envs built
    short = dataclasses.replace(family, max_steps=7)
    assert envs.make(short, g=2.0).rollout(100).shape == (7,)
    assert envs.make_gym(short, g=2.0).spec.max_episode_steps == 7


def test_family_checks_its_fields():
    base = dict(name="p", env_id="Pendulum-v1", param_names=("g",), sources=[{"g": 2.0}],
                signal=("next_observation",), observation_dim=3, action_dim=1,
                discrete_actions=False)
    TaskFamily(**base)
    with pytest.raises(ValueError, match="signal"):
        TaskFamily(**{**base, "signal": ("rewards",)})
    with pytest.raises(ValueError, match=r"missing \['g'\]"):
        TaskFamily(**{**base, "near_targets": [{"G": 2.0}]})
    with pytest.raises(ValueError, match="without ':'"):
        TaskFamily(**{**base, "name": "a:b"})
    with pytest.raises(ValueError, match="needs max_steps"):
        TaskFamily(**{**base, "env_id": "x/Y-v0", "entry_point": "m:C"})
    with pytest.raises(ValueError, match="'td3' or 'dqn'"):
        SourceTraining(algo="ppo")
    t = SourceTraining(frames=100, max_frames=50, samples=10, model_samples=20)
    assert (t.max_frames, t.model_samples) == (100, 10)
    assert "lr" not in t.to_dict() and t.to_dict()["num_cells"] == [256, 256]
    with pytest.raises(ValueError, match="td3_update is for algo='td3'"):
        SourceTraining(algo="dqn", td3_update="plain")
    with pytest.raises(ValueError, match=r"td3_update is one of \('torchrl', 'plain'\)"):
        SourceTraining(td3_update="fast")
    assert "td3_update" not in t.to_dict()


def test_param_ranges_are_checked_and_refuse_the_familys_own_tasks_outside_them():
    base = dict(name="p", env_id="Pendulum-v1", param_names=("g",), sources=[{"g": 2.0}],
                signal=("next_observation",), observation_dim=3, action_dim=1,
                discrete_actions=False)
    family = TaskFamily(**base, param_ranges={"g": (0.0, 30.0)})
    assert family.param_ranges == {"g": (0.0, 30.0)}
    assert family.check_task({"g": 30.0}) == {"g": 30.0}  # the range is closed
    with pytest.raises(ValueError, match=r"p task parameter 'g' must lie in \[0, 30\], got 1e\+30"):
        family.check_task({"g": 1e30})
    with pytest.raises(ValueError, match=r"p task parameter 'g' must lie in \[0, 30\], got -1"):
        envs.make(family, g=-1.0)
    with pytest.raises(ValueError, match=r"'g' must lie in \[0, 1\]"):
        TaskFamily(**base, param_ranges={"g": (0.0, 1.0)})  # its source g=2 is outside
    with pytest.raises(ValueError, match=r"names 'G', which is not one of the parameters"):
        TaskFamily(**base, param_ranges={"G": (0.0, 1.0)})
    for bad in [(5.0, 5.0), (1.0,), (0.0, float("nan")), ("0", "30")]:
        with pytest.raises(ValueError, match=r"param_ranges\['g'\] must be \(low, high\)"):
            TaskFamily(**base, param_ranges={"g": bad})


def test_every_builtin_family_bounds_every_parameter():
    for name in ("nav2d", "cartpole", "lunarlander", "ant", "humanoid"):
        family = get_family(name)
        assert set(family.param_ranges) == set(family.param_names), name
        for low, high in family.param_ranges.values():
            assert math.isfinite(low) and math.isfinite(high), name


def test_a_family_pins_its_td3_step_and_others_get_the_trainers_default():
    from torchrl_bpr.sources import trainer_config
    from torchrl_bpr.trainers import TD3Config

    assert TD3Config().update == "plain"
    for name in ("nav2d", "lunarlander"):  # their committed libraries' step
        family = get_family(name)
        assert family.training.td3_update == "torchrl", name
        assert trainer_config(name, family.training, seed=0).update == "torchrl", name
    for name in ("ant", "humanoid"):  # their libraries are trained with the default step
        family = get_family(name)
        assert family.training.td3_update is None, name
        assert trainer_config(family, family.training, seed=0).update == "plain", name
    user = dataclasses.replace(get_family("nav2d"), name="nav2d-user", training=dataclasses.replace(
        get_family("nav2d").training, td3_update=None))
    assert trainer_config(user, user.training, seed=0).update == "plain"


def test_builtin_families_keep_their_settings():
    assert registered_names()[:5] == ["nav2d", "cartpole", "lunarlander", "ant", "humanoid"]
    nav, cart, lunar = get_family("nav2d"), get_family("cartpole"), get_family("lunarlander")
    assert (nav.eps_u, nav.novelty_margin, nav.training.exploration) == (50.0, 250.0, 0.3)
    assert nav.solved({"terminated_rate": 1.0}) and not nav.solved({"terminated_rate": 0.9})
    assert cart.training.algo == "dqn" and cart.discrete_actions
    assert cart.solved({"mean_return": 95})
    assert lunar.training.seed_offsets == {2: 2} and lunar.training.keep_best
    ant = get_family("ant")
    assert ant.solved({"success_rate": 0.9}) and not ant.solved({"success_rate": 0.8})
    assert ant.training.confirm_heldout and get_family("humanoid").likelihood == "mlp"
    humanoid = get_family("humanoid")
    assert humanoid.solved({"success_rate": 1.0}) and humanoid.training.confirm_heldout
    # the target-tuned observation model is a labelled variant, not the family's own
    tuned = get_family("torchrl_bpr.presets.humanoid:TARGET_TUNED")
    assert tuned.name == "humanoid-target-tuned" and tuned.sources == humanoid.sources
    assert humanoid.likelihood_config == {"variance": 1.0} != tuned.likelihood_config


# -- the registry -------------------------------------------------------------------------------
def test_register_domain(monkeypatch):
    monkeypatch.setattr(registry, "_FAMILIES", dict(registry._FAMILIES))
    mine = dataclasses.replace(get_family("nav2d"), name="nav2d-mine", eps_u=1.0)
    assert torchrl_bpr.register_domain(mine) is mine
    assert register_domain(mine) is mine  # the same family again: a no-op
    assert get_family("nav2d-mine") is mine and "nav2d-mine" in domain_help()
    with pytest.raises(ValueError, match="a different task family is registered as 'nav2d'"):
        register_domain(dataclasses.replace(mine, name="nav2d"))
    with pytest.raises(TypeError, match="takes a TaskFamily, got dict"):
        register_domain({"name": "x"})
    assert same_family("nav2d", "torchrl_bpr.presets.nav2d:FAMILY")
    assert not same_family("nav2d", "nav2d-mine") and not same_family("nav2d", None)


def test_resolver_errors_name_the_module_and_attribute(tmp_path, monkeypatch):
    (tmp_path / "bpr_test_bad_families.py").write_text("X = 1\n")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="Unknown domain 'walker'; valid domains are 'nav2d'"):
        get_family("walker")
    with pytest.raises(ValueError, match="cannot import the module 'bpr_no_such_module'"):
        get_family("bpr_no_such_module:F")
    with pytest.raises(ValueError, match="'bpr_test_bad_families' .* has no attribute 'F'"):
        get_family("bpr_test_bad_families:F")
    with pytest.raises(ValueError, match="bpr_test_bad_families.X is a int, not a TaskFamily"):
        get_family("bpr_test_bad_families:X")
    with pytest.raises(ValueError, match="write 'module:ATTR'"):
        get_family(":F")
    assert str(tmp_path) not in sys.path  # on sys.path for the import only
    sys.modules.pop("bpr_test_bad_families", None)


# -- every recipe on the user's family ----------------------------------------------------------
@pytest.mark.slow
def test_train_sources_on_a_user_family(user_dir):
    library = PolicyLibrary.load(user_dir / "lib")
    assert library.domain == SPEC  # a later recipe call resolves it again
    assert library.names == ["pendulum-gravity-0", "pendulum-gravity-1"]
    assert [t.params for t in library.tasks] == [{"g": 2.0}, {"g": 20.0}]
    assert library.signal.observation_dim == 3 and library[0].transitions.shape == (120,)
    results = json.loads((user_dir / "lib" / "results.json").read_text())
    assert results["domain"] == SPEC and results["config"]["frames"] == 400
    assert results["sources"][0]["solved"] is None  # the family has no solved rule
    assert len(results["cross_task_returns"]["mean_return"]) == 2


@pytest.mark.slow
def test_reuse_on_a_user_family(user_dir, monkeypatch):
    monkeypatch.chdir(user_dir)
    results = load_recipe("reuse").main(["--domain", SPEC, "--library", "lib", "--out", "out",
                                         "--bpr-model-episodes", "2", "--correct-source",
                                         "nearest", *FAST])
    on_disk = json.loads((user_dir / "out" / "results.json").read_text())
    validate_results(on_disk, required_methods=["ours", "bpr", "pr_drl", "ops_drl", "oracle"])
    assert on_disk["domain"] == SPEC and on_disk["target_params"] == [{"g": 2.5}, {"g": 18.0}]
    ours = results["methods"]["ours"]
    # g = 2.5 is identified as the g = 2 source and g = 18 as the g = 20 one
    assert ours["correct_source_rate"] == 1.0 and ours["identification_steps_median"] is not None
    assert results["belief_example"]["source_names"] == ["pendulum-gravity-0",
                                                         "pendulum-gravity-1"]


@pytest.mark.slow
def test_sample_size_on_a_user_family(user_dir, monkeypatch):
    monkeypatch.chdir(user_dir)
    results = load_recipe("sample_size").main(["--domain", SPEC, "--library", "lib", "--out",
                                               "size", "--sizes", "20", "60", *FAST])
    assert set(results["methods"]) == {"ours_n20", "ours_n60", "oracle"}
    assert "correct_source_rate" in results["methods"]["ours_n60"]


@pytest.mark.slow
def test_continual_on_a_user_family(user_dir, monkeypatch):
    monkeypatch.chdir(user_dir)
    results = load_recipe("continual").main([
        "--domain", SPEC, "--library", "lib", "--out", "continual", "--trials", "1",
        "--episodes", "3", "--smoke", "--frames", "400", "--admit-worse", "--no-scratch",
        "--novelty", "threshold", "--no-plots", "--quiet"])
    validate_results(results, required_methods=["ours", "bpr"])
    assert results["target_params"] == [{"g": 10.0}]
    assert results["config"]["training"]["frames"] == 400
    assert "correct_source_rate" in results["methods"]["ours"]
    # the family has no novelty margin: a quarter of the largest own-task return's size
    assert results["config"]["margin"] == pytest.approx(
        max(0.25 * max(abs(r) for r in results["own_task_returns"]), 1.0))
    learned = [run["learning"][0]["name"] for run in results["runs"] if run["learned"]]
    assert all(name.startswith("pendulum-gravity-learned-") for name in learned)


@pytest.mark.slow
def test_model_check_on_a_user_family(user_dir, monkeypatch):
    monkeypatch.chdir(user_dir)
    result = load_recipe("model_check").main(["--library", "lib", "--count", "50",
                                              "--domain", "bpr_test_user_families:PENDULUM"])
    assert result["start"] == 60 and result["models"] == ["pendulum-gravity-0",
                                                          "pendulum-gravity-1"]
    for i, row in enumerate(result["tasks"]):
        assert max(range(2), key=row["mean_log_likelihood"].__getitem__) == i
