"""recipes/train_sources.py in a smoke configuration: trains, saves, resumes."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
from pathlib import Path

import pytest
import torch

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary
from torchrl_bpr.presets import SourceTraining, get_family, registry
from torchrl_bpr.trainers import evaluate_policy

RECIPE = Path(__file__).resolve().parent.parent / "recipes" / "train_sources.py"


def load_recipe():
    spec = importlib.util.spec_from_file_location("train_sources", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_train_sources_smoke_and_resume(tmp_path):
    recipe = load_recipe()
    out = tmp_path / "zoo" / "nav2d"
    # the family's fixed model: growing the library must keep the first task's bit for bit
    # (the selected model may change with the tasks it is chosen on)
    args = ["--domain", "nav2d", "--out", str(out), "--frames", "400", "--max-frames", "400", "--samples", "120",
            "--model-samples", "60", "--num-cells", "16", "--eval-episodes", "1",
            "--observation-model", "family", "--tasks", "0", "--no-progress"]
    recipe.main(args)
    library = PolicyLibrary.load(out)
    assert library.names == ["nav2d-0"] and library.domain == "nav2d"
    assert library[0].transitions.shape == (120,)
    assert library[0].model["train_x"].shape == (60, 4)  # fitted on the first 60 samples
    results = json.loads((out / "results.json").read_text())
    assert results["sources"][0]["frames"] == 400
    # the device is a fact of the run, beside the executor: not a training setting of the tasks
    assert results["config"]["device"] == "cpu" and results["config"]["executor"]["threads"]
    assert "device" not in results["sources"][0]["training"]
    assert "device" not in library.metadata["config"]
    # a second run adds the next task and keeps the first bit for bit
    before = library.likelihood().log_likelihood(library[0].transitions[:10])
    recipe.main([*args[:-2], "0", "1", "--no-progress"])
    library = PolicyLibrary.load(out)
    assert library.names == ["nav2d-0", "nav2d-1"]
    after = library.likelihood().log_likelihood(library[0].transitions[:10])
    assert torch.equal(after[:, :1], before)
    results = json.loads((out / "results.json").read_text())
    assert [s["name"] for s in results["sources"]] == ["nav2d-0", "nav2d-1"]
    # the cross-task matrix covers the whole library; its diagonal is each source's evaluation
    cross = results["cross_task_returns"]
    assert cross["policies"] == cross["tasks"] == ["nav2d-0", "nav2d-1"]
    assert len(cross["mean_return"]) == 2 and all(len(row) == 2 for row in cross["mean_return"])
    for i, src in enumerate(results["sources"]):
        assert cross["mean_return"][i][i] == src["mean_return"]
        # the held-out evaluation is the same policy on episode seeds that selected nothing
        heldout = src["heldout"]
        assert len(heldout["returns"]) == 1 and heldout["solved"] is (heldout["terminated_rate"] == 1.0)
        ev = evaluate_policy(functools.partial(envs.make, "nav2d", **src["params"]),
                                    library[i].policy, 1, seed=20_000 + i)
        assert ev["mean_return"] == heldout["mean_return"]
    # stopped between a library save and the results write: the entries come back from the
    # library, the cross-task matrix is measured again
    (out / "results.json").unlink()
    recipe.main([*args[:-2], "0", "1", "--no-progress"])
    again = json.loads((out / "results.json").read_text())
    assert [s["name"] for s in again["sources"]] == ["nav2d-0", "nav2d-1"]
    assert again["sources"][1]["frames"] == 400 and "cross_task_returns" in again
    assert again["cross_task_returns"]["mean_return"] == cross["mean_return"]
    # a library recorded before the held-out evaluation existed gets it on the next run
    for src in again["sources"]:
        del src["heldout"]
    (out / "results.json").write_text(json.dumps(again))
    recipe.main([*args[:-2], "0", "1", "--no-progress"])
    restored = json.loads((out / "results.json").read_text())
    assert [s["heldout"] for s in restored["sources"]] == [s["heldout"] for s in results["sources"]]


@pytest.mark.slow
def test_cartpole_smoke_uses_dqn(tmp_path):
    recipe = load_recipe()
    out = tmp_path / "cartpole"
    recipe.main(["--domain", "cartpole", "--out", str(out), "--frames", "500", "--max-frames", "500", "--samples", "50",
                 "--model-samples", "30", "--num-cells", "16", "--eval-episodes", "1", "--tasks",
                 "1", "--no-progress"])
    library = PolicyLibrary.load(out)
    assert library[0].policy_config["kind"] == "qvalue"
    assert library.signal.discrete and library[0].params == {"force": -5.0}


@pytest.mark.slow
def test_reseeded_source_trains_in_its_own_work_dir(tmp_path, monkeypatch):
    recipe = load_recipe()
    nav2d = get_family("nav2d")
    reseeded = dataclasses.replace(nav2d.training, seed_offsets={1: 7})
    monkeypatch.setitem(registry._FAMILIES, "nav2d", dataclasses.replace(nav2d, training=reseeded))
    out, work = tmp_path / "nav2d", tmp_path / "work"
    recipe.main(["--domain", "nav2d", "--out", str(out), "--work", str(work), "--frames", "200",
                 "--max-frames", "200", "--samples", "40", "--model-samples", "20", "--num-cells", "8",
                 "--eval-episodes", "1", "--tasks", "0", "1", "--no-progress"])
    # source 1 trains from seed 1007, not 1000, and never resumes the checkpoints of seed 1000
    assert sorted(p.name for p in work.iterdir()) == ["nav2d-0", "nav2d-1-seed1007"]
    results = json.loads((out / "results.json").read_text())
    assert [s["seed"] for s in results["sources"]] == [0, 1007]


@pytest.mark.slow
def test_a_library_saved_without_transitions_is_remade_by_sampling_and_fitting(tmp_path):
    recipe = load_recipe()
    out = tmp_path / "nav2d"
    recipe.main(["--domain", "nav2d", "--out", str(out), "--frames", "400", "--max-frames",
                 "400", "--samples", "90", "--model-samples", "40", "--num-cells", "16",
                 "--eval-episodes", "1", "--tasks", "0", "1", "--no-progress"])
    full = PolicyLibrary.load(out)
    record = full.metadata["observation_model"]
    assert record["setting"] == "selected" and record["tasks"] == ["nav2d-0", "nav2d-1"]
    assert json.loads((out / "results.json").read_text())["observation_model"] == record
    light = tmp_path / "light"
    full.save(light, transitions=False)
    assert not list(light.glob("tasks/*/transitions.pt"))
    assert all(t.transitions is None for t in PolicyLibrary.load(light).tasks)
    # no --frames: the family's budget, which must not be spent: nothing is trained
    recipe.main(["--domain", "nav2d", "--out", str(light), "--samples", "90",
                 "--model-samples", "40", "--tasks", "0", "1", "--no-progress",
                 "--work", str(tmp_path / "none")])
    assert not (tmp_path / "none").exists()
    remade = PolicyLibrary.load(light)
    for a, b in zip(full.tasks, remade.tasks):
        assert (a.transitions == b.transitions).all()  # the same samples, as made in one run
        for k, v in a.model.items():
            assert torch.equal(v, b.model[k]), k
    assert remade.metadata["observation_model"]["chosen"] == record["chosen"]


@pytest.mark.slow
def test_a_light_library_grown_by_another_run_is_the_one_made_in_one_run(tmp_path):
    """Sources 0 and 1 in one run, or source 0 saved light and source 1 added by a second run
    (the committed MuJoCo libraries were grown so): the light task's transitions are sampled
    again under every policy the library ends with, so the two libraries are the same."""
    recipe = load_recipe()
    common = ["--domain", "nav2d", "--frames", "400", "--max-frames", "400", "--samples",
              "90", "--model-samples", "40", "--num-cells", "16", "--eval-episodes", "1",
              "--no-progress"]
    work = tmp_path / "work"  # shared: the second build trains nothing it already has
    recipe.main([*common, "--out", str(tmp_path / "one"), "--work", str(work),
                 "--tasks", "0", "1"])
    recipe.main([*common, "--out", str(tmp_path / "first"), "--work", str(work),
                 "--tasks", "0"])
    PolicyLibrary.load(tmp_path / "first").save(tmp_path / "grown", transitions=False)
    recipe.main([*common, "--out", str(tmp_path / "grown"), "--work", str(work),
                 "--tasks", "0", "1"])
    one, grown = PolicyLibrary.load(tmp_path / "one"), PolicyLibrary.load(tmp_path / "grown")
    assert one.names == grown.names == ["nav2d-0", "nav2d-1"]
    for a, b in zip(one.tasks, grown.tasks):
        assert torch.equal(a.transitions.to_tensordict().get("observation"),
                           b.transitions.to_tensordict().get("observation")), a.name
        for k, v in a.model.items():
            assert torch.equal(v, b.model[k]), (a.name, k)


def test_a_learned_task_is_not_read_as_a_source_index():
    """Seeds derive from the family source index; a continual-learned task has none, and its
    name (``nav2d-learned-0``) must not parse as source 0."""
    from torchrl_bpr.library import PolicyLibrary as Library
    from torchrl_bpr.sources import complete_transitions, source_index, training_settings

    assert source_index("nav2d", "nav2d-3") == 3
    for name in ("nav2d-learned-0", "nav2d-7", "cartpole-0"):
        with pytest.raises(ValueError, match=rf"library task '{name}' is not one of the nav2d "
                                             "family's source tasks"):
            source_index("nav2d", name)

    class Task:  # what complete_transitions reads of a library task
        name, params, transitions = "nav2d-learned-0", {"goal": (0.0, 10.0)}, None

    class Light(Library):
        def __init__(self):
            pass
        tasks, policies, metadata = [Task()], [], {}

    with pytest.raises(ValueError, match="no source seed to resample its transitions"):
        complete_transitions("nav2d", Light(), training_settings("nav2d"), seed=0)


@pytest.mark.slow
def test_sources_trained_in_worker_processes_make_the_in_process_library(tmp_path):
    """--workers 2: each source policy trains in its own process (its checkpoints in its own
    folder under --work); the library's tensors are those of the run in this process."""
    recipe = load_recipe()
    args = ["--domain", "nav2d", "--frames", "400", "--max-frames", "400", "--samples", "60",
            "--model-samples", "30", "--num-cells", "8", "--eval-episodes", "1",
            "--observation-model", "family", "--tasks", "0", "1", "--threads", "1",
            "--no-progress"]
    here, there = tmp_path / "here" / "nav2d", tmp_path / "there" / "nav2d"
    recipe.main([*args, "--out", str(here)])
    results = recipe.main([*args, "--out", str(there), "--workers", "2"])
    assert results["config"]["executor"] == {"kind": "processes", "workers": 2, "threads": 1}
    a, b = PolicyLibrary.load(here), PolicyLibrary.load(there)
    assert a.names == b.names == ["nav2d-0", "nav2d-1"]
    for x, y in zip(a.tasks, b.tasks):
        assert all(torch.equal(v, y.policy.state_dict()[k]) for k, v in x.policy.state_dict().items())
        assert (x.transitions == y.transitions).all()
        assert torch.equal(x.model["train_x"], y.model["train_x"])
    assert json.loads((there / "results.json").read_text())["cross_task_returns"] == \
        json.loads((here / "results.json").read_text())["cross_task_returns"]


