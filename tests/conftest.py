from __future__ import annotations

import warnings

import pytest
import torch

warnings.filterwarnings("ignore", category=UserWarning, module="torchrl")
# Two cores on CI: one intra-op thread keeps the tests' timings steady and leaves room for
# ParallelEnv workers.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
