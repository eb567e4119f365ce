"""Every recipe refuses a bad flag as a usage error (exit code 2, naming the flag) before any
work."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
from pathlib import Path

import pytest

from torchrl_bpr.experiments import cli, toy_library
from torchrl_bpr.experiments.results import load_targets

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ("train_sources", "reuse", "sample_size", "continual", "model_check",
           "lunarlander_heuristic", "warm_start")
#: The functions each recipe does its work with: none may be reached with a bad flag.
WORK = {
    "train_sources": ("sources",),
    "reuse": ("load_library", "reuse_experiment"),
    "sample_size": ("load_library", "sample_size_experiment"),
    "continual": ("load_library", "continual_trials", "reuse_experiment"),
    "model_check": ("PolicyLibrary",),
    "lunarlander_heuristic": ("controller_returns",),
    "warm_start": ("load_library", "warm_start_trial"),
}


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"cli_recipe_{name}",
                                                  ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recipes():
    return {name: load_recipe(name) for name in RECIPES}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A nav2d library storing 60 transitions per task, a plain file, a two-target file, a
    target file with a misspelt parameter and a non-empty directory that is no library."""
    root = tmp_path_factory.mktemp("cli")
    toy_library(samples=60).save(root / "lib")
    (root / "file.txt").write_text("not a directory")
    (root / "two.json").write_text(json.dumps([[10.5, 10.0], [-7.0, -7.5]]))
    (root / "typo.json").write_text(json.dumps([{"goal": [1, 2], "gaol": 3}]))
    (root / "nan.json").write_text("[[NaN, 1.0]]")
    (root / "full").mkdir()
    (root / "full" / "notes.txt").write_text("mine")
    return root


def base_argv(name: str, root: Path) -> list[str]:
    lib, out = str(root / "lib"), str(root / "out" / name)
    return {
        "train_sources": ["--domain", "nav2d", "--out", str(root / "new" / "nav2d")],
        "reuse": ["--domain", "nav2d", "--library", lib, "--out", out, "--quiet"],
        "sample_size": ["--domain", "nav2d", "--library", lib, "--out", out, "--sizes", "20"],
        "continual": ["--domain", "nav2d", "--library", lib, "--out", out, "--smoke"],
        "model_check": ["--library", lib, "--start", "0", "--count", "10"],
        "lunarlander_heuristic": [],
        "warm_start": ["--domain", "nav2d", "--library", lib, "--out", out, "--smoke"],
    }[name]


def _common(*recipes_):
    """Cases every recipe of ``recipes_`` shares."""
    cases = []
    for name in recipes_:
        cases += [
            (name, ["--trials", "0"], "--trials"),
            (name, ["--trials", "-1"], "--trials"),
            (name, ["--episodes", "0"], "--episodes"),
            (name, ["--gamma", "5"], "--gamma"),
            (name, ["--gamma", "0"], "--gamma"),
            (name, ["--gamma", "nan"], "--gamma"),
            (name, ["--seed", "-1"], "--seed"),
            (name, ["--threads", "0"], "--threads"),
            (name, ["--oracle-episodes", "0"], "--oracle-episodes"),
            (name, ["--out", "{root}/file.txt"], "--out"),
            (name, ["--out", "{root}/file.txt/sub"], "--out"),
            (name, ["--targets", "{root}/typo.json"], "--targets"),
            (name, ["--targets", "{root}/nan.json"], "--targets"),
            (name, ["--targets", "{root}/missing.json"], "--targets"),
            (name, ["--library", "{root}/missing"], "--library"),
            (name, ["--domain", "walker"], "--domain"),
        ]
    return cases


