"""Where the independent runs of an experiment execute: in this process, in worker processes on
this machine's cores, or as tasks of a Ray cluster.

An experiment's unit of work (a continual trial, ...) is a top-level function of one item whose
seed is derived from the item alone, so a run's results do not depend on where or in which
order its units execute. An executor maps such a function over the items and returns the
results in the items' order.

- :class:`SerialExecutor`: in this process, one after another (the default).
- :class:`ProcessExecutor`: ``workers`` spawned worker processes, each with ``threads`` torch
  threads (``workers * threads`` should not exceed the cores: oversubscribed OpenMP threads cost
  far more than they give).
- :class:`RayExecutor`: one Ray task per unit, on a local Ray or a cluster's nodes, each task
  asking for ``threads`` CPUs and running ``threads`` torch threads; a unit whose worker or node
  dies is run again (the ``ray`` extra: ``pip install -e ".[ray]"``; ``docs/scale_out.md``).

Ray is imported only when a :class:`RayExecutor` maps its first units.

Example:
    >>> from torchrl_bpr.executor import make_executor
    >>> make_executor(workers=1).map(abs, [-1, 2, -3])
    [1, 2, 3]
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import multiprocessing.connection
import os
import pickle
import socket
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

import torch

from .envs import MissingExtraError
from .presets import BUILTIN_NAMES, get_family, register_domain, registered_names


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
    _exit_with_parent()
    torch.set_num_threads(threads)
    for family in families:  # the families registered in the parent at run time
        register_domain(family)


def _exit_with_parent() -> None:
    """End this worker process when its parent dies (killed, crashed). Left running, a worker
    would go on with its unit, training and writing into the output folder that a rerun of
    the same command then shares with it."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _registered_families() -> list:
    return [get_family(name) for name in registered_names() if name not in BUILTIN_NAMES]


def _check_picklable(fn: Callable, items: list) -> None:
    try:
        pickle.dumps((fn, items))
    except (pickle.PicklingError, TypeError, AttributeError) as err:
        raise TypeError(
            "a unit of work cannot be sent to a worker process: " + str(err) + ". Worker "
            "processes need module-level functions, not lambdas or local functions (a task "
            "family's solved rule: torchrl_bpr.presets.rules); or run with workers=1") from err


def unit_label(item: Any, index: int, count: int) -> str:
    """``"unit I of N"``, with the item's ``unit_name`` (``"source nav2d-1"``, ``"trial 3"``)
    where it has one: how a failed or retried unit is named."""
    name = getattr(item, "unit_name", None)
    return f"unit {index} of {count}" + (f" ({name})" if name else "")


class ProcessExecutor:
    """Units in ``workers`` spawned processes of this machine, ``threads`` torch threads each.

    Spawned, not forked: a fork copies the parent's OpenMP and torch thread pools in whatever
    state they are, and a spawned worker imports the package afresh. ``fn`` and the items must
    therefore be picklable (a top-level function, plain data; checked before any worker
    starts), and task families registered in this process at run time are registered in each
    worker too. A unit that raises (or calls ``sys.exit``) stops the map at once: the queued
    units are cancelled, the running ones ended, and a ``RuntimeError`` names the unit and
    its error.
    """

    def __init__(self, workers: int, threads: int = 1):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.workers, self.threads = int(workers), _threads(threads)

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
            concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
            # Every exception a unit raised, SystemExit included (a unit's sys.exit(3) is its
            # failure, not this process's exit), is reported at once, naming the unit.
            failed = next((i for i, f in enumerate(futures)
                           if f.done() and not f.cancelled() and f.exception() is not None),
                          None)
            if failed is not None:
                _stop_workers(pool, futures)
                err = futures[failed].exception()
                raise RuntimeError(f"{unit_label(items[failed], failed, len(items))} failed in "
                                   f"a worker process: {type(err).__name__}: {err}") from err
            return [f.result() for f in futures]

    def __repr__(self) -> str:
        return f"ProcessExecutor(workers={self.workers}, threads={self.threads})"


def _stop_workers(pool: concurrent.futures.ProcessPoolExecutor, futures: list) -> None:
    """Cancel the queued units and end the running ones: a failed map does not wait for its
    slowest unit."""
    for f in futures:
        f.cancel()
    terminate = getattr(pool, "terminate_workers", None)  # Python 3.14
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


#: How long a cluster address may take to accept a connection before the run is refused.
CONNECT_TIMEOUT_S = 10.0


def _check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse a ``HOST:PORT`` that accepts no connection within ``timeout`` seconds: ``ray.init``
    would retry it for minutes, printing GCS warnings. Other address forms (``ray://``, a
    bare host) are left to Ray."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(
            f"cannot reach the Ray cluster at {address} within {timeout:g} s "
            f"({type(err).__name__}: {err}): start it there (ray start --head --port "
            f"{port}), or check the address") from err


def _threads(threads: int) -> int:
    if int(threads) != threads or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    return int(threads)


