"""Executors: where an experiment's independent units run, and that it does not matter."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_bpr.executor import (
    ProcessExecutor,
    RayExecutor,
    SerialExecutor,
    describe,
    make_executor,
)
from torchrl_bpr.experiments import cli


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("two is not allowed")
    return x * 10


def _exits_or_sleeps(x: int) -> int:
    import sys
    import time

    if x == 0:
        sys.exit(3)
    time.sleep(300)
    return x


def test_make_executor_and_its_record():
    assert isinstance(make_executor(1), SerialExecutor)
    pool = make_executor(2, threads=1)
    assert isinstance(pool, ProcessExecutor) and pool.workers == 2
    assert describe(pool) == {"kind": "processes", "workers": 2, "threads": 1}
    assert describe(SerialExecutor())["kind"] == "serial"
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            make_executor(bad)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        ProcessExecutor(2, threads=0)


def test_serial_executor_keeps_order_and_raises_the_units_error():
    assert SerialExecutor().map(abs, [-3, 1, -2]) == [3, 1, 2]
    with pytest.raises(ValueError, match="two is not allowed"):
        SerialExecutor().map(_fails_on_two, [1, 2, 3])


@pytest.mark.slow
def test_process_executor_keeps_order_and_names_the_failed_unit():
    pool = ProcessExecutor(2)
    assert pool.map(abs, [-3, 1, -2, 5]) == [3, 1, 2, 5]
    assert pool.map(abs, []) == []
    with pytest.raises(RuntimeError, match=r"unit 1 of 3 failed in a worker process: "
                                           r"ValueError: two is not allowed"):
        pool.map(_fails_on_two, [1, 2, 3])


@pytest.mark.slow
def test_process_executor_names_a_unit_that_exits_and_does_not_wait_for_the_others():
    import time

    started = time.monotonic()
    with pytest.raises(RuntimeError, match=r"unit 0 of 2 failed in a worker process: "
                                           r"SystemExit: 3"):
        ProcessExecutor(2).map(_exits_or_sleeps, [0, 1])
    assert time.monotonic() - started < 200  # the other unit sleeps 300 s


_SLEEP_IN_A_WORKER = """
import time
from torchrl_bpr.executor import ProcessExecutor

if __name__ == "__main__":
    ProcessExecutor(workers=1).map(time.sleep, [120])
