"""Files other people send, and inputs at the edges: a data file never names code to import,
and every odd input gets an error naming it (docs/robustness.md)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_bpr import envs, sources
from torchrl_bpr.experiments import cli, toy_library
from torchrl_bpr.experiments.results import display_name, load_targets, read_manifest
from torchrl_bpr.presets import get_family

ROOT = Path(__file__).resolve().parents[1]


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_hostile_{name}",
                                                  ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# -- a recorded domain never imports --------------------------------------------------------
PAYLOAD = "bpr_hostile_payload"  # a unique package name: nothing else imports it


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A data folder (the current directory) holding a nav2d library whose manifest names the
    ``module:ATTR`` of a package shipped next to it, and a ``results.json`` naming it too: the
    package's code, if it ran, would write ``ran.txt``."""
    package = tmp_path / PAYLOAD
    package.mkdir()
    marker = tmp_path / "ran.txt"
    (package / "evil.py").write_text(
        f"open({str(marker)!r}, 'w').write('ran')\n"
        "from torchrl_bpr.presets import get_family\nFAMILY = get_family('nav2d')\n")
    toy_library(samples=20).save(tmp_path / "lib")
    manifest = json.loads((tmp_path / "lib" / "manifest.json").read_text())
    manifest["domain"] = f"{PAYLOAD}.evil:FAMILY"
    (tmp_path / "lib" / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.chdir(tmp_path)
    yield tmp_path, marker
    for name in [m for m in sys.modules if m.startswith(PAYLOAD)]:
        sys.modules.pop(name)


def test_a_recorded_domain_is_never_imported(planted):
    root, marker = planted
    spec = f"{PAYLOAD}.evil:FAMILY"
    # the recipes' --library check, before any work
    with pytest.raises(ValueError, match=f"holds a '{PAYLOAD}.evil:FAMILY' library, not 'nav2d'"):
        read_manifest("nav2d", root / "lib")
    # train_sources resuming the library
    training = sources.training_settings("nav2d")
    with pytest.raises(ValueError, match="another domain"):
        sources.open_library("nav2d", root / "lib", training)
    # the display name of a results.json's domain (replot, the tables)
    assert display_name(spec) == spec
    # model_check without --domain takes only a registered name from the manifest
    model_check = load_recipe("model_check")
    with pytest.raises(SystemExit) as exit_info:
        model_check.parse_args(["--library", str(root / "lib"), "--start", "0"])
    assert exit_info.value.code == 2
    # and so does reuse
    with pytest.raises(SystemExit) as exit_info:
        load_recipe("reuse").parse_args(["--library", str(root / "lib"), "--out", "out"])
    assert exit_info.value.code == 2
    assert not marker.exists() and not any(m.startswith(PAYLOAD) for m in sys.modules)
    # the user's own --domain runs the user's module, as a plugin would
    assert cli.domain(spec) == spec and marker.exists()


def test_replot_draws_a_results_file_without_importing_its_domain(planted):
    from torchrl_bpr.experiments import plots

    root, marker = planted
    results = {"domain": f"{PAYLOAD}.evil:FAMILY", "recipe": "sample_size", "episodes": 2,
               "trials": 1, "targets": [[1.0, 1.0]], "sample_sizes": [20],
               "methods": {"ours_n20": {"per_episode_mean": [1.0, 2.0],
                                        "per_episode_ci_low": [0.0, 1.0],
                                        "per_episode_ci_high": [2.0, 3.0]}},
               "config": {}, "wall_seconds": 1.0}
    (root / "run").mkdir()
    (root / "run" / "results.json").write_text(json.dumps(results))
    plots.main([str(root / "run")])
    assert not marker.exists()


@pytest.mark.parametrize("code, says", [
    ("def broken(:\n", r"failed \(.*bpr_hostile_broken.py, line 1\): SyntaxError"),
    ("raise RuntimeError('no gpu here')\n", "failed: RuntimeError: no gpu here"),
    ("import sys\nsys.exit(3)\n", "failed: SystemExit: 3"),
])
def test_a_domain_module_that_fails_to_import_is_a_usage_error(tmp_path, monkeypatch, capsys,
                                                               code, says):
    (tmp_path / "bpr_hostile_broken.py").write_text(code)
    monkeypatch.chdir(tmp_path)
    train_sources = load_recipe("train_sources")
    try:
        with pytest.raises(SystemExit) as exit_info:
            train_sources.parse_args(["--domain", "bpr_hostile_broken:F", "--out",
                                      str(tmp_path / "out")])
    finally:
        sys.modules.pop("bpr_hostile_broken", None)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--domain" in err and "bpr_hostile_broken" in err
    assert re.search(says, err), err


# -- two train_sources runs into one --out ------------------------------------------------------
class _Started(Exception):
    """Raised where the recipe's work would begin."""


def test_a_second_train_sources_run_into_one_out_is_refused(tmp_path, monkeypatch, capsys):
    train_sources = load_recipe("train_sources")

    def started(*args, **kwargs):
        raise _Started

    monkeypatch.setattr(train_sources.sources, "open_library", started)
    out = tmp_path / "zoo" / "nav2d"
    argv = ["--domain", "nav2d", "--out", str(out), "--tasks", "1"]
    lock = train_sources.lock_file(out)
    lock.parent.mkdir(parents=True)
    # another run holds the lock: refused before any work, naming --out and the holder
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys, time; fd = os.open(sys.argv[1], "
         "os.O_RDWR | os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, b'4242'); "
         "print('held', flush=True); time.sleep(60)", str(lock)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit) as exit_info:
            train_sources.main(argv)
        message = str(exit_info.value.code)
        assert f"--out {out} is in use by another run (pid 4242" in message
    finally:
        holder.kill()  # a crash: the OS releases the lock with the process
        holder.wait()
    # the lock went with the killed holder; this run takes it (and releases it on its error)
    with pytest.raises(_Started):
        train_sources.main(argv)
    with pytest.raises(_Started):
        train_sources.main(argv)


# -- PolicyLibrary.save touches only what it made ------------------------------------------------
def test_save_keeps_the_users_folders_named_like_its_temporary_ones(tmp_path):
    path = toy_library(samples=20).save(tmp_path / "zoo")
    backups = [".zoo.old-backup2023", ".zoo.tmp-mine", ".zoo.old-1234abcd"]
    for name in backups:  # a user's copies of the library, one named exactly like a save's
        (tmp_path / name).mkdir()
        (tmp_path / name / "notes.txt").write_text("mine")
    toy_library(samples=20).save(path)
    toy_library(samples=20).save(tmp_path / "zoo")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["zoo", *backups])
    assert all((tmp_path / name / "notes.txt").read_text() == "mine" for name in backups)
    # with the library gone, a user's complete copy is not put in its place either
    import shutil

    shutil.copytree(path, tmp_path / ".zoo.old-feedbeef")
    shutil.rmtree(path)
    toy_library(samples=20).save(path)
    assert (tmp_path / ".zoo.old-feedbeef" / "manifest.json").is_file()