CASES = [
    *_common("reuse", "sample_size", "continual"),
    ("reuse", ["--bpr-model-episodes", "0"], "--bpr-model-episodes"),
    ("reuse", ["--eps-u", "-1"], "--eps-u"),
    ("reuse", ["--eps-u", "big"], "--eps-u"),
    ("reuse", ["--belief-target", "-5"], "--belief-target"),
    ("reuse", ["--belief-target", "12"], "--belief-target"),  # the paper's 12 targets: 0..11
    ("reuse", ["--targets", "{root}/two.json", "--belief-target", "2"], "--belief-target"),
    ("reuse", ["--library", "{root}/file.txt"], "--library"),
    ("sample_size", ["--sizes", "0"], "--sizes"),
    ("sample_size", ["--sizes", "20", "-3"], "--sizes"),
    ("sample_size", ["--sizes", "20", "61"], "--sizes"),  # the library stores 60
    ("continual", ["--window", "0"], "--window"),
    ("continual", ["--episodes", "3", "--window", "4"], "--window"),
    ("continual", ["--threshold", "nan"], "--threshold"),
    ("continual", ["--margin", "inf"], "--margin"),
    ("continual", ["--threshold-episodes", "0"], "--threshold-episodes"),
    ("continual", ["--max-learning-phases", "-1"], "--max-learning-phases"),
    ("continual", ["--hindsight-episodes", "-1"], "--hindsight-episodes"),
    ("continual", ["--bpr-model-episodes", "0"], "--bpr-model-episodes"),
    ("continual", ["--frames", "0"], "--frames"),
    ("continual", ["--max-frames", "-1"], "--max-frames"),
    ("continual", ["--num-cells", "16", "0"], "--num-cells"),
    ("continual", ["--samples", "0"], "--samples"),
    ("continual", ["--model-samples", "0"], "--model-samples"),
    ("continual", ["--eval-episodes", "0"], "--eval-episodes"),
    ("continual", ["--work", "{root}/file.txt"], "--work"),
    ("train_sources", ["--tasks", "9"], "--tasks"),
    ("train_sources", ["--tasks", "0", "4"], "--tasks"),  # nav2d has sources 0..3
    ("train_sources", ["--tasks", "-1"], "--tasks"),
    ("train_sources", ["--frames", "0"], "--frames"),
    ("train_sources", ["--max-frames", "-5"], "--max-frames"),
    ("train_sources", ["--samples", "0"], "--samples"),
    ("train_sources", ["--model-samples", "0"], "--model-samples"),
    ("train_sources", ["--samples", "50", "--model-samples", "50"], "--observation-model"),
    ("train_sources", ["--num-cells", "0"], "--num-cells"),
    ("train_sources", ["--lr", "0"], "--lr"),
    ("train_sources", ["--lr", "nan"], "--lr"),
    ("train_sources", ["--eval-every", "0"], "--eval-every"),
    ("train_sources", ["--eval-episodes", "0"], "--eval-episodes"),
    ("train_sources", ["--seed", "-1"], "--seed"),
    ("train_sources", ["--threads", "0"], "--threads"),
    ("train_sources", ["--out", "{root}/file.txt"], "--out"),
    ("train_sources", ["--out", "{root}/file.txt/nav2d"], "--out"),
    ("train_sources", ["--out", "{root}/full"], "--out"),  # library.save would refuse it
    ("train_sources", ["--domain", "cartpole", "--out", "{root}/lib"], "--out"),  # a nav2d one
    ("train_sources", ["--work", "{root}/file.txt"], "--work"),
    ("reuse", ["--observation-model", "paper"], "--observation-model paper"),  # 60 < 2000
    ("model_check", ["--count", "0"], "--count"),
    ("model_check", ["--start", "-1"], "--start"),
    ("model_check", ["--start", "55"], "--start"),  # [55, 65) past the 60 stored
    ("model_check", ["--start", "60", "--count", "1"], "--start"),
    ("continual", ["--targets", "[[0, 10"], "--targets"),  # inline JSON, cut short
    ("reuse", ["--targets", "[[1, 2, 3]]"], "--targets"),  # inline: 3 numbers for a goal
    ("reuse", ["--methods", "ours", "bpx"], "--methods"),
    ("train_sources", ["--likelihood", "gpx"], "--likelihood"),
    ("model_check", ["--fresh", "0"], "--fresh"),
    ("model_check", ["--fresh", "5"], "--fresh"),  # with the base command's --start/--count
    ("model_check", ["--threads", "0"], "--threads"),
    ("model_check", ["--out", "{root}"], "--out"),
    ("model_check", ["--out", "{root}/file.txt/x.json"], "--out"),
    ("model_check", ["--library", "{root}/missing"], "--library"),
    ("warm_start", ["--trials", "0"], "--trials"),
    ("warm_start", ["--beat-episodes", "0"], "--beat-episodes"),
    ("warm_start", ["--gamma", "5"], "--gamma"),
    ("warm_start", ["--seed", "-1"], "--seed"),
    ("warm_start", ["--threads", "0"], "--threads"),
    ("warm_start", ["--out", "{root}/file.txt"], "--out"),
    ("warm_start", ["--library", "{root}/missing"], "--library"),
    ("warm_start", ["--domain", "walker"], "--domain"),
    ("lunarlander_heuristic", ["--episodes", "0"], "--episodes"),
    ("lunarlander_heuristic", ["--episodes", "-2"], "--episodes"),
    ("lunarlander_heuristic", ["--out", "{root}"], "--out"),
    ("lunarlander_heuristic", ["--out", "{root}/file.txt/x.json"], "--out"),
]


