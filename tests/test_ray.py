"""The recipes' units as Ray tasks on a local Ray of 2 CPUs: the same results as in this process,
a failed unit named, and a training worker killed mid-run retried from its checkpoint."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray", reason='the ray extra is not installed (pip install -e ".[ray]")')

from torchrl_bpr import PolicyLibrary  # noqa: E402
from torchrl_bpr.executor import RayExecutor, describe  # noqa: E402
from torchrl_bpr.experiments.results import without_timings  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# A tiny nav2d source library: two sources, 1600 frames each (checkpoints every 400).
SOURCES = ["--domain", "nav2d", "--frames", "1600", "--max-frames", "1600", "--samples", "120",
           "--model-samples", "60", "--num-cells", "16", "--eval-episodes", "1",
           "--observation-model", "family", "--tasks", "0", "1", "--threads", "1",
           "--no-progress"]
REUSE = ["--domain", "cartpole", "--library", str(ROOT / "zoo" / "cartpole"), "--trials", "2",
         "--episodes", "2", "--bpr-model-episodes", "2", "--oracle-episodes", "1", "--no-plots",
         "--quiet"]

def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module



def assert_same_library(a: Path, b: Path) -> None:
    left, right = PolicyLibrary.load(a), PolicyLibrary.load(b)
    assert left.names == right.names
    for x, y in zip(left.tasks, right.tasks):
        px, py = x.policy.state_dict(), y.policy.state_dict()
        assert px.keys() == py.keys() and all(torch.equal(px[k], py[k]) for k in px), x.name
        assert (x.transitions == y.transitions).all(), x.name
        tensors = [k for k, v in x.model.items() if torch.is_tensor(v)]
        assert tensors and all(torch.equal(x.model[k], y.model[k]) for k in tensors), x.name
    assert without_timings(json.loads((a / "results.json").read_text())) == \
        without_timings(json.loads((b / "results.json").read_text()))


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of 2 CPUs for the module; the recipes' --ray joins it."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # The test module's unit functions travel by value: the workers cannot import it.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


# --- units of the executor tests (module level: sent to the workers by value) ---

def threads_and_double(x: int) -> tuple[int, int]:
    return torch.get_num_threads(), 2 * x


def fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("two is not allowed")
    return x


def exits_once(marker: str) -> str:
    """The first attempt's worker process dies (as a killed or out-of-memory worker would)."""
    if not os.path.exists(marker):
        Path(marker).write_text("first attempt")
        os._exit(1)
    return "second attempt"


@pytest.mark.slow
def test_ray_executor_orders_sets_threads_names_failures_and_records_retries(local_ray, tmp_path):
    executor = RayExecutor(threads=2)
    assert executor.map(threads_and_double, [3, 1, 2]) == [(2, 6), (2, 2), (2, 4)]
    record = describe(executor)
    assert record["kind"] == "ray" and record["cpus"] == 2 and record["workers"] == 1
    assert record["threads"] == 2 and record["retried"] == [] and not executor.started_ray
    assert RayExecutor().map(abs, []) == []
    # an exception is deterministic: not retried, and the unit is named
    with pytest.raises(RuntimeError, match=r"unit 1 of 3 failed on Ray after 1 attempt\(s\): "
                                           r"ValueError: two is not allowed"):
        RayExecutor().map(fails_on_two, [1, 2, 3])
    # a dead worker: the unit runs again, and the record says so
    executor = RayExecutor()
    assert executor.map(exits_once, [str(tmp_path / "marker")]) == ["second attempt"]
    assert executor.retried == [{"unit": "unit 0 of 1", "index": 0, "attempts": 2}]
    assert describe(executor)["retried"] == executor.retried
    # no retries left: the unit's failure is raised, named
    with pytest.raises(RuntimeError, match=r"unit 0 of 1 failed on Ray after 1 attempt"):
        RayExecutor(max_retries=0).map(exits_once, [str(tmp_path / "other")])


