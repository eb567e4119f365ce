from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

import torchrl_bpr.library as library_module
from torchrl_bpr import BPRActorSelector, PolicyLibrary, TransitionSignal, make_policy
from torchrl_bpr.synthetic import linear_gaussian_transitions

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


@pytest.mark.parametrize("kind, config", [("gp", {}), ("mlp", {"num_cells": [16], "steps": 20})])
def test_round_trip_predicts_bit_for_bit(tmp_path, kind, config):
    lib = build(kind, **config)
    td = probe()
    ll = lib.likelihood().log_likelihood(td)
    actions = [p(td.clone())["action"] for p in lib.policies]
    lib.save(tmp_path / "lib")
    loaded = PolicyLibrary.load(tmp_path / "lib")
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
    real_write = library_module._write

    def failing_write(file, obj):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full")
        return real_write(file, obj)

    monkeypatch.setattr(library_module, "_write", failing_write)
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