# -- a library resumed with other training settings ----------------------------------------------
SMALL = ["--frames", "400", "--max-frames", "400", "--samples", "30", "--model-samples", "20",
         "--num-cells", "16", "--eval-episodes", "1", "--lr", "0.001"]


def _legacy_library(out: Path) -> dict:
    """A nav2d library of sources 0 and 1 as train_sources saved it before each task recorded
    its own settings: those of the run are only in the top-level ``config``. Returns them."""
    from torchrl_bpr.experiments import toy_library
    from torchrl_bpr.sources import training_settings

    recipe = load_recipe()
    flags = recipe.parse_args(["--domain", "nav2d", "--out", str(out.parent / "unused"), *SMALL])
    config = {**training_settings("nav2d", **{k: getattr(flags, k) for k in recipe.Args.TRAINING}
                                  ).to_dict(), "likelihood": "gp", "likelihood_config": {}}
    toy = toy_library(samples=30)
    library = PolicyLibrary(toy.signal, likelihood="gp", domain="nav2d",
                            metadata={"command": "train_sources.py ...", "config": config})
    for i, task in enumerate(toy.tasks[:2]):
        library.expand(f"nav2d-{i}", task.params, task.policy, task.policy_config,
                       task.transitions, info={"frames": 400, "seed": 1000 * i})
    library.save(out)
    return config


