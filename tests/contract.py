"""The determinism contract's tolerances, as the tests apply them (``docs/determinism.md``).

Bits are compared only between two paths computed in one process. A number recorded on another
machine (a committed library's log-likelihoods, a recorded run) is compared within these
tolerances: MKL and ATen pick kernels by the CPU's instruction set (and batched products block
by batch size), so the last bits of a float differ between machines while every decision the
numbers lead to stays the same.
"""

from __future__ import annotations

import math

import torch

#: Log-likelihoods and beliefs' log-space numbers recorded on another machine: relative to the
#: value's magnitude (a change of the model moves them by far more), with an absolute floor for
#: values near zero.
LOG_LIKELIHOOD_RTOL = 1e-6
LOG_LIKELIHOOD_ATOL = 1e-6
#: Returns (and other sums of rewards) of deterministic envs recorded on another machine.
RETURN_RTOL = 1e-6
RETURN_ATOL = 1e-6
#: A float64 computation whose grouping (batch size, number of tasks) differs between two
#: paths in one process: exact on some CPUs, a few ulps apart on others.
FLOAT64_REGROUPED_RTOL = 1e-12
FLOAT32_REGROUPED_RTOL = 1e-5


def assert_close_across_machines(actual: torch.Tensor, expected: torch.Tensor, *,
                                 rtol: float = LOG_LIKELIHOOD_RTOL,
                                 atol: float = LOG_LIKELIHOOD_ATOL) -> None:
    """``actual`` equals ``expected`` (recorded elsewhere) within the contract's tolerance."""
    torch.testing.assert_close(actual, expected.to(actual.dtype), rtol=rtol, atol=atol)


def assert_close_regrouped(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """Two same-process results of one computation grouped differently: within a few ulps of
    the larger magnitude (``FLOAT64_REGROUPED_RTOL`` / ``FLOAT32_REGROUPED_RTOL``)."""
    rtol = FLOAT64_REGROUPED_RTOL if actual.dtype == torch.float64 else FLOAT32_REGROUPED_RTOL
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=rtol * scale)


def assert_record_close(actual, expected, *, rtol: float = RETURN_RTOL,
                        atol: float = RETURN_ATOL, path: str = "") -> None:
    """Two JSON records (nested dicts, lists, numbers, strings) are equal, their floats within
    ``rtol``/``atol``: integers, strings, booleans and ``None`` (step counts, policy choices,
    digests of discrete sequences) must be the same."""
    where = path or "the record"
    if isinstance(expected, dict):
        assert isinstance(actual, dict) and actual.keys() == expected.keys(), (
            f"{where}: keys {sorted(actual) if isinstance(actual, dict) else actual!r} against "
            f"{sorted(expected)}")
        for k in expected:
            assert_record_close(actual[k], expected[k], rtol=rtol, atol=atol, path=f"{path}.{k}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), (
            f"{where}: {actual!r} against {expected!r}")
        for i, (a, e) in enumerate(zip(actual, expected)):
            assert_record_close(a, e, rtol=rtol, atol=atol, path=f"{path}[{i}]")
    elif isinstance(expected, float) and not isinstance(actual, bool):
        assert isinstance(actual, (int, float)), f"{where}: {actual!r} against {expected!r}"
        assert math.isclose(actual, expected, rel_tol=rtol, abs_tol=atol) or (
            math.isnan(actual) and math.isnan(expected)), f"{where}: {actual!r} against {expected!r}"
    else:
        assert type(actual) is type(expected) and actual == expected, (
            f"{where}: {actual!r} against {expected!r}")
