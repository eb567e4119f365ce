"""torchrl_bpr.zoo: the built-in libraries by family name, from any working directory, from a
source checkout and from an installed wheel."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

from torchrl_bpr import PolicyLibrary, TransitionSignal, make_policy, zoo
from torchrl_bpr.testing.synthetic import linear_gaussian_transitions

REPO = Path(__file__).resolve().parent.parent
LOAD = ("import torchrl_bpr as bpr; from torchrl_bpr import zoo; lib = zoo.load('nav2d'); "
        "print(zoo.path('nav2d')); print(lib.domain, len(lib))")


def run_python(code, cwd, pythonpath):
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_every_zoo_folder_is_a_built_in_library():
    folders = sorted(p.name for p in (REPO / "zoo").iterdir() if (p / "manifest.json").is_file())
    assert {"nav2d", "cartpole"} <= set(folders)
    assert set(folders) <= set(zoo.names())
    for name in folders:
        assert zoo.path(name).resolve() == (REPO / "zoo" / name).resolve()


def test_loads_from_another_working_directory(tmp_path):
    out = run_python(LOAD, tmp_path, REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["nav2d", "4"]
    # The path form stays relative to the working directory.
    path_form = run_python("from torchrl_bpr import PolicyLibrary; "
                           "PolicyLibrary.load('zoo/nav2d')", tmp_path, REPO)
    assert path_form.returncode != 0 and "manifest.json is missing" in path_form.stderr


def test_a_new_folder_is_found_by_its_name(tmp_path, monkeypatch):
    sig = TransitionSignal(2, 2, targets=("next_observation",))
    cfg = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
           "high": [1.0, 1.0], "num_cells": [4]}
    lib = PolicyLibrary(sig, domain="newfamily")
    lib.expand("t0", {}, make_policy(cfg), cfg, linear_gaussian_transitions(torch.eye(2), 20))
    lib.save(tmp_path / "newfamily")
    monkeypatch.setattr(zoo, "_roots", lambda: [tmp_path])
    assert zoo.names() == ["newfamily"]
    assert zoo.load("newfamily").domain == "newfamily"
    with pytest.raises(FileNotFoundError, match=r"'ant'.*\['newfamily'\]"):
        zoo.load("ant")


@pytest.mark.slow
def test_a_wheel_ships_the_libraries(tmp_path):
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q",
         "-w", str(tmp_path / "dist"), str(REPO)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "torchrl_bpr/py.typed" in names
    for folder in (REPO / "zoo").iterdir():
        if (folder / "manifest.json").is_file():
            assert f"torchrl_bpr/_zoo/{folder.name}/manifest.json" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)  # what pip install puts on the path
    out = run_python(LOAD, tmp_path, site)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.split()[0]).is_relative_to(site / "torchrl_bpr" / "_zoo")
