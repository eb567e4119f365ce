"""Where the trainers compute: a checked torch device, the moves onto it, and the CPU copies of
what leaves it.

A trainer's networks, their target copies, the optimisers' state, the replay buffer and every
gradient step live on ``config.device``; the environments stay on the CPU and torchrl's
:class:`~torchrl.collectors.Collector` moves the data between them. What a run hands back or
writes (the trained policy, checkpoints) is on the CPU, so that it loads on any machine. On the
CPU (the default) nothing is moved and nothing is copied: the run is the one it was before
devices existed, bit for bit.

Examples:
    >>> check_device("cpu")
    device(type='cpu')
    >>> check_device("gpu")
    Traceback (most recent call last):
    ...
    ValueError: device 'gpu' is not a torch device: give 'cpu', 'cuda' or 'cuda:<index>'
    >>> is_cpu("cpu"), is_cpu(torch.device("cuda", 0))
    (True, False)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from torchrl_bpr.policies import policy_from_state

_CPU = torch.device("cpu")


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a :class:`torch.device` that this process can compute on.

    Raises:
        ValueError: ``device`` does not name a torch device (``"gpu"``, ``"cuda:x"``), names
            CUDA where ``torch.cuda.is_available()`` is ``False`` (no GPU, or a CPU-only torch
            build) or a CUDA index past ``torch.cuda.device_count()``, or names another kind
            of device torch does not report available.
    """
    parsed = None
    if isinstance(device, (str, torch.device)):
        try:
            parsed = torch.device(device)
        except (RuntimeError, ValueError):
            pass
    if parsed is None:
        raise ValueError(f"device {device!r} is not a torch device: give 'cpu', 'cuda' or "
                         "'cuda:<index>'")
    if parsed.type == "cpu":
        return parsed
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device {str(parsed)!r}: torch.cuda.is_available() is False here (no CUDA GPU, "
                f"or a CPU-only torch build: torch {torch.__version__}); train on 'cpu'")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"device {str(parsed)!r}: this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s) (torch.cuda."
                             "device_count()), numbered from 0")
        return parsed
    backend = getattr(torch, parsed.type, None)
    available = getattr(backend, "is_available", None)
    if available is None or not available():
        raise ValueError(f"device {str(parsed)!r}: torch.{parsed.type}.is_available() is not "
                         "True here; train on 'cpu' or 'cuda'")
    return parsed


def is_cpu(device: str | torch.device) -> bool:
    """Whether ``device`` is the CPU (where nothing is moved)."""
    return torch.device(device).type == "cpu"


def to_device(device: torch.device, *modules: torch.nn.Module) -> None:
    """Move ``modules`` onto ``device`` in place (``Module.to`` keeps the parameter objects, so
    what shares them still does); nothing is done on the CPU, where they were built."""
    if not is_cpu(device):
        for module in modules:
            module.to(device)


def placed_env(env: EnvBase, device: torch.device) -> EnvBase:
    """``env`` for a policy on ``device``: an env of no device (a gymnasium env's default) is
    put on the CPU, so that torchrl knows where to move the policy's inputs from and its
    actions back to; nothing changes on the CPU or for an env that has its own device."""
    if is_cpu(device) or env.device is not None:
        return env
    return env.to(_CPU)


def on_cpu(obj: Any) -> Any:
    """``obj`` (a tensor, or mappings, lists and tuples of them and of plain values) with its
    tensors on the CPU; ``obj`` itself when they all are already (a ``state_dict`` keeps its
    type and metadata)."""
    if not _off_cpu(obj):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, Mapping):
        return type(obj)((k, on_cpu(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def _off_cpu(obj: Any) -> bool:
    if isinstance(obj, torch.Tensor):
        return obj.device.type != "cpu"
    if isinstance(obj, Mapping):
        return any(_off_cpu(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_off_cpu(v) for v in obj)
    return False


def cpu_policy(policy: TensorDictModule, policy_config: dict) -> TensorDictModule:
    """``policy`` as a trainer returns it: on the CPU, in eval mode. A policy elsewhere is
    rebuilt there from ``policy_config`` and its weights (the global RNG left as it was)."""
    if not _off_cpu(dict(policy.state_dict())):
        return policy.eval()
    with torch.random.fork_rng(devices=[]):
        copy = policy_from_state(policy_config, on_cpu(dict(policy.state_dict())))
    return copy.eval()