@pytest.mark.parametrize("name", [n for n in RECIPES if n != "lunarlander_heuristic"])
def test_the_base_command_lines_are_valid(recipes, files, name):
    recipes[name].parse_args(base_argv(name, files))


@pytest.mark.parametrize("name, bad, flag", CASES,
                         ids=[f"{n}:{' '.join(b)}" for n, b, _ in CASES])
def test_a_bad_flag_is_a_usage_error_before_any_work(recipes, files, monkeypatch, capsys, name,
                                                     bad, flag):
    recipe = recipes[name]

    def work(*_args, **_kwargs):
        raise AssertionError(f"{name} started work despite {bad}")

    for attr in WORK[name]:
        monkeypatch.setattr(recipe, attr, work)
    argv = base_argv(name, files) + [a.format(root=files) for a in bad]
    with pytest.raises(SystemExit) as exit_info:
        recipe.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and flag in err.split("error:", 1)[1], err
    assert "Traceback" not in err


def test_lunarlander_heuristic_base_command_line_is_valid(recipes, files, monkeypatch):
    recipe = recipes["lunarlander_heuristic"]
    monkeypatch.setattr(recipe, "controller_returns", lambda power, episodes: [0.0] * episodes)
    result = recipe.main(["--episodes", "1"])
    assert result["episodes"] == 1


def test_targets_are_built_once_so_their_envs_check_the_values(tmp_path):
    parser = argparse.ArgumentParser(prog="recipe")
    targets = tmp_path / "ant.json"
    targets.write_text(json.dumps([[1.0, 1.0, 50.0], [1.0, -1.0, -100.0]]))
    with pytest.raises(SystemExit) as exit_info:
        cli.check_targets(parser, "ant", targets)
    assert exit_info.value.code == 2
    targets.write_text(json.dumps([[1.0, 1.0, 50.0]]))
    assert cli.check_targets(parser, "ant", targets) == [{"goal": (1.0, 1.0), "gear": 50.0}]


def test_the_default_belief_target_fits_a_short_targets_file(recipes, files):
    args = recipes["reuse"].parse_args(base_argv("reuse", files)
                                       + ["--targets", str(files / "two.json")])
    assert args.belief_target == 1
    args = recipes["reuse"].parse_args(base_argv("reuse", files))
    assert args.belief_target == recipes["reuse"].Args.BELIEF_PLOT_TARGET


@pytest.mark.parametrize("name", RECIPES)
def test_help_gives_every_option_a_text_and_its_default(recipes, capsys, name):
    recipe = recipes[name]
    with pytest.raises(SystemExit) as exit_info:
        recipe.main(["--help"])
    assert exit_info.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    parser = cli.build_parser(recipe.Args, recipe.__doc__)
    formatter = parser._get_formatter()
    options = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    assert options and len(options) == len(dataclasses.fields(recipe.Args))
    for action in options:
        text = formatter._get_help_string(action)
        assert action.help and action.help.strip(), action.option_strings
        assert action.required or "(default: " in text, action.option_strings
        assert action.option_strings[0] in shown
        if action.required:
            assert "(default: " not in text
        else:
            expanded = " ".join((text % {"default": action.default}).split())
            assert expanded in shown, (action.option_strings, expanded)
    # every None default is said in words, not "None"
    assert "(default: None)" not in shown


