"""Warm starts: a new policy's training begins from an existing policy's weights.

A continual agent's learning phase can start from the library policy that does best on the
target instead of from a fresh initialisation. The trainers copy the initial policy's weights
into their actor before the loss is built from it, so the loss's target networks start from the
same weights. DQN's policy is its Q-network, so a warm DQN run starts with the whole value
function; a warm TD3 run starts its actor only (the library stores no critics).

Examples:
    >>> import torch
    >>> from torchrl_bpr.policies import make_policy
    >>> from torchrl_bpr.trainers.warm_start import load_initial_policy
    >>> config = {"kind": "qvalue", "observation_dim": 4, "num_actions": 2, "num_cells": [8],
    ...           "activation": "relu"}
    >>> source, fresh = make_policy(config), make_policy(config)
    >>> load_initial_policy(fresh, source)
    >>> all(torch.equal(a, b) for a, b in zip(fresh.parameters(), source.parameters()))
    True
"""

from __future__ import annotations

import torch
from torch import nn


def load_initial_policy(actor: nn.Module, initial: nn.Module | None) -> None:
    """Copy ``initial``'s weights into ``actor`` in place (``None``: leave it as it is, a fresh
    initialisation); the two must have the same
    parameters and shapes (the same ``make_policy`` config), else a ``ValueError`` names the
    first difference. ``initial`` is left unchanged (its tensors are copied, not shared)."""
    if initial is None:
        return
    target, source = actor.state_dict(), initial.state_dict()
    missing = sorted(set(target) - set(source))
    extra = sorted(set(source) - set(target))
    if missing or extra:
        raise ValueError(
            f"the initial policy does not match the trained policy's architecture: "
            f"missing {missing[:3]}, unexpected {extra[:3]} (give a policy made from the same "
            f"make_policy config: same kind, sizes and activation)")
    for key, value in source.items():
        if value.shape != target[key].shape:
            raise ValueError(
                f"the initial policy does not match the trained policy's architecture: "
                f"{key!r} has shape {tuple(value.shape)}, the trained policy's "
                f"{tuple(target[key].shape)}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"the initial policy's {key!r} holds non-finite weights")
    actor.load_state_dict(source, strict=True)  # copied into actor's own tensors
