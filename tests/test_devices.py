"""The likelihoods as torch modules: buffers, state_dict, moving between devices (CPU and the
meta device here; CUDA where a GPU exists), and PolicyLibrary.load(device=...)."""

from __future__ import annotations

import copy
import importlib.util
from pathlib import Path

import pytest
import torch

from torchrl_bpr import GPConfig, MLPConfig, PolicyLibrary, TransitionSignal, make_policy
from torchrl_bpr.likelihoods import GPTransitionLikelihood, MLPTransitionLikelihood
from torchrl_bpr.testing.synthetic import linear_gaussian_transitions

SIG = TransitionSignal(2, 2, targets=("reward", "next_observation"))
MATRICES = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]])]
CFG = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
       "high": [1.0, 1.0], "num_cells": [8]}
CONFIGS = {
    "gp": (GPTransitionLikelihood, GPConfig()),
    "gp-float32": (GPTransitionLikelihood, GPConfig(factor_dtype="float32")),
    "gp-rank": (GPTransitionLikelihood, GPConfig(variance_rank=4)),
    "mlp": (MLPTransitionLikelihood, MLPConfig(num_cells=[8], steps=20)),
    "mlp-ensemble": (MLPTransitionLikelihood, MLPConfig(num_cells=[8], steps=20, ensemble=2)),
}


def build(name, seeds=(0, 1, 2)):
    cls, config = CONFIGS[name]
    data = [linear_gaussian_transitions(MATRICES[j], 40, seed=s) for j, s in enumerate(seeds)]
    return cls.from_datasets(SIG, data, config=config)


def probe():
    return linear_gaussian_transitions(MATRICES[1], 9, seed=99)


def held_tensors(module) -> list[torch.Tensor]:
    """Every tensor the module holds: buffers, parameters and the cached ones."""
    found = list(module.buffers()) + list(module.parameters())

    def walk(obj):
        if isinstance(obj, torch.Tensor):
            found.append(obj)
        elif isinstance(obj, dict):
            for v in obj.values():
                walk(v)
        elif isinstance(obj, (list, tuple)):
            for v in obj:
                walk(v)

    for value in vars(module).values():
        walk(value)
    return found


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_task_states_are_buffers_and_the_state_dict(name):
    lik = build(name)
    assert len(list(lik.buffers())) > 0
    state = lik.state_dict()
    assert {k.split(".")[1] for k in state} == {"0", "1", "2"}
    for j in range(lik.num_tasks):
        flat = {}
        for k, v in lik.task_state(j).items():
            if isinstance(v, list):
                flat.update({f"{k}.{i}": t for i, t in enumerate(v)})
            else:
                flat[k] = v
        assert sorted(flat) == sorted(k.removeprefix(f"tasks.{j}.") for k in state
                                      if k.startswith(f"tasks.{j}."))
        assert all(torch.equal(state[f"tasks.{j}.{k}"], v) for k, v in flat.items())


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_load_state_dict_rebuilds_the_model_bit_for_bit(name):
    source, other = build(name), build(name, seeds=(5, 6, 7))
    expected = source.log_likelihood(probe())
    assert not torch.equal(other.log_likelihood(probe()), expected)
    other.load_state_dict(source.state_dict())
    assert torch.equal(other.log_likelihood(probe()), expected)
    with pytest.raises(RuntimeError, match="Unexpected key"):
        build(name, seeds=(0, 1)).load_state_dict(source.state_dict())


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_to_moves_every_tensor(name):
    lik = build(name)
    if name == "gp-float32":  # a float64 factor rebuilt for a recomputation is held too
        (group,) = lik._groups
        assert "L32_T" in group
        lik._exact_factor(group, 0)
        assert lik.rebuilt_float64_factors == [0]
    expected = lik.log_likelihood(probe())
    meta = copy.deepcopy(lik)
    assert meta.to("meta") is meta and meta.device == torch.device("meta")
    held = held_tensors(meta)
    assert held and all(t.device.type == "meta" for t in held)
    assert lik.to("cpu") is lik and all(t.device.type == "cpu" for t in held_tensors(lik))
    assert torch.equal(lik.log_likelihood(probe()), expected)


@pytest.mark.parametrize("name", ["gp", "mlp"])
def test_a_dtype_change_is_refused(name):
    lik = build(name)
    keeps = lik._dtype
    other = torch.float32 if keeps == torch.float64 else torch.float64
    with pytest.raises(TypeError, match=f"computes in {keeps}"):
        lik.to(other)
    assert lik.to(keeps) is lik  # its own precision is fine
    assert all(t.dtype in (keeps, torch.float32, torch.long) for t in held_tensors(lik))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a CPU-only torch")
def test_cuda_on_a_cpu_only_torch_raises():
    with pytest.raises((AssertionError, RuntimeError)):
        build("gp").cuda()


def saved_library(tmp_path):
    lib = PolicyLibrary(SIG, likelihood="gp")
    for j in range(2):
        lib.expand(f"task{j}", {}, make_policy(CFG), CFG,
                   linear_gaussian_transitions(MATRICES[j], 30, seed=j))
    return lib.save(tmp_path / "lib")