def test_targets_take_inline_json(recipes, files, capsys):
    base = base_argv("reuse", files)
    args = recipes["reuse"].parse_args(base + ["--targets", '[{"goal": [10.5, 10]}, [-7, -7.5]]'])
    assert args.belief_target == 1  # two targets: the default plot target is the last
    assert load_targets("nav2d", args.targets) == [{"goal": (10.5, 10)}, {"goal": (-7.0, -7.5)}]
    args = recipes["continual"].parse_args(base_argv("continual", files)
                                           + ["--targets", " [[0, 10]]"])
    assert load_targets("nav2d", args.targets) == [{"goal": (0.0, 10.0)}]
    for bad, message in [('[{"goal": [10.5, 10]', "inline JSON"),
                         ('[{"gaol": [1, 2]}]', "target 0 in the inline JSON"),
                         ("[]", "non-empty")]:
        with pytest.raises(SystemExit) as exit_info:
            recipes["reuse"].parse_args(base + ["--targets", bad])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "--targets" in err and message in err, err


def test_the_frame_extension_warning(capsys):
    assert not cli.warn_frame_extension(400, 400, 200)
    assert capsys.readouterr().err == ""
    assert cli.warn_frame_extension(400, 1600, 200, "each new policy")
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "--frames 400" in err and "--max-frames 1600" in err


def test_model_check_default_count_needs_a_transition_past_start(recipes, files, capsys):
    args = recipes["model_check"].parse_args(["--library", str(files / "lib")])
    assert args.count is None and args.start == 0  # the toy library records no model_samples
    with pytest.raises(SystemExit) as exit_info:
        recipes["model_check"].parse_args(["--library", str(files / "lib"), "--start", "60"])
    assert exit_info.value.code == 2 and "--start 60" in capsys.readouterr().err


def test_model_check_fresh_samples_score_a_library_without_transitions(recipes, files, tmp_path):
    """--fresh samples each task anew (seeds no training used), so a light library is checked;
    the same flags give the same numbers."""
    from torchrl_bpr import PolicyLibrary
    PolicyLibrary.load(files / "lib").save(tmp_path / "light", transitions=False)
    argv = ["--library", str(tmp_path / "light"), "--fresh", "40", "--identification-trials", "0"]
    result = recipes["model_check"].main(argv)
    assert result["fresh"] == 40 and result["count"] == 40
    for i, row in enumerate(result["tasks"]):
        assert max(range(len(row["mean_log_likelihood"])),
                   key=row["mean_log_likelihood"].__getitem__) == i
    assert recipes["model_check"].main(argv)["tasks"] == result["tasks"]


def test_reuse_takes_its_domain_from_the_librarys_manifest(recipes, files, capsys, tmp_path):
    reuse = recipes["reuse"]
    out = str(tmp_path / "out")
    args = reuse.parse_args(["--library", str(files / "lib"), "--out", out, "--quiet"])
    assert args.domain == "nav2d" and args.library == files / "lib"
    # without a library there is nothing to read the domain from (zoo/DOMAIN needs it)
    with pytest.raises(SystemExit) as exit_info:
        reuse.parse_args(["--out", out])
    assert exit_info.value.code == 2 and "--domain is required" in capsys.readouterr().err
    # a manifest that records no domain names the flag to pass
    unnamed = tmp_path / "unnamed"
    toy_library(samples=20).save(unnamed)
    manifest = json.loads((unnamed / "manifest.json").read_text())
    manifest.pop("domain")
    (unnamed / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SystemExit) as exit_info:
        reuse.parse_args(["--library", str(unnamed), "--out", out])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "records no domain: pass --domain" in err
    assert reuse.parse_args(["--domain", "nav2d", "--library", str(unnamed),
                             "--out", out]).domain == "nav2d"


@pytest.mark.parametrize("name", ["train_sources", "continual"])
def test_logger_flag_names_the_package_it_needs(recipes, files, capsys, monkeypatch, name):
    recipe = recipes[name]
    argv = base_argv(name, files)
    assert recipe.parse_args(argv).logger == "csv"  # the trainers' CSVLogger, as before
    assert cli.logger_type("csv") is None
    find_spec = importlib.util.find_spec
    installed = {"tensorboard": True, "wandb": False}
    monkeypatch.setattr(importlib.util, "find_spec", lambda package, *a: (
        (find_spec("json") if installed[package] else None) if package in installed
        else find_spec(package, *a)))
    assert recipe.parse_args([*argv, "--logger", "tensorboard"]).logger == "tensorboard"
    with pytest.raises(SystemExit) as exit_info:
        recipe.parse_args([*argv, "--logger", "wandb"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert "--logger wandb needs the wandb package" in err and "pip install wandb" in err
    with pytest.raises(SystemExit):
        recipe.parse_args([*argv, "--logger", "mlflow"])  # not one of the choices
