"""Where the independent runs of an experiment execute: in this process, or in worker
processes on this machine's cores.

An experiment's unit of work (a continual trial, ...) is a top-level function of one item whose
seed is derived from the item alone, so a run's results do not depend on where or in which
order its units execute. An executor maps such a function over the items and returns the
results in the items' order.

- :class:`SerialExecutor`: in this process, one after another (the default).
- :class:`ProcessExecutor`: ``workers`` spawned worker processes, each with ``threads`` torch
  threads (``workers * threads`` should not exceed the cores: oversubscribed OpenMP threads cost
  far more than they give).

Example:
    >>> from torchrl_bpr.harness.executor import make_executor
    >>> make_executor(workers=1).map(abs, [-1, 2, -3])
    [1, 2, 3]
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import pickle
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

import torch


class Executor(Protocol):
    """Maps a picklable function over items; the results come back in the items' order."""

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list: ...


class SerialExecutor:
    """Every unit in this process, one after another."""

    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list:
        return [fn(item) for item in items]

    def __repr__(self) -> str:
        return "SerialExecutor()"


def _init_worker(threads: int, families: list) -> None:
    torch.set_num_threads(threads)
    from ..presets import register_domain

    for family in families:  # the families registered in the parent at run time
        register_domain(family)


def _registered_families() -> list:
    from ..presets import BUILTIN_NAMES, get_family, registered_names

    return [get_family(name) for name in registered_names() if name not in BUILTIN_NAMES]


def _check_picklable(fn: Callable, items: list) -> None:
    try:
        pickle.dumps((fn, items))
    except (pickle.PicklingError, TypeError, AttributeError) as err:
        raise TypeError(
            "a unit of work cannot be sent to a worker process: " + str(err) + ". Worker "
            "processes need module-level functions, not lambdas or local functions (a task "
            "family's solved rule: torchrl_bpr.presets.rules); or run with workers=1") from err


class ProcessExecutor:
    """Units in ``workers`` spawned processes of this machine, ``threads`` torch threads each.

    Spawned, not forked: a fork copies the parent's OpenMP and torch thread pools in whatever
    state they are, and a spawned worker imports the package afresh. ``fn`` and the items must
    therefore be picklable (a top-level function, plain data; checked before any worker
    starts), and task families registered in this process at run time are registered in each
    worker too. A unit that raises stops the map with that unit's error, its index named.
    """

    def __init__(self, workers: int, threads: int = 1):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        if int(threads) != threads or threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        self.workers, self.threads = int(workers), int(threads)

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list:
        items = list(items)
        if not items:
            return []
        families = _registered_families()
        _check_picklable(fn, [items, families])
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(
                max_workers=min(self.workers, len(items)), mp_context=context,
                initializer=_init_worker, initargs=(self.threads, families)) as pool:
            futures = [pool.submit(fn, item) for item in items]
            results = []
            for i, future in enumerate(futures):
                try:
                    results.append(future.result())
                except Exception as err:
                    for f in futures:
                        f.cancel()
                    raise RuntimeError(f"unit {i} of {len(items)} failed in a worker process: "
                                       f"{type(err).__name__}: {err}") from err
            return results

    def __repr__(self) -> str:
        return f"ProcessExecutor(workers={self.workers}, threads={self.threads})"


def make_executor(workers: int = 1, threads: int = 1) -> SerialExecutor | ProcessExecutor:
    """:class:`SerialExecutor` for ``workers == 1``, else :class:`ProcessExecutor`."""
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return SerialExecutor() if workers == 1 else ProcessExecutor(workers, threads)


def describe(executor: Executor) -> dict:
    """The ``executor`` record of a results.json: kind, workers, threads per worker."""
    kind = {"SerialExecutor": "serial", "ProcessExecutor": "processes"}.get(
        type(executor).__name__, type(executor).__name__)
    return {"kind": kind, "workers": int(getattr(executor, "workers", 1)),
            "threads": int(getattr(executor, "threads", torch.get_num_threads()))}


__all__: Sequence[str] = ["Executor", "ProcessExecutor", "SerialExecutor", "describe",
                          "make_executor"]