def test_load_moves_policies_and_model_to_the_device(tmp_path):
    lib = PolicyLibrary.load(saved_library(tmp_path), device="meta")
    assert lib.likelihood().device == torch.device("meta")
    assert all(t.device.type == "meta" for t in held_tensors(lib.likelihood()))
    assert all(p.device.type == "meta" for policy in lib.policies for p in policy.parameters())
    assert all(v.device.type == "cpu" for t in lib.tasks for v in t.model.values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("name", ["gp", "gp-float32", "mlp"])
def test_on_cuda_the_numbers_match_the_cpu(name, tmp_path):
    lik = build(name)
    expected = lik.log_likelihood(probe())
    on_gpu = lik.to("cuda")
    out = on_gpu.log_likelihood(probe().to("cuda"))
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), expected, rtol=1e-4, atol=1e-4)
    lib = PolicyLibrary.load(saved_library(tmp_path), device="cuda")
    assert lib.likelihood().device.type == "cuda"


# -- fits and recipes on a device -----------------------------------------------------------------
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
FITS = {
    "gp-hyperparameters": (GPTransitionLikelihood,
                           GPConfig(fit_hyperparameters=True, fit_iterations=20)),
    "mlp": CONFIGS["mlp"],
    "mlp-heteroscedastic": (MLPTransitionLikelihood,
                            MLPConfig(num_cells=[8], steps=20, variance="heteroscedastic",
                                      ensemble=2)),
}


@CUDA
@pytest.mark.parametrize("name", sorted(FITS))
def test_a_fit_on_cuda_agrees_with_the_cpu_fit(name):
    """The GP's hyperparameter fit and the MLP's fit run where their data is; on a GPU they
    give the CPU's model to 1e-5 (relative)."""
    cls, config = FITS[name]
    data = [linear_gaussian_transitions(MATRICES[j], 40, seed=j) for j in range(3)]
    on_cpu = cls.from_datasets(SIG, data, config=config)
    on_gpu = cls.from_datasets(SIG, [d.to("cuda") for d in data], config=config)
    assert on_gpu.device.type == "cuda"
    assert all(t.device.type == "cuda" for t in held_tensors(on_gpu))
    if name.startswith("gp"):
        for j in range(3):
            for key in ("outputscale", "lengthscale", "noise"):
                torch.testing.assert_close(on_gpu.task_state(j)[key].cpu(),
                                           on_cpu.task_state(j)[key], rtol=1e-5, atol=0)
    expected = on_cpu.log_likelihood(probe())
    torch.testing.assert_close(on_gpu.to("cpu").log_likelihood(probe()), expected,
                               rtol=1e-5, atol=1e-5)


RECIPES = ("train_sources", "continual")


def _recipe(name: str):
    path = Path(__file__).resolve().parents[1] / "recipes" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"devices_recipe_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", RECIPES)
def test_the_recipes_take_a_device_flag(name, capsys):
    recipe = _recipe(name)
    with pytest.raises(SystemExit) as exit_info:
        recipe.main(["--help"])
    assert exit_info.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())
    assert "--device DEVICE the torch device of" in shown and "(default: cpu)" in shown
    with pytest.raises(SystemExit) as exit_info:
        recipe.parse_args(["--device", "gpu"])
    assert exit_info.value.code == 2
    assert "argument --device: device 'gpu' is not a torch device" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
@pytest.mark.parametrize("name", RECIPES)
def test_device_cuda_without_cuda_is_a_usage_error(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _recipe(name).parse_args(["--device", "cuda"])
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "argument --device: device 'cuda': torch.cuda.is_available() is False" in err


@CUDA
def test_device_cuda_with_ray_is_a_usage_error(tmp_path, capsys):
    recipe = _recipe("train_sources")
    with pytest.raises(SystemExit) as exit_info:
        recipe.parse_args(["--domain", "nav2d", "--out", str(tmp_path / "lib"), "--device",
                           "cuda", "--ray"])
    assert exit_info.value.code == 2
    assert "--device cuda with --ray" in capsys.readouterr().err


def test_the_continual_learner_trains_on_the_device():
    from torchrl_bpr.presets import get_family
    from torchrl_bpr.sources import source_learner

    training = get_family("nav2d").training
    assert source_learner("nav2d", training).config.device == "cpu"
    # continual's results.json records the learner's config as config.trainer
    assert source_learner("nav2d", training, device="cpu").config.to_dict()["device"] == "cpu"


@pytest.mark.slow
def test_continual_records_the_device_of_its_new_policies(tmp_path):
    from torchrl_bpr.experiments import toy_library

    toy_library(samples=60).save(tmp_path / "lib")
    results = _recipe("continual").main([
        "--domain", "nav2d", "--library", str(tmp_path / "lib"), "--targets", "[[0, 10]]",
        "--out", str(tmp_path / "out"), "--trials", "1", "--episodes", "2", "--smoke",
        "--max-learning-phases", "0", "--no-scratch", "--no-plots", "--quiet"])
    assert results["config"]["trainer"]["device"] == "cpu"