"""


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    with contextlib.suppress(OSError):
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_a_worker_ends_when_its_parent_is_killed(tmp_path):
    """A killed parent leaves no worker running its unit on (it would go on writing into the
    output folder a rerun then shares)."""
    script = tmp_path / "parent.py"
    script.write_text(_SLEEP_IN_A_WORKER)
    parent = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path)
    workers = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and parent.poll() is None:
            # the pool's worker: a child of the parent that is not its resource tracker
            workers = [c for c in _children(parent.pid)
                       if "resource_tracker" not in Path(f"/proc/{c}/cmdline").read_text()]
            if workers and all("spawn_main" in Path(f"/proc/{c}/cmdline").read_text()
                               for c in workers):
                break
            time.sleep(0.2)
        assert workers, "the worker process did not start"
        time.sleep(2.0)  # past the worker's initializer
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), "a worker went on after its parent died"
    finally:
        if parent.poll() is None:
            parent.kill()
        for w in workers:  # nothing left behind when the check fails
            with contextlib.suppress(OSError):
                os.kill(w, signal.SIGKILL)


def test_an_unreachable_ray_address_fails_within_the_connect_timeout():
    import time

    started = time.monotonic()
    with pytest.raises(ConnectionError, match=r"cannot reach the Ray cluster at 127.0.0.1:1 "
                                              r"within 10 s \(ConnectionRefusedError"):
        RayExecutor("127.0.0.1:1").map(abs, [1])
    assert time.monotonic() - started < 30
    # the recipes check it while they parse their flags
    parser = argparse.ArgumentParser(prog="recipe", exit_on_error=False)
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()) as err:
        cli.check_executor(parser, 1, "127.0.0.1:1")
    assert "--ray 127.0.0.1:1: cannot reach the Ray cluster" in err.getvalue()


def test_process_executor_refuses_a_lambda_before_starting_workers():
    with pytest.raises(TypeError, match="cannot be sent to a worker process.*not lambdas"):
        ProcessExecutor(2).map(lambda x: x, [1, 2])


def test_builtin_families_and_their_solved_rules_pickle():
    import pickle

    from torchrl_bpr.presets import BUILTIN_NAMES, get_family

    for name in BUILTIN_NAMES:
        family = get_family(name)
        assert pickle.loads(pickle.dumps(family)) == family


def test_make_executor_asks_for_ray_only_with_ray_and_checks_its_settings():
    from torchrl_bpr.executor import RayExecutor

    local = make_executor(threads=2, ray="local")
    assert isinstance(local, RayExecutor) and local.address is None and local.threads == 2
    assert local.num_cpus is None and make_executor(3, 2, ray="local").num_cpus == 6
    cluster = make_executor(ray="head:6379")
    assert cluster.address == "head:6379" and cluster.num_cpus is None
    # nothing started yet: the record has no cluster facts
    assert describe(cluster)["kind"] == "ray" and describe(cluster)["workers"] is None
    with pytest.raises(ValueError, match="workers sizes a local Ray"):
        make_executor(2, ray="head:6379")
    with pytest.raises(ValueError, match="num_cpus sizes a local Ray"):
        RayExecutor("head:6379", num_cpus=4)
    with pytest.raises(ValueError, match="max_retries must be an integer >= 0"):
        RayExecutor(max_retries=-1)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        RayExecutor(threads=0)


def test_the_ray_and_workers_flags_of_the_recipes():
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("recipe_reuse", root / "recipes" / "reuse.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    base = ["--domain", "cartpole", "--out", "runs/x"]
    assert recipe.parse_args(base).ray is None and recipe.parse_args(base).workers == 1
    assert recipe.parse_args([*base, "--ray"]).ray == "local"
    assert recipe.parse_args([*base, "--ray", "--trials", "2"]).ray == "local"
    assert recipe.parse_args([*base, "--ray", "10.0.0.1:6379"]).ray == "10.0.0.1:6379"
    assert recipe.parse_args([*base, "--ray", "--workers", "2"]).workers == 2
    with pytest.raises(SystemExit) as exit_:
        recipe.parse_args([*base, "--ray", "head:6379", "--workers", "2"])
    assert exit_.value.code == 2


_NO_RAY_FROM_THE_PACKAGE = r'''
import importlib.abc, importlib.util, sys, traceback

importers = []

class Watch(importlib.abc.MetaPathFinder):
    """Records which module asks for ray (torchrl's replay-buffer module looks it up itself)."""

    def find_spec(self, name, path=None, target=None):
        if name == "ray":
            frames = [f.f_globals.get("__name__", "") for f, _ in traceback.walk_stack(None)]
            importers.append(next(n for n in frames if not n.startswith(("importlib", "_frozen"))
                                  and n != "__main__"))
        return None

sys.meta_path.insert(0, Watch())
if "--hide-ray" in sys.argv:
    sys.modules["ray"] = None  # as if it were not installed
import torchrl_bpr, torchrl_bpr.experiments, torchrl_bpr.sources, torchrl_bpr.continual
from torchrl_bpr.executor import describe, make_executor
assert make_executor().map(abs, [-2]) == [2] and describe(make_executor())["kind"] == "serial"
make_executor(2)
make_executor(ray="local")  # built, not started
own = [n for n in importers if n.startswith("torchrl_bpr")]
assert not own, own
if "--hide-ray" in sys.argv:
    from torchrl_bpr.envs import MissingExtraError
    try:
        make_executor(ray="local").map(abs, [1])
    except MissingExtraError as err:
        print("ERROR", err)
print("OK", sorted(set(importers)))
'''


def test_the_default_path_never_imports_ray_and_ray_alone_needs_the_extra():
    """The package imports ray in two functions of the executor module alone (read from its
    source); in a fresh interpreter no module of the package looks ray up on import (the import
    system watched: torchrl's own modules do, where ray is installed), the default path runs
    with ray hidden from sys.modules, and a RayExecutor's map then names the extra."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    package = Path(__file__).resolve().parents[1] / "torchrl_bpr"
    found = []

    def visit(node, where, path):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                 [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
        if any(n == "ray" or n.startswith("ray.") for n in names):
            found.append((path.relative_to(package).as_posix(), where))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            where = node.name
        for child in ast.iter_child_nodes(node):
            visit(child, where, path)

    for path in package.rglob("*.py"):
        visit(ast.parse(path.read_text()), "module level", path)
    assert sorted(found) == [("executor.py", "_run_on_ray"), ("executor.py", "import_ray")]

    for hide in ([], ["--hide-ray"]):
        done = subprocess.run([sys.executable, "-c", _NO_RAY_FROM_THE_PACKAGE, *hide],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "OK" in done.stdout
    assert 'running on Ray needs ray: pip install -e ".[ray]"' in done.stdout