@pytest.mark.slow
def test_reuse_and_sample_size_on_ray_give_the_in_process_results(local_ray, tmp_path):
    reuse = load_recipe("reuse")
    here = reuse.main([*REUSE, "--out", str(tmp_path / "here")])
    there = reuse.main([*REUSE, "--out", str(tmp_path / "ray"), "--ray"])
    assert here["config"]["executor"]["kind"] == "serial"
    assert there["config"]["executor"]["kind"] == "ray"
    assert there["config"]["executor"]["workers"] == 2 and there["config"]["executor"]["retried"] == []
    on_disk = [json.loads((tmp_path / d / "results.json").read_text()) for d in ("here", "ray")]
    assert without_timings(on_disk[0]) == without_timings(on_disk[1])
    # every method's numbers, and the belief trajectories (beliefs.pt, by its sha256)
    assert on_disk[0]["files"] == on_disk[1]["files"]
    assert [m["per_target_mean"] for m in on_disk[0]["methods"].values()] == \
        [m["per_target_mean"] for m in on_disk[1]["methods"].values()]

    sample_size = load_recipe("sample_size")
    args = ["--domain", "cartpole", "--library", str(ROOT / "zoo" / "cartpole"), "--trials", "2",
            "--episodes", "2", "--oracle-episodes", "1", "--sizes", "50", "100", "--no-plots",
            "--quiet"]
    here = sample_size.main([*args, "--out", str(tmp_path / "size-here")])
    there = sample_size.main([*args, "--out", str(tmp_path / "size-ray"), "--ray"])
    assert there["config"]["executor"]["kind"] == "ray"
    assert list(there["methods"]) == list(here["methods"]) == ["ours_n50", "oracle", "ours_n100"]
    on_disk = [json.loads((tmp_path / d / "results.json").read_text())
               for d in ("size-here", "size-ray")]
    assert without_timings(on_disk[0]) == without_timings(on_disk[1])


@pytest.fixture(scope="module")
def in_process_library(tmp_path_factory):
    """The tiny nav2d library trained in this process: the reference."""
    out = tmp_path_factory.mktemp("here") / "zoo" / "nav2d"
    load_recipe("train_sources").main([*SOURCES, "--out", str(out)])
    return out


@pytest.mark.slow
def test_train_sources_on_ray_gives_the_in_process_library(local_ray, in_process_library,
                                                             tmp_path):
    out = tmp_path / "zoo" / "nav2d"
    results = load_recipe("train_sources").main([*SOURCES, "--out", str(out), "--ray"])
    assert results["config"]["executor"]["kind"] == "ray"
    assert results["config"]["executor"]["retried"] == []
    assert_same_library(in_process_library, out)
    # each source trained into its own folder under --work
    assert sorted(p.name for p in (tmp_path / "zoo" / ".work-nav2d").iterdir()) == \
        ["nav2d-0", "nav2d-1"]


def _ray_worker_of(task: str) -> int | None:
    """The pid of the Ray worker process running the task named ``task`` (its process title is
    ``ray::<task name>``)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")[0].decode()
        except OSError:
            continue
        if cmdline == f"ray::{task}":
            return int(entry.name)
    return None


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="finds the Ray worker's pid in /proc")
def test_a_training_worker_killed_mid_run_is_retried_from_its_checkpoint(
        local_ray, in_process_library, tmp_path):
    """Source 0's worker is killed once its first checkpoint (frame 400 of 1600) is sealed: Ray
    runs the unit again, it resumes from that checkpoint, and the library is the same."""
    out, work = tmp_path / "zoo" / "nav2d", tmp_path / "work"
    first = work / "nav2d-0" / "checkpoints" / "checkpoint-000000000400" / "checksums.json"
    killed = {}

    def kill_after_first_checkpoint():
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not killed:
            pid = _ray_worker_of("torchrl_bpr unit 0 of 2 (source nav2d-0)")
            if first.exists() and pid is not None:
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
    killer.start()
    results = load_recipe("train_sources").main([*SOURCES, "--out", str(out), "--work",
                                                 str(work), "--ray"])
    killer.join(timeout=10)
    assert killed, "the training worker was not found and killed"
    assert results["config"]["executor"]["retried"] == [
        {"unit": "unit 0 of 2 (source nav2d-0)", "index": 0, "attempts": 2}]
    # the retry resumed at frame 400: the first two collector batches were logged once
    logged = (work / "nav2d-0" / "logs" / "scalars" / "train" / "episode_return.csv").read_text()
    frames = [int(line.split(",")[0]) for line in logged.splitlines() if line]
    assert frames.count(200) == 1 and frames.count(400) == 1 and max(frames) == 1600
    assert_same_library(in_process_library, out)


@pytest.mark.slow
def test_continual_trials_on_ray_give_the_in_process_results(local_ray, tmp_path):
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    common = ["--domain", "nav2d", "--library", str(ROOT / "zoo" / "nav2d"), "--targets",
              str(targets), "--trials", "2", "--episodes", "3", "--smoke", "--frames", "400",
              "--no-scratch", "--no-plots", "--quiet", "--novelty", "threshold"]
    recipe = load_recipe("continual")
    here = recipe.main([*common, "--out", str(tmp_path / "here")])
    there = recipe.main([*common, "--out", str(tmp_path / "ray"), "--ray"])
    assert there["config"]["executor"]["kind"] == "ray"
    assert without_timings(here["methods"]) == without_timings(there["methods"])
    for a, b in zip(here["runs"], there["runs"]):
        assert a["returns"] == b["returns"]