def test_a_resume_with_other_settings_keeps_each_tasks_own_and_refuses_new_tasks(tmp_path, capsys,
                                                                               monkeypatch):
    recipe = load_recipe()
    out = tmp_path / "zoo" / "nav2d"
    config = _legacy_library(out)
    base = ["--domain", "nav2d", "--out", str(out), "--no-progress"]
    # the same flags again: new tasks may train (the documented resume)
    assert recipe.parse_args([*base, *SMALL, "--tasks", "0", "1", "2"]).tasks == [0, 1, 2]
    # other settings with new tasks to train: a usage error before any work, naming the flags
    # and the recorded values
    other = [*SMALL[:-1], "0.0003", "--num-cells", "64", "64"]
    with pytest.raises(SystemExit) as exit_info:
        recipe.parse_args([*base, *other, "--tasks", "2"])
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "this run would train nav2d-2 with other settings than the library's tasks" in err
    assert "--num-cells 64 64 (recorded: 16 (nav2d-0, nav2d-1))" in err
    assert "--lr 0.0003 (recorded: 0.001 (nav2d-0, nav2d-1))" in err
    # without the flags: the family's settings, which differ from the recorded ones too
    with pytest.raises(SystemExit):
        recipe.parse_args(base)
    err = " ".join(capsys.readouterr().err.split()).split("error: ")[1]
    assert "would train nav2d-2, nav2d-3" in err and "--frames 8000 (recorded: 400" in err
    assert "--lr" not in err  # the family's lr is the recorded one
    # the family's settings changed since (one without a flag): named as a setting
    nav2d = get_family("nav2d")
    changed = dataclasses.replace(nav2d, training=dataclasses.replace(nav2d.training,
                                                                      keep_best=True))
    with monkeypatch.context() as mp:
        mp.setitem(registry._FAMILIES, "nav2d", changed)
        with pytest.raises(SystemExit):
            recipe.parse_args([*base, *SMALL, "--tasks", "2"])
    err = " ".join(capsys.readouterr().err.split()).split("error: ")[1]
    assert ": keep_best True (recorded: False (nav2d-0, nav2d-1)) [no flag: the family's " \
        "SourceTraining]. A library's sources are trained alike" in err
    # nothing new to train: the run refits, and results.json keeps each task's own settings
    results = recipe.main([*base, *other, "--tasks", "0", "1", "--observation-model", "family"])
    assert results["config"]["lr"] == 0.0003  # the run's settings
    recorded = {k: v for k, v in config.items() if not k.startswith("likelihood")}
    assert [s["training"] for s in results["sources"]] == [recorded, recorded]
    on_disk = json.loads((out / "results.json").read_text())
    assert [s["training"] for s in on_disk["sources"]] == [recorded, recorded]
    # the library keeps them too, so the next run compares with them, not the last config
    assert [t.info["training"] for t in PolicyLibrary.load(out).tasks] == [recorded, recorded]
    assert PolicyLibrary.load(out).metadata["config"]["lr"] == 0.0003
    assert recipe.parse_args([*base, *SMALL, "--tasks", "2"]).tasks == [2]
    with pytest.raises(SystemExit):
        recipe.parse_args([*base, *other, "--tasks", "2"])
    assert "--lr 0.0003 (recorded: 0.001 (nav2d-0, nav2d-1))" in capsys.readouterr().err


