from __future__ import annotations

import hashlib
import json
import os
import re
import shutil

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_bpr._library_io as library_io
import torchrl_bpr.library as library_module
from torchrl_bpr import (
    BPRActorSelector,
    GPConfig,
    MLPConfig,
    PolicyLibrary,
    TransitionSignal,
    make_policy,
)
from torchrl_bpr.testing.synthetic import linear_gaussian_transitions

MATRICES = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]])]
SIG = TransitionSignal(2, 2, targets=("reward", "next_observation"))
CFG = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
       "high": [1.0, 1.0], "num_cells": [8]}


def build(kind="gp", n=2, **config):
    lib = PolicyLibrary(SIG, likelihood=kind, likelihood_config=config, domain="synthetic")
    for j in range(n):
        lib.expand(f"task{j}", {"matrix": MATRICES[j].tolist()}, make_policy(CFG), CFG,
                   linear_gaussian_transitions(MATRICES[j], 60, seed=j))
    return lib


def probe():
    return linear_gaussian_transitions(MATRICES[1], 9, seed=99)


@pytest.mark.parametrize("kind, config", [("gp", {}), ("gp", {"factor_dtype": "float32"}),
                                          ("mlp", {"num_cells": [16], "steps": 20})])
def test_round_trip_predicts_bit_for_bit(tmp_path, kind, config):
    lib = build(kind, **config)
    td = probe()
    ll = lib.likelihood().log_likelihood(td)
    actions = [p(td.clone())["action"] for p in lib.policies]
    lib.save(tmp_path / "lib")
    loaded = PolicyLibrary.load(tmp_path / "lib")
    assert loaded.likelihood_config == lib.likelihood_config
    assert loaded.names == lib.names and loaded.domain == "synthetic"
    assert loaded[0].params == {"matrix": MATRICES[0].tolist()}
    assert torch.equal(loaded.likelihood().log_likelihood(td), ll)
    for p, a in zip(loaded.policies, actions):
        assert torch.equal(p(td.clone())["action"], a)
    assert torch.equal(loaded[1].transitions["next", "observation"],
                       lib[1].transitions["next", "observation"])


def test_expand_leaves_existing_entries_untouched(tmp_path):
    lib = build(n=2)
    td = probe()
    before = lib.likelihood().log_likelihood(td)
    weights = [{k: v.clone() for k, v in p.state_dict().items()} for p in lib.policies]
    lib.save(tmp_path / "lib")
    lib = PolicyLibrary.load(tmp_path / "lib")
    lib.expand("task2", {}, make_policy(CFG), CFG, linear_gaussian_transitions(MATRICES[2], 60))
    after = lib.likelihood().log_likelihood(td)
    assert after.shape == (9, 3) and torch.equal(after[:, :2], before)
    for p, w in zip(lib.policies[:2], weights):
        assert all(torch.equal(v, w[k]) for k, v in p.state_dict().items())
    lib.save(tmp_path / "lib")
    again = PolicyLibrary.load(tmp_path / "lib")
    assert torch.equal(again.likelihood().log_likelihood(td), after)


def test_save_replaces_atomically_and_a_crash_keeps_the_old_library(tmp_path, monkeypatch):
    path = tmp_path / "lib"
    build(n=2).save(path)
    bigger = build(n=3)
    calls = {"n": 0}
    real_write = library_io._write

    def failing_write(file, obj):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full")
        return real_write(file, obj)

    monkeypatch.setattr(library_io, "_write", failing_write)
    with pytest.raises(OSError, match="disk full"):
        bigger.save(path)
    monkeypatch.undo()
    assert len(PolicyLibrary.load(path)) == 2  # the old library, whole
    assert [p.name for p in tmp_path.iterdir()] == ["lib"]  # no temporary left behind
    bigger.save(path)
    assert len(PolicyLibrary.load(path)) == 3


