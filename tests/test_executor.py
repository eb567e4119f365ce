"""Executors: where an experiment's independent units run, and that it does not matter."""

from __future__ import annotations

import pytest

from torchrl_bpr.harness.executor import (
    ProcessExecutor,
    SerialExecutor,
    describe,
    make_executor,
)


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("two is not allowed")
    return x * 10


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


def test_process_executor_refuses_a_lambda_before_starting_workers():
    with pytest.raises(TypeError, match="cannot be sent to a worker process.*not lambdas"):
        ProcessExecutor(2).map(lambda x: x, [1, 2])


def test_builtin_families_and_their_solved_rules_pickle():
    import pickle

    from torchrl_bpr.presets import BUILTIN_NAMES, get_family

    for name in BUILTIN_NAMES:
        family = get_family(name)
        assert pickle.loads(pickle.dumps(family)) == family