def test_a_new_source_records_its_training_settings(tmp_path):
    from torchrl_bpr import sources
    from torchrl_bpr.testing.toy import goal_policy, goal_policy_config
    from torchrl_bpr.trainers import TrainResult

    out = tmp_path / "nav2d"
    config = _legacy_library(out)
    training = SourceTraining(**{k: v for k, v in config.items() if not k.startswith("lik")})
    library = sources.open_library("nav2d", out, training)
    results = sources.read_source_results(out, library)
    goal = get_family("nav2d").sources[2]["goal"]
    trained = {2: (TrainResult(goal_policy(goal), goal_policy_config(), -50.0, frames=400),
                   {"mean_return": -50.0, "returns": [-50.0], "terminated_rate": 1.0,
                    "solved": True}, 1.0)}
    sources.add_sources("nav2d", library, trained, training, results, seed=0, out=out,
                        command="train_sources.py ...")
    entries = json.loads((out / "results.json").read_text())["sources"]
    assert [s["name"] for s in entries] == ["nav2d-0", "nav2d-1", "nav2d-2"]
    assert all(s["training"] == training.to_dict() for s in entries)
    assert PolicyLibrary.load(out)[2].info["training"] == training.to_dict()
    # a record of another shape is named, not read as settings
    library = PolicyLibrary.load(out)
    library.tasks[0].info["training"] = {"frames": -1}
    library.save(out)
    with pytest.raises(ValueError, match=r"library task 'nav2d-0': the recorded training "
                                         r"settings \{'frames': -1\} are not a SourceTraining"):
        sources.open_library("nav2d", out, training)