def test_corrupt_missing_and_mismatched_files_are_named(tmp_path):
    path = build(n=2).save(tmp_path / "lib")
    model = path / "tasks/001/model.pt"
    good = model.read_bytes()
    model.write_bytes(good[:-10] + b"0123456789")
    with pytest.raises(ValueError, match="task 'task1' model is corrupt"):
        PolicyLibrary.load(path)
    model.unlink()
    with pytest.raises(FileNotFoundError, match="task 'task1' model is missing"):
        PolicyLibrary.load(path)
    model.write_bytes(good)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["format_version"] = 99
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="format version 99"):
        PolicyLibrary.load(path)
    manifest["format_version"] = 1
    manifest["signal"]["observation_dim"] = 5  # the models were fitted on 2-D observations
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="do not load"):
        PolicyLibrary.load(path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        PolicyLibrary.load(path)
    with pytest.raises(FileNotFoundError, match="manifest.json is missing"):
        PolicyLibrary.load(tmp_path / "nowhere")


def test_policy_weights_must_match_their_config(tmp_path):
    path = build(n=1).save(tmp_path / "lib")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["tasks"][0]["policy_config"]["num_cells"] = [32]
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="task 'task0' policy: weights do not match"):
        PolicyLibrary.load(path)


def test_refuses_to_overwrite_a_foreign_directory(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not a policy library"):
        build(n=1).save(tmp_path / "data")


def test_empty_library_and_duplicates_are_named():
    lib = PolicyLibrary(SIG)
    with pytest.raises(ValueError, match="empty"):
        lib.likelihood()
    with pytest.raises(ValueError, match="empty"):
        BPRActorSelector(lib)
    lib = build(n=1)
    with pytest.raises(ValueError, match="already has a task named"):
        lib.expand("task0", {}, make_policy(CFG), CFG, linear_gaussian_transitions(MATRICES[0], 5))
    with pytest.raises(ValueError, match="likelihood must be"):
        PolicyLibrary(SIG, likelihood="svm")


def test_selector_acts_with_the_argmax_policy_per_env():
    lib = build(n=3)
    selector = BPRActorSelector(lib)
    obs = torch.randn(4, 2)
    belief = torch.tensor([[0.1, 0.8, 0.1], [0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [0.2, 0.7, 0.1]],
                          dtype=torch.float64)
    out = selector(TensorDict(observation=obs, belief=belief, batch_size=[4]))
    assert torch.equal(out["policy_index"], torch.tensor([1, 0, 2, 1]))
    for i, j in enumerate([1, 0, 2, 1]):
        expected = lib.policies[j](TensorDict(observation=obs[i]))["action"]
        torch.testing.assert_close(out["action"][i], expected)
    single = selector(TensorDict(observation=obs[0], belief=belief[2]))
    assert single["policy_index"] == 2 and single["action"].shape == (2,)
    assert set(out.keys()) == {"observation", "belief", "policy_index", "action"}


def test_selector_sampling_follows_the_belief():
    selector = BPRActorSelector(build(n=2), selection="sample",
                                generator=torch.Generator().manual_seed(0))
    belief = torch.tensor([0.25, 0.75], dtype=torch.float64).expand(4000, 2)
    out = selector(TensorDict(observation=torch.zeros(4000, 2), belief=belief, batch_size=[4000]))
    assert abs(out["policy_index"].float().mean().item() - 0.75) < 0.03


def test_selector_errors_are_named():
    selector = BPRActorSelector(build(n=2))
    with pytest.raises(KeyError, match="BeliefTransform"):
        selector(TensorDict(observation=torch.zeros(2)))
    with pytest.raises(ValueError, match="3 entries but the selector holds 2"):
        selector(TensorDict(observation=torch.zeros(2), belief=torch.ones(3) / 3))
    with pytest.raises(ValueError, match="argmax"):
        BPRActorSelector(build(n=1), selection="greedy")


class _CreatesMarker:
    """Unpickling it creates ``marker``: it stands for any code a crafted file would run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _reseal(path):
    """Recompute the manifest checksums, so that only the loader stands between a planted
    file and the code in it."""
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["checksums"] = {rel: hashlib.sha256((path / rel).read_bytes()).hexdigest()
                             for rel in manifest["checksums"]}
    (path / "manifest.json").write_text(json.dumps(manifest))


def test_no_library_file_runs_code_on_load(tmp_path):
    pristine = build(n=2).save(tmp_path / "pristine")
    marker = tmp_path / "marker"
    files = sorted(p.relative_to(pristine).as_posix() for p in pristine.rglob("*") if p.is_file())
    assert len(files) == 7  # the manifest and policy/model/transitions of two tasks
    for rel in files:
        path = tmp_path / "lib"
        shutil.rmtree(path, ignore_errors=True)
        shutil.copytree(pristine, path)
        torch.save(_CreatesMarker(marker), path / rel)
        if rel != "manifest.json":
            _reseal(path)
        with pytest.raises(ValueError) as err:
            PolicyLibrary.load(path)
        assert str(path / rel) in str(err.value), (rel, str(err.value))
        assert not marker.exists(), rel


def test_save_refuses_a_folder_with_someone_elses_manifest(tmp_path):
    folder = tmp_path / "project"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"name": "my web app", "version": 3}))
    (folder / "index.html").write_text("<html/>")
    with pytest.raises(FileExistsError, match="not a readable"):
        build(n=1).save(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["index.html", "manifest.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["project"]


def test_save_keeps_results_json_and_refuses_other_files(tmp_path):
    path = build(n=1).save(tmp_path / "lib")
    (path / "results.json").write_text('{"sources": []}')
    build(n=2).save(path)  # a library plus a recipe's results.json: replaced, results kept
    assert (path / "results.json").read_text() == '{"sources": []}'
    assert len(PolicyLibrary.load(path)) == 2
    (path / "tasks" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="tasks/notes.txt"):
        build(n=1).save(path)
    assert (path / "tasks" / "notes.txt").read_text() == "mine"
    assert len(PolicyLibrary.load(path)) == 2


def _interrupted_save(tmp_path, *, new_complete=True):
    """The state a save killed between its two renames leaves: no ``lib``, the old library as
    ``.lib.old-*`` and the new one as ``.lib.tmp-*``."""
    path = build(n=1).save(tmp_path / "lib")
    new = build(n=3).save(tmp_path / "new")
    if not new_complete:
        (new / "manifest.json").unlink()  # killed before the manifest was written
    for folder in (path, new):  # what the save writes into both before its renames
        (folder / library_module.SAVE_MARKER).write_text(library_module.FORMAT + "\n")
    os.replace(path, tmp_path / ".lib.old-1234abcd")
    os.replace(new, tmp_path / ".lib.tmp-5678abcd")
    return path


def test_load_finishes_a_save_killed_between_its_renames(tmp_path):
    path = _interrupted_save(tmp_path)
    assert PolicyLibrary.load(path).names == ["task0", "task1", "task2"]
    assert [p.name for p in tmp_path.iterdir()] == ["lib"]


def test_load_puts_back_the_old_library_when_the_new_one_is_partial(tmp_path):
    path = _interrupted_save(tmp_path, new_complete=False)
    assert PolicyLibrary.load(path).names == ["task0"]
    assert [p.name for p in tmp_path.iterdir()] == ["lib"]


def test_save_removes_stale_temporary_folders(tmp_path, monkeypatch):
    path = build(n=1).save(tmp_path / "lib")
    real_replace = os.replace

    def killed_after_first_rename(src, dst):
        real_replace(src, dst)
        if ".old-" in str(dst):
            raise SystemExit("killed")

    # a kill also skips the cleanup: rmtree does nothing while the save dies
    monkeypatch.setattr(library_io.os, "replace", killed_after_first_rename)
    monkeypatch.setattr(library_io.shutil, "rmtree", lambda *a, **k: None)
    with pytest.raises(SystemExit):
        build(n=2).save(path)
    monkeypatch.undo()
    assert not path.exists() and len(list(tmp_path.iterdir())) == 2
    (tmp_path / ".lib.tmp-deadbeef").mkdir()  # a partial write of an earlier kill
    build(n=3).save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["lib"]
    assert len(PolicyLibrary.load(path)) == 3


def _edit_manifest(path, edit):
    manifest = json.loads((path / "manifest.json").read_text())
    edit(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m["tasks"][0].pop("files"), r"task entry 0 lacks \['files'\]"),
    (lambda m: m["tasks"][1].pop("name"), r"task entry 1 lacks \['name'\]"),
    (lambda m: m["tasks"].append("task9"), "task entry 2 is a str, not a dict"),
    (lambda m: m["tasks"][1].update(name="task0"), "two task entries are named 'task0'"),
    (lambda m: m["tasks"][0]["files"].update(policy="../x.pt"), "outside"),
    (lambda m: m["tasks"][0]["files"].update(policy="/etc/passwd"), "outside"),
    (lambda m: m["tasks"][0]["files"].pop("model"), "'files' must name policy, model"),
    (lambda m: m["tasks"][0].update(params=[1]), "'params' must be a dict"),
    (lambda m: m.update(tasks={"a": 1}), "'tasks' must be a list"),
])
def test_malformed_manifests_are_named(tmp_path, edit, match):
    path = build(n=2).save(tmp_path / "lib")
    _edit_manifest(path, edit)
    with pytest.raises(ValueError, match="malformed manifest") as err:
        PolicyLibrary.load(path)
    assert re.search(match, str(err.value)), str(err.value)


def test_a_symlink_out_of_the_library_is_refused(tmp_path):
    path = build(n=1).save(tmp_path / "lib")
    outside = tmp_path / "outside.pt"
    os.replace(path / "tasks/000/policy.pt", outside)
    (path / "tasks/000/policy.pt").symlink_to(outside)
    with pytest.raises(ValueError, match="malformed manifest.*symlink"):
        PolicyLibrary.load(path)


def test_likelihood_config_is_a_dict_or_the_config_and_is_kept_typed(tmp_path):
    settings = {"num_cells": [16], "steps": 20, "variance": 0.5}
    by_dict, by_config = build("mlp", **settings), PolicyLibrary(
        SIG, likelihood="mlp", likelihood_config=MLPConfig(**settings))
    assert by_dict.likelihood_config == by_config.likelihood_config == MLPConfig(**settings)
    assert PolicyLibrary(SIG).likelihood_config == GPConfig()
    path = by_dict.save(tmp_path / "lib")
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["format_version"] == 1
    assert manifest["likelihood"] == {"kind": "mlp", "config": MLPConfig(**settings).to_dict()}
    assert PolicyLibrary.load(path).likelihood_config == MLPConfig(**settings)
    with pytest.raises(TypeError, match="must be a GPConfig or a dict, got MLPConfig"):
        PolicyLibrary(SIG, likelihood="gp", likelihood_config=MLPConfig())
    with pytest.raises(ValueError, match=r"unknown GPConfig keys \['steps'\]"):
        PolicyLibrary(SIG, likelihood="gp", likelihood_config={"steps": 20})


def test_a_manifest_holding_only_the_given_settings_loads_the_same(tmp_path):
    """Libraries saved before the settings were typed list only those given."""
    lib = build(noise=0.2, lengthscale=1.5)
    td = probe()
    ll = lib.likelihood().log_likelihood(td)
    path = lib.save(tmp_path / "lib")
    _edit_manifest(path, lambda m: m["likelihood"].update(
        config={"noise": 0.2, "lengthscale": 1.5}))
    loaded = PolicyLibrary.load(path)
    assert loaded.likelihood_config == GPConfig(noise=0.2, lengthscale=1.5)
    assert torch.equal(loaded.likelihood().log_likelihood(td), ll)


def test_an_unknown_likelihood_setting_in_a_manifest_is_named(tmp_path):
    path = build(n=1).save(tmp_path / "lib")
    _edit_manifest(path, lambda m: m["likelihood"]["config"].update(nosie=0.2))
    with pytest.raises(ValueError, match=r"malformed.*unknown GPConfig keys \['nosie'\]"):
        PolicyLibrary.load(path)


def test_qvalue_policy_breaks_exact_ties_into_one_action():
    # torchrl's one-hot marks every tied maximum; a tie must still give one action (the first)
    from torchrl_bpr.policies import make_policy

    policy = make_policy({"kind": "qvalue", "observation_dim": 4, "num_actions": 3,
                          "num_cells": [8]})
    for p in policy.parameters():
        torch.nn.init.zeros_(p)  # every Q-value ties
    action = policy(TensorDict(observation=torch.randn(5, 4), batch_size=[5]))["action"]
    assert (action.sum(-1) == 1).all() and (action[:, 0] == 1).all()


def test_selector_sampling_follows_the_exploration_type():
    # torchrl's convention (EGreedyModule): explore under RANDOM or with no type set, act
    # greedily under DETERMINISTIC / MODE / MEAN.
    selector = BPRActorSelector(build(n=2), selection="sample",
                                generator=torch.Generator().manual_seed(0))
    belief = torch.tensor([0.25, 0.75], dtype=torch.float64).expand(2000, 2)
    td = TensorDict(observation=torch.zeros(2000, 2), belief=belief, batch_size=[2000])
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(kind):
            assert (selector(td.clone())["policy_index"] == 1).all()
    with set_exploration_type(ExplorationType.RANDOM):
        drawn = selector(td.clone())["policy_index"].float().mean().item()
    assert abs(drawn - 0.75) < 0.04
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        forced = selector.select_index(belief, sample=True).float().mean().item()
    assert abs(forced - 0.75) < 0.04


def test_save_refuses_a_policy_load_could_not_rebuild(tmp_path):
    from tensordict.nn import TensorDictModule

    hand_made = TensorDictModule(lambda s: -s, in_keys=["observation"], out_keys=["action"])
    lib = build(n=1)
    lib.expand("hand-made", {}, hand_made, {"kind": "hand-made"},
               linear_gaussian_transitions(MATRICES[1], 60, seed=1))
    with pytest.raises(ValueError, match=r"cannot save task 'hand-made'.*kind must be one of"):
        lib.save(tmp_path / "lib")
    assert not (tmp_path / "lib").exists()
    wrong_size = build(n=1)
    wrong_size.tasks[0].policy_config = {**CFG, "num_cells": [32]}
    with pytest.raises(ValueError, match="cannot save task 'task0'.*weights do not match"):
        wrong_size.save(tmp_path / "lib")
    assert not (tmp_path / "lib").exists()


def test_loaded_policies_are_frozen_and_the_belief_builds_no_graph(tmp_path):
    from torchrl.envs import TransformedEnv

    from torchrl_bpr import BeliefTransform
    from torchrl_bpr.testing.synthetic import LinearGaussianEnv

    lib = PolicyLibrary.load(build(n=2).save(tmp_path / "lib"))
    assert not any(p.requires_grad for policy in lib.policies for p in policy.parameters())
    env = TransformedEnv(LinearGaussianEnv(MATRICES[0], max_steps=5),
                         BeliefTransform(lib.likelihood()))
    rollout = env.rollout(5, BPRActorSelector(lib))
    assert not rollout["action"].requires_grad
    assert not rollout["next", "belief"].requires_grad


def test_an_env_of_another_family_is_named_by_the_library_family():
    from torchrl.envs import TransformedEnv

    from torchrl_bpr import BeliefTransform
    from torchrl_bpr.testing.synthetic import LinearGaussianEnv

    lib = build(n=2)  # domain "synthetic", 2-D observations
    env = TransformedEnv(LinearGaussianEnv(torch.eye(3)), BeliefTransform(lib.likelihood()))
    with pytest.raises(ValueError, match="'synthetic' library's likelihood was built for "
                                         "observation_dim 2: is the env of the library's task"):
        _ = env.observation_spec