def test_save_refuses_an_empty_user_folder_and_a_results_symlink(tmp_path):
    path = toy_library(samples=20).save(tmp_path / "lib")
    (path / "my-notes").mkdir()
    with pytest.raises(FileExistsError, match="my-notes/"):
        toy_library(samples=20).save(path)
    assert (path / "my-notes").is_dir()
    (path / "my-notes").rmdir()
    secret = tmp_path / "secret.txt"
    secret.write_text("not the library's")
    (path / "results.json").symlink_to(secret)
    with pytest.raises(FileExistsError, match=r"results.json \(a symlink\)"):
        toy_library(samples=20).save(path)
    assert (path / "results.json").is_symlink()


def test_a_manifest_whose_num_transitions_does_not_match_the_file_names_it(tmp_path):
    from torchrl_bpr import PolicyLibrary

    path = toy_library(samples=20).save(tmp_path / "lib")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["tasks"][1]["num_transitions"] = 25
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"task 'goal\(-9,9\)' transitions .*tasks/001/transitions.pt"
                                         r"\) does not hold the 25 transitions"):
        PolicyLibrary.load(path)


# -- huge numbers on the command line ----------------------------------------------------------
@pytest.fixture(scope="module")
def cli_library(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile_cli")
    toy_library(samples=60).save(root / "lib")
    return root


HUGE = [
    ("reuse", ["--seed", str(2**70)], "--seed"),
    ("reuse", ["--threads", str(2**40)], "--threads"),
    ("reuse", ["--trials", "1000000000"], "--trials"),
    ("reuse", ["--episodes", "9" * 5000], "--episodes"),
    ("reuse", ["--targets", "[[" + "9" * 400 + ", 1]]"], "--targets"),
    ("reuse", ["--targets", "/dev/zero"], "--targets"),
    ("sample_size", ["--sizes", str(10**15)], "--sizes"),
    ("train_sources", ["--samples", str(10**15)], "--samples"),
    ("train_sources", ["--seed", str(2**70)], "--seed"),
    ("model_check", ["--threads", str(2**40)], "--threads"),
]


@pytest.mark.parametrize("recipe, extra, flag", HUGE, ids=[f"{r}{e[0]}" for r, e, _ in HUGE])
def test_huge_numbers_are_usage_errors(cli_library, capsys, recipe, extra, flag):
    lib, out = str(cli_library / "lib"), str(cli_library / "out")
    base = {
        "reuse": ["--domain", "nav2d", "--library", lib, "--out", out],
        "sample_size": ["--domain", "nav2d", "--library", lib, "--out", out],
        "train_sources": ["--domain", "nav2d", "--out", str(cli_library / "new")],
        "model_check": ["--library", lib, "--start", "0", "--count", "10"],
    }[recipe]
    with pytest.raises(SystemExit) as exit_info:
        load_recipe(recipe).parse_args(base + extra)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err or f"{flag}:" in err, err
    assert len(err) < 2000  # the message names the value, cut short


# -- absurd finite task parameters -------------------------------------------------------------
ABSURD = [
    ("nav2d", {"goal": [1e308, 0.0]}, "goal", r"\[-100, 100\] \(each component\), got \[1e\+308, 0\]"),
    ("cartpole", {"force": 1e30}, "force", r"\[-20, 20\], got 1e\+30"),
    ("lunarlander", {"power": [0.0, 3.0]}, "power", r"\[-1, 1\] \(each component\), got \[0, 3\]"),
    ("ant", {"goal": [1.0, 1.0], "gear": 1e6}, "gear", r"\[1, 1000\], got 1e\+06"),
    ("humanoid", {"goal": [-50.0, 0.5], "radius": 0.3}, "goal", r"\[-20, 20\] .*got \[-50, 0.5\]"),
    ("humanoid", {"goal": [0.5, 0.5], "radius": 1e9}, "radius", r"\[0.01, 10\], got 1e\+09"),
]


@pytest.mark.parametrize("domain, task, name, shown", ABSURD,
                         ids=[f"{d}-{n}" for d, _, n, _ in ABSURD])
def test_absurd_finite_task_parameters_are_refused_naming_the_range(domain, task, name, shown):
    message = rf"{domain} task parameter '{name}' must lie in {shown}"
    with pytest.raises(ValueError, match=rf"^target 0 in the inline JSON: {message}"):
        load_targets(domain, json.dumps([task]))  # the recipes' --targets
    with pytest.raises(ValueError, match=message):
        get_family(domain).check_task(task)  # reuse_experiment, ContinualAgent.run
    if domain in ("nav2d", "cartpole"):  # no optional simulator needed
        with pytest.raises(ValueError, match=message):
            envs.make(domain, **task)
        with pytest.raises(ValueError, match=message):
            envs.make_gym(domain, **task)


def test_an_absurd_target_is_a_usage_error_of_the_recipes(cli_library, capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_recipe("reuse").parse_args(["--domain", "nav2d", "--library", str(cli_library / "lib"),
                                         "--out", str(cli_library / "out"),
                                         "--targets", '[{"goal": [10, 1e308]}]'])
    assert exit_info.value.code == 2
    assert "--targets: target 0 in the inline JSON: nav2d task parameter 'goal' must lie in " \
        "[-100, 100]" in capsys.readouterr().err


@pytest.mark.parametrize("recipe", ["reuse", "sample_size", "continual"])
def test_an_experiment_out_that_is_a_library_is_a_usage_error(cli_library, capsys, recipe):
    lib = str(cli_library / "lib")
    with pytest.raises(SystemExit) as exit_info:
        load_recipe(recipe).parse_args(["--domain", "nav2d", "--library", lib, "--out", lib])
    assert exit_info.value.code == 2
    assert "--out" in (err := capsys.readouterr().err) and "holds a policy library" in err


def test_a_library_results_json_of_another_recipe_is_named(tmp_path):
    library = toy_library(samples=20)
    library.save(tmp_path / "lib")
    (tmp_path / "lib" / "results.json").write_text(json.dumps({"domain": "nav2d",
                                                                "recipe": "reuse"}))
    with pytest.raises(ValueError, match="results.json is not the library's training record"):
        sources.read_source_results(tmp_path / "lib", library)


# -- a kill while a figure is drawn ------------------------------------------------------------
def test_a_kill_while_a_figure_is_drawn_keeps_the_previous_one(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from torchrl_bpr.experiments.plots import plot_returns

    summaries = {"ours": {"per_episode_mean": [-60.0, -50.0], "per_episode_ci_low": [-62.0, -51.0],
                          "per_episode_ci_high": [-58.0, -49.0], "distinct_runs": 4}}
    path = plot_returns(summaries, tmp_path / "returns.png", title="nav2d")
    before = path.read_bytes()
    real_savefig = Figure.savefig

    def killed(self, target, *args, **kwargs):
        real_savefig(self, target, *args, **kwargs)
        if hasattr(target, "truncate"):
            target.truncate(10)  # half-written
        else:
            Path(target).write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", killed)
    with pytest.raises(KeyboardInterrupt):
        plot_returns(summaries, path, title="nav2d")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["returns.png"]


# -- best_policy.pt ------------------------------------------------------------------------------
def _best(mean_return: float, weight: float = 1.0) -> dict:
    return {"state_dict": {"w": torch.full((2,), weight)}, "policy_config": {"kind": "x"},
            "evaluation": {"mean_return": mean_return, "frames": 100}}


def test_a_tampered_or_damaged_best_policy_file_is_refused(tmp_path):
    from torchrl_bpr.trainers.solve import _load_best, _save_best

    path = tmp_path / "best_policy.pt"
    _save_best(path, _best(-50.0))
    assert _load_best(path)["evaluation"]["mean_return"] == -50.0
    good = path.read_bytes()
    # a tampered best: a huge return with zeroed weights
    torch.save(_best(1e30, weight=0.0), path)
    with pytest.raises(ValueError, match="best_policy.pt .* does not match its sha256 record"):
        _load_best(path)
    # a flipped bit
    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 1
    path.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="does not match its sha256 record"):
        _load_best(path)
    # a NaN return, even with its checksum recomputed
    _save_best(path, _best(float("nan")))
    with pytest.raises(ValueError, match="records the mean return nan, not a finite number"):
        _load_best(path)