@pytest.mark.slow
def test_the_logger_flag_reaches_each_source_policys_trainer(tmp_path, stand_in_logger):
    made = stand_in_logger
    out, work = tmp_path / "zoo" / "nav2d", tmp_path / "work"
    load_recipe().main(["--domain", "nav2d", "--out", str(out), "--work", str(work),
                        "--frames", "400", "--max-frames", "400", "--samples", "120",
                        "--model-samples", "60", "--num-cells", "16", "--eval-episodes", "1",
                        "--observation-model", "family", "--tasks", "0", "--no-progress",
                        "--logger", "tensorboard"])
    assert made == [("tensorboard", work / "nav2d-0")]  # one logger for the run
    scalars = list((work / "nav2d-0" / "fake-tensorboard" / "scalars").rglob("*.csv"))
    assert scalars and not (work / "nav2d-0" / "logs").exists()  # not the default CSV logger


# -- devices -------------------------------------------------------------------------------------
def test_a_device_is_where_a_source_trains_not_a_setting_of_the_family():
    from torchrl_bpr import sources

    assert "device" not in {f.name for f in dataclasses.fields(SourceTraining)}
    training = get_family("nav2d").training
    assert sources.trainer_config("nav2d", training, seed=0).device == "cpu"
    job = sources.SourceJob("nav2d", training, 0, 0, Path("work"))
    assert job.device == "cpu" and dataclasses.replace(job, device="cuda").training == training


def test_the_fits_on_a_device_take_the_librarys_path_on_the_cpu():
    """The fits train_sources runs on --device: on the CPU they are the library's own, bit for
    bit, through the steps that move the data elsewhere (a copy of the library there)."""
    from torchrl_bpr.experiments import toy_library
    from torchrl_bpr.sources import observation_model as om

    library = toy_library(samples=40)
    data = library[0].transitions
    expected = library.fit_model(data[:20])
    state = om.fit_task_model(library, data[:20], "cpu")
    assert state.keys() == expected.keys()
    assert all(torch.equal(state[k], expected[k]) for k in expected)
    fitted = library.fitted_likelihood(20)
    moved = om._fitted_on(library, "cpu", 20, library.likelihood_kind, library.likelihood_config)
    probe = data[20:30]
    assert torch.equal(om.cpu_model(moved).log_likelihood(probe), fitted.log_likelihood(probe))
    assert [t.transitions.shape[0] for t in library.tasks] == [40] * len(library)  # untouched
    with pytest.raises(ValueError, match="store fewer transitions"):
        om._fitted_on(library, "cpu", 41, library.likelihood_kind, library.likelihood_config)


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_train_sources_on_cuda_saves_a_library_that_loads_on_the_cpu(tmp_path):
    out = tmp_path / "zoo" / "nav2d"
    results = load_recipe().main([
        "--domain", "nav2d", "--out", str(out), "--frames", "400", "--max-frames", "400",
        "--samples", "120", "--model-samples", "60", "--num-cells", "16", "--eval-episodes", "1",
        "--tasks", "0", "1", "--no-progress", "--device", "cuda"])
    assert results["config"]["device"] == "cuda"
    assert json.loads((out / "results.json").read_text())["config"]["device"] == "cuda"
    library = PolicyLibrary.load(out)
    assert all(p.device.type == "cpu" for policy in library.policies for p in policy.parameters())
    assert all(v.device.type == "cpu" for t in library.tasks for v in t.model.values()
               if isinstance(v, torch.Tensor))
    assert library.likelihood().device.type == "cpu"


def test_a_reseeded_source_leaves_the_others_trained_alike():
    """seed_offsets is per source: an offset for source 2 differs from nothing recorded for
    sources 0 and 1, while a changed offset of a recorded source, or any other setting, does."""
    from torchrl_bpr import sources
    from torchrl_bpr.presets import SourceTraining

    base = SourceTraining(frames=400)
    recorded = {"nav2d-0": base.to_dict(), "nav2d-1": base.to_dict()}
    reseeded = dataclasses.replace(base, seed_offsets={2: 1})
    assert sources.training_differences(recorded, reseeded, domain="nav2d") == {}
    assert "seed_offsets" in sources.training_differences(recorded, reseeded)  # no domain
    moved = dataclasses.replace(base, seed_offsets={1: 1})
    assert sources.training_differences(recorded, moved, domain="nav2d") == {
        "seed_offsets": ({"nav2d-1": {1: 0}}, {1: 1})}
    learned = {"nav2d-learned-0": base.to_dict()}  # not a family source: compared whole
    assert "seed_offsets" in sources.training_differences(learned, reseeded, domain="nav2d")
