"""One torchrl env holding many tasks of a domain: the batch the trials of all targets run in.

The default backend of :func:`make_batched_env` is gymnasium's ``SyncVectorEnv`` with
auto-reset disabled, wrapped by torchrl's :class:`~torchrl.envs.GymWrapper`: a batch of B tasks
steps in one call, with partial resets on the ``"_reset"`` mask, so a
:class:`~torchrl_bpr.BeliefTransform` on top works on ``[B, n]``. On nav2d it is about 10x
faster than a :class:`~torchrl.envs.SerialEnv` of ``envs.make`` envs (about 35 us against
330 us per sub-env step); ``backend="serial"`` builds that instead (the same tasks; the same
returns on the deterministic nav2d, as the tests check).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Sequence
from typing import Any, Literal

import gymnasium as gym
import torch
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, SerialEnv, TransformedEnv

from .. import envs

__all__ = ["make_batched_env"]


@contextlib.contextmanager
def _keeping_num_threads() -> Iterator[None]:
    """Leaves the process's intra-op thread count as it was on entry.

    torchrl's batched envs (``SerialEnv``, ``ParallelEnv``) set it when they close, to
    ``min(threads at torchrl's import, threads now + workers)``: they give back what a
    ``ParallelEnv`` took at start, and a ``SerialEnv``, which took none, raises it. Results depend
    on the thread count (a float64 reduction splits differently), so a ``--threads 1`` run that
    closed an env would run what follows with more threads, and other numbers.
    """
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


class _SerialEnv(SerialEnv):
    """torchrl's ``SerialEnv`` whose ``close`` (explicit or from ``__del__``) keeps the process's
    thread count (:func:`_keeping_num_threads`)."""

    def close(self, *args, **kwargs):
        with _keeping_num_threads():
            return super().close(*args, **kwargs)


def make_batched_env(
    domain: str,
    tasks: Sequence[dict[str, Any]],
    *,
    seed: int | None = None,
    backend: Literal["vector", "serial"] = "vector",
) -> EnvBase:
    """A torchrl env of batch ``[len(tasks)]``, sub-env i being ``tasks[i]`` of ``domain``.

    Args:
        domain: a domain of :mod:`torchrl_bpr.envs`.
        tasks: the task parameters of each sub-env (dicts of ``TaskFamily.param_names``).

    Keyword Args:
        seed: seeds the sub-envs, each differently (``seed + i`` for sub-env i of the vector
            backend; torchrl's seed chain for the serial one).
        backend: ``"vector"`` (gymnasium ``SyncVectorEnv``, default) or ``"serial"``
            (torchrl ``SerialEnv`` of :func:`torchrl_bpr.envs.make`).

    Observations are float32 in every domain, as :func:`torchrl_bpr.envs.make` makes them.
    """
    tasks = [dict(t) for t in tasks]
    if not tasks:
        raise ValueError("make_batched_env needs at least one task")
    if backend == "serial":
        fns = [functools.partial(envs.make, domain, **t) for t in tasks]
        env = _SerialEnv(len(tasks), fns)
    elif backend == "vector":
        fns = [functools.partial(envs.make_gym, domain, **t) for t in tasks]
        vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        env = GymWrapper(vec)
        if any(spec.dtype == torch.float64 for spec in env.observation_spec.values(True, True)):
            env = TransformedEnv(env, DoubleToFloat())
    else:
        raise ValueError(f"backend must be 'vector' or 'serial', got {backend!r}")
    if seed is not None:
        env.set_seed(int(seed))
    return env

