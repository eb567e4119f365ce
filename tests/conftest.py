from __future__ import annotations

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