def import_ray():
    """The ``ray`` module, or a :class:`~torchrl_bpr.envs.MissingExtraError` naming the
    ``ray`` extra."""
    try:
        import ray
    except ImportError as err:
        raise MissingExtraError(
            'running on Ray needs ray: pip install -e ".[ray]" (in the torchrl-bpr checkout; '
            f"every node of a cluster needs it too). The import failed with: {err}") from err
    return ray


def _attempt_log_class() -> type:
    """The class of the Ray actor that counts how many times each unit started (a retried unit
    starts again). Made in a function, so that it travels to the actor by value: the actor's
    process imports neither torch nor this package, and starts in milliseconds."""

    class AttemptLog:
        def __init__(self):
            self.counts: dict = {}

        def start(self, key: tuple) -> int:
            self.counts[key] = self.counts.get(key, 0) + 1
            return self.counts[key]

        def attempts(self, run: int) -> dict:
            return {i: n for (r, i), n in self.counts.items() if r == run}

    return AttemptLog


def _run_on_ray(fn: Callable[[Any], Any], item: Any, key: tuple[int, int], threads: int,
                families: list, attempts) -> Any:
    """A Ray task: count the attempt, set the torch threads to the task's CPUs, register the
    driver's run-time families, run the unit."""
    if attempts is not None:
        import ray

        try:
            ray.get(attempts.start.remote(key))
        except Exception:  # the count is a record; a lost one must not fail the unit
            pass
    _init_worker(threads, families)
    return fn(item)


