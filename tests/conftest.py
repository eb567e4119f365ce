from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torchrl.envs.transforms import _base as _transforms_base

# Two cores on CI: one intra-op thread keeps the tests' timings steady and leaves room for
# ParallelEnv workers.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(autouse=True)
def _nested_env_warning_every_test():
    """torchrl warns about a nested TransformedEnv once per process; re-arm it for every test so
    that the error filter in pyproject.toml catches each test that nests one."""
    _transforms_base._AUTO_UNWRAP_WARNING_EMITTED = False
    yield


@pytest.fixture(autouse=True)
def _threads_unchanged(request):
    """A test leaves the process's intra-op thread count as it found it: results depend on it,
    so a change would make the tests after it depend on the order they run in. torchrl's own
    batched envs set it when they close (``torchrl_bpr.rollout`` keeps it for the envs it
    builds and closes); a test that closes one itself is marked ``torchrl_batched_env``."""
    threads = torch.get_num_threads()
    yield
    after = torch.get_num_threads()
    torch.set_num_threads(threads)
    if request.node.get_closest_marker("torchrl_batched_env") is None:
        assert after == threads, f"the test changed torch's thread count from {threads} to {after}"


@pytest.fixture
def stand_in_logger(monkeypatch):
    """The recipes' ``--logger tensorboard`` runs as if its package were installed, torchrl's
    TensorboardLogger replaced by a CSVLogger named ``fake-tensorboard`` (what the trainers
    would log to it); the fixture is the list of ``(type, log folder)`` of each logger made."""
    from torchrl.record.loggers import CSVLogger

    import torchrl_bpr.trainers.loop as loop

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda package, *a: (
        find_spec("json") if package == "tensorboard" else find_spec(package, *a)))
    made = []

    def get_logger(logger_type, logger_name, experiment_name):
        made.append((logger_type, Path(logger_name)))
        return CSVLogger(exp_name=f"fake-{logger_type}", log_dir=logger_name, video_format="pt")

    monkeypatch.setattr(loop, "get_logger", get_logger)
    return made
