"""The determinism contract's own pieces (docs/determinism.md): the machine a run records, and
runs that differ only in their last bits counted as one."""

from __future__ import annotations

import json

import torch
from contract import assert_record_close

from torchrl_bpr._machine import HOST_KEYS, host_info
from torchrl_bpr.experiments.stats import distinct_runs, summarise_returns


def test_host_info_says_what_the_numbers_depend_on():
    info = host_info()
    assert tuple(info) == HOST_KEYS
    assert info["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["torch_threads"] == torch.get_num_threads()
    assert info["versions"]["torch"] == torch.__version__
    json.dumps(info, allow_nan=False)


def test_trials_apart_in_their_last_bits_are_one_run():
    # two trials of a target as a batched env's rows give them on an AVX-512 CPU (the same run,
    # the last bits of a float32 sum apart), and one really different trial
    base = torch.tensor([-466.66647, -40.5, -39.25])
    copy = base.nextafter(torch.full_like(base, -1e9))
    other = base + torch.tensor([0.0, 0.5, 0.0])
    returns = torch.stack([torch.stack([base, copy]), torch.stack([base, other])])
    keep, over = distinct_runs(returns)
    assert keep.tolist() == [True, False, True, True] and over == "runs"
    exact = summarise_returns(torch.stack([torch.stack([base, base]),
                                           torch.stack([base, other])]))
    assert_record_close(summarise_returns(returns), exact)
    assert not torch.equal(copy, base)