class RayExecutor:
    """One Ray task per unit: on a new local Ray (``address=None``) or the cluster at ``address``
    (``"HOST:6379"``; ``"auto"``: the one ``RAY_ADDRESS`` names, or else the one ``ray start``
    runs on this machine).

    Ray is initialised on the first :meth:`map`, and only where this process has not initialised
    it already (a caller's ``ray.init(...)`` is used as it is); ``num_cpus`` caps a local Ray's
    CPUs (default: all of this machine's). Each task asks for ``threads`` CPUs and runs with
    ``torch.set_num_threads(threads)``, so Ray runs at most CPUs / threads units at once and
    ``--threads`` and Ray's ``num_cpus`` agree. Task families registered in this process at run
    time are registered in each task too. The results come back in the items' order.

    A cluster ``HOST:PORT`` that accepts no connection within :data:`CONNECT_TIMEOUT_S`
    seconds is a ``ConnectionError`` naming it, before Ray is imported.

    Failures: a unit whose worker process or node dies is run again up to ``max_retries`` times
    (Ray's task retries); so is one that raises one of ``retry_exceptions`` (default
    ``OSError``: a transient failure of shared storage or the network). Any other exception is
    raised by the same unit with the same seed every time, so it is not retried. A retry is
    safe because a unit depends on its item alone: a reuse or sample-size unit starts over, a
    training unit resumes from its newest checkpoint. A unit that still fails stops the map
    (the other units are cancelled) with a ``RuntimeError`` naming it (:func:`unit_label`) and
    its attempts; every unit that ran more than once is listed in :attr:`retried` (and in
    :meth:`record`, the ``executor`` of a ``results.json``) and said on stderr.
    """

    def __init__(self, address: str | None = None, threads: int = 1, *,
                 num_cpus: int | None = None, max_retries: int = 3,
                 retry_exceptions: Sequence[type[BaseException]] = (OSError,)):
        if address is not None and (not isinstance(address, str) or not address):
            raise ValueError(f"address is a Ray cluster's address or None, got {address!r}")
        if address is not None and num_cpus is not None:
            raise ValueError("num_cpus sizes a local Ray; a cluster's CPUs are those its nodes "
                             "were started with (ray start --num-cpus)")
        if num_cpus is not None and (int(num_cpus) != num_cpus or num_cpus < 1):
            raise ValueError(f"num_cpus must be a positive integer, got {num_cpus!r}")
        if int(max_retries) != max_retries or max_retries < 0:
            raise ValueError(f"max_retries must be an integer >= 0, got {max_retries!r}")
        self.address, self.threads = address, _threads(threads)
        self.num_cpus = None if num_cpus is None else int(num_cpus)
        self.max_retries = int(max_retries)
        self.retry_exceptions = tuple(retry_exceptions)
        #: ``{"unit", "index", "attempts"}`` of every unit that ran more than once, all maps.
        self.retried: list[dict] = []
        self.started_ray = False  # whether this executor called ray.init
        self._ray = None
        self._task = None
        self._attempts = None
        self._runs = 0

    def _start(self):
        if self._ray is None and self.address not in (None, "auto"):
            _check_reachable(self.address)
        ray = import_ray()
        if not ray.is_initialized():
            if self.address is None:  # "local": a new local Ray, whatever RAY_ADDRESS says
                ray.init(address="local", num_cpus=self.num_cpus)
            else:
                ray.init(address=self.address)
            self.started_ray = True
        if self._task is None:
            self._task = ray.remote(_run_on_ray)
        if self._attempts is None:
            self._attempts = ray.remote(num_cpus=0)(_attempt_log_class()).remote()
        self._ray = ray
        return ray

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list:
        items = list(items)
        if not items:
            return []
        ray = self._start()
        run, self._runs = self._runs, self._runs + 1
        n = len(items)
        families = ray.put(_registered_families())
        options = dict(num_cpus=self.threads, max_retries=self.max_retries,
                       retry_exceptions=list(self.retry_exceptions) or False)
        refs = [self._task.options(name=f"torchrl_bpr {unit_label(item, i, n)}", **options)
                .remote(fn, item, (run, i), self.threads, families, self._attempts)
                for i, item in enumerate(items)]
        where = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * n
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = where[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayError as err:
                        cause = getattr(err, "cause", None) or err
                        tries = self._attempt_counts(run).get(i)
                        raise RuntimeError(
                            f"{unit_label(items[i], i, n)} failed on Ray after "
                            f"{tries if tries else 'its'} attempt(s): "
                            f"{type(cause).__name__}: {cause}") from err
        except BaseException:
            for ref in pending:
                try:
                    ray.cancel(ref)
                except Exception:  # already finished, or its worker is gone
                    pass
            raise
        finally:
            self._record_retries(run, items)
        return results

    def _attempt_counts(self, run: int) -> dict[int, int]:
        try:
            return self._ray.get(self._attempts.attempts.remote(run), timeout=60)
        except Exception:  # the record is lost, not the results
            return {}

    def _record_retries(self, run: int, items: list) -> None:
        for i, count in sorted(self._attempt_counts(run).items()):
            if count > 1:
                label = unit_label(items[i], i, len(items))
                self.retried.append({"unit": label, "index": i, "attempts": count})
                print(f"note: {label} ran {count} times on Ray (a worker or node died, or a "
                      "transient error); its result is its last attempt's", file=sys.stderr,
                      flush=True)

    @property
    def cpus(self) -> int | None:
        """The Ray cluster's CPUs, once Ray is initialised (``None`` before)."""
        if self._ray is None or not self._ray.is_initialized():
            return None
        return int(self._ray.cluster_resources().get("CPU", 0))

    @property
    def workers(self) -> int | None:
        """The number of units that run at once, the cluster's CPUs / ``threads`` (``None``
        before Ray is initialised)."""
        cpus = self.cpus
        return None if cpus is None else max(1, cpus // self.threads)

    def record(self) -> dict:
        """The ``executor`` record of a ``results.json``."""
        nodes = None
        if self.cpus is not None:
            nodes = sum(1 for node in self._ray.nodes() if node.get("Alive"))
        return {"kind": "ray", "address": self.address or "local", "workers": self.workers,
                "threads": self.threads, "cpus": self.cpus, "nodes": nodes,
                "max_retries": self.max_retries,
                "retry_exceptions": [e.__name__ for e in self.retry_exceptions],
                "retried": list(self.retried)}

    def shutdown(self) -> None:
        """Shut Ray down if this executor started it (else leave the caller's Ray running)."""
        if self.started_ray and self._ray is not None:
            self._ray.shutdown()
        self.started_ray, self._task, self._attempts = False, None, None

    def __repr__(self) -> str:
        return f"RayExecutor(address={self.address!r}, threads={self.threads})"


def make_executor(workers: int = 1, threads: int = 1, ray: str | None = None
                  ) -> SerialExecutor | ProcessExecutor | RayExecutor:
    """:class:`SerialExecutor` for ``workers == 1``, else :class:`ProcessExecutor`; with
    ``ray`` (``"local"``: start a local Ray; else the address of a cluster to join), a
    :class:`RayExecutor`, whose local Ray then has ``workers * threads`` CPUs where
    ``workers > 1`` (a cluster's size is its own)."""
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if ray is not None:
        if ray != "local" and workers > 1:
            raise ValueError("workers sizes a local Ray; a cluster runs as many units as its "
                             "CPUs allow (ray start --num-cpus)")
        return RayExecutor(None if ray == "local" else ray, threads,
                           num_cpus=workers * threads if workers > 1 else None)
    return SerialExecutor() if workers == 1 else ProcessExecutor(workers, threads)


def describe(executor: Executor) -> dict:
    """The ``executor`` record of a results.json: kind, workers, threads per worker (and, for
    Ray, the address, CPUs, nodes, retry settings and the retried units)."""
    if hasattr(executor, "record"):
        return executor.record()
    kind = {"SerialExecutor": "serial", "ProcessExecutor": "processes"}.get(
        type(executor).__name__, type(executor).__name__)
    return {"kind": kind, "workers": int(getattr(executor, "workers", 1)),
            "threads": int(getattr(executor, "threads", torch.get_num_threads()))}


__all__: Sequence[str] = ["Executor", "ProcessExecutor", "RayExecutor", "SerialExecutor",
                          "describe", "import_ray", "make_executor", "unit_label"]
