"""The benchmarks' JSON files: the keys every one records, and their writer.

Each script in ``benchmarks/`` writes one JSON file (``benchmarks/results/*.json``, read by
``docs/make_performance.py``). :func:`benchmark_record` gives the keys they share, beside the
benchmark's own (``quick``, ``threads``, ``config``, ``rows``, ...):

- ``benchmark``: the script's name (``benchmarks/<name>.py``);
- ``command``: the command that ran it, ``python benchmarks/<name>.py <args>``;
- ``wall_seconds``: the seconds since the run started, to 0.1 s;
- ``torch``: torch's version; ``machine`` and ``processor``: :func:`platform.machine` and
  :func:`platform.processor`; ``host``: the CPU, its instruction set, BLAS and thread counts
  (:func:`torchrl_bpr._machine.host_info`), which explain a difference between two runs.

:func:`write_benchmark` writes a record atomically (a crash leaves the old file or the new one),
as JSON with a trailing newline; a NaN or infinity in it raises :class:`ValueError` before
anything is written (JSON has no such numbers: other readers would refuse the file).

Examples:
    >>> import json, tempfile, time
    >>> from pathlib import Path
    >>> started = time.perf_counter()
    >>> record = benchmark_record("demo", ["--quick", "--note", "quiet"], started=started,
    ...                           drop=("--note",), quick=True, rows=[{"ms": 1.5}])
    >>> record["benchmark"], record["command"], record["quick"]
    ('demo', 'python benchmarks/demo.py --quick', True)
    >>> set(COMMON_KEYS) <= set(record) and record["wall_seconds"] >= 0
    True
    >>> path = Path(tempfile.mkdtemp()) / "demo.json"
    >>> write_benchmark(path, record) == path and json.loads(path.read_text()) == record
    True
    >>> write_benchmark(path, dict(record, rows=[{"ms": float("nan")}]))
    Traceback (most recent call last):
    ...
    ValueError: Out of range float values are not JSON compliant...
    >>> json.loads(path.read_text())["rows"]  # the file written before is still there
    [{'ms': 1.5}]
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch

from .._io import atomic_write_text
from .._machine import host_info

__all__ = ["COMMON_KEYS", "benchmark_command", "benchmark_record", "write_benchmark"]

#: The keys :func:`benchmark_record` gives every record.
COMMON_KEYS = ("benchmark", "command", "wall_seconds", "torch", "machine", "processor", "host")


def benchmark_command(name: str, argv: Sequence[str] | None = None, *, quote: bool = False,
                      drop: Iterable[str] = ()) -> str:
    """``python benchmarks/<name>.py <args>``: the arguments ``argv`` (default ``sys.argv[1:]``)
    joined by spaces, or shell-quoted where ``quote``; the options named in ``drop`` left out
    with their values (``--note x`` and ``--note=x``), for a value recorded on its own."""
    args = _without(list(sys.argv[1:] if argv is None else argv), tuple(drop))
    if quote:
        return shlex.join(["python", f"benchmarks/{name}.py", *args])
    return f"python benchmarks/{name}.py " + " ".join(args)


def benchmark_record(name: str, argv: Sequence[str] | None = None, *, started: float,
                     quote: bool = False, drop: Iterable[str] = (), **fields) -> dict:
    """The record of one run of ``benchmarks/<name>.py``: :data:`COMMON_KEYS`, then ``fields``
    in their order (the rows last, by convention).

    ``started`` is the :func:`time.perf_counter` reading when the run started; ``argv``,
    ``quote`` and ``drop`` make the ``command`` (:func:`benchmark_command`).
    """
    clash = set(fields) & set(COMMON_KEYS)
    if clash:
        raise ValueError(f"{sorted(clash)} are the common keys of a benchmark record")
    return {
        "benchmark": name,
        "command": benchmark_command(name, argv, quote=quote, drop=drop),
        "wall_seconds": round(time.perf_counter() - started, 1),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "host": host_info(),
        **fields,
    }


def write_benchmark(path: str | os.PathLike, record: dict) -> Path:
    """Write ``record`` to ``path`` (its folders made) atomically, as indented JSON ending in a
    newline; a NaN or an infinity raises :class:`ValueError` and leaves ``path`` as it was."""
    text = json.dumps(record, indent=1, allow_nan=False) + "\n"
    path = Path(path)
    atomic_write_text(path, text)
    return path


def _without(args: list[str], options: tuple[str, ...]) -> list[str]:
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in options:
            skip = True
        elif not any(a.startswith(f"{o}=") for o in options):
            out.append(a)
    return out
