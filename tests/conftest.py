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
