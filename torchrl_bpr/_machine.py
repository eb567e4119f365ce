"""Where a run ran: the CPU, the instruction set torch uses, BLAS, threads and versions.

Results files record it (``results.json``'s ``host``, the benchmarks' JSON), so that a
difference between two runs of the same command can be explained from the files: floating-point
results of MKL and ATen kernels depend on the CPU's instruction set and on the thread count
(``docs/determinism.md``).

Examples:
    >>> from torchrl_bpr._machine import host_info
    >>> info = host_info()
    >>> sorted(info) == sorted(HOST_KEYS)
    True
    >>> info["torch_threads"] >= 1
    True
"""

from __future__ import annotations

import importlib.metadata
import platform
import re
from pathlib import Path

import torch

__all__ = ["HOST_KEYS", "host_info"]

#: The keys of :func:`host_info`.
HOST_KEYS = ("cpu", "machine", "cpu_capability", "blas", "lapack", "mkl", "openmp",
             "torch_threads", "torch_interop_threads", "python", "versions")
_PACKAGES = ("torch", "torchrl", "tensordict", "gpytorch", "numpy", "gymnasium", "mujoco",
             "box2d")


def host_info() -> dict:
    """This process's machine and numerical libraries, as JSON-friendly values.

    ``cpu``: the CPU's model name (``/proc/cpuinfo``, else :func:`platform.processor`);
    ``cpu_capability``: the instruction set torch's CPU kernels dispatch to
    (:func:`torch.backends.cpu.get_cpu_capability`, e.g. ``"AVX2"``, ``"AVX512"``); ``blas`` and
    ``lapack``: the libraries torch was built with; ``mkl``/``openmp``: whether they are
    available; ``torch_threads``/``torch_interop_threads``: the thread counts now; ``versions``
    of the numerical packages that are installed (``None`` for those that are not).
    """
    config = torch.__config__.show()
    return {
        "cpu": _cpu_model(),
        "machine": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "blas": _build_setting(config, "BLAS_INFO"),
        "lapack": _build_setting(config, "LAPACK_INFO"),
        "mkl": torch.backends.mkl.is_available(),
        "openmp": torch.backends.openmp.is_available(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "python": platform.python_version(),
        "versions": {name: _version(name) for name in _PACKAGES},
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _build_setting(config: str, key: str) -> str | None:
    found = re.search(rf"\b{key}=([^,\s]+)", config)
    return found.group(1) if found else None


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None
