"""The names the off-policy trainers' shared modules define, importable from their former
module: :mod:`~torchrl_bpr.trainers.config` (the shared types and seeds),
:mod:`~torchrl_bpr.trainers.exploration`, :mod:`~torchrl_bpr.trainers.checkpoints` and
:mod:`~torchrl_bpr.trainers.loop`."""

from __future__ import annotations

from torchrl_bpr.trainers.checkpoints import (
    CHECKPOINT_CHECKSUMS,
    FilledReplayBufferAdapter,
    NoPickleStateDictAdapter,
    seal_checkpoint,
    verify_checkpoint,
)
from torchrl_bpr.trainers.config import OffPolicyAgent, OffPolicyConfig, TrainResult, derive_seed
from torchrl_bpr.trainers.exploration import (
    GaussianExploration,
    action_half_range,
    gaussian_exploration,
)
from torchrl_bpr.trainers.loop import (
    TRANSITION_KEYS,
    build_replay_buffer,
    evaluate,
    make_evaluator,
    make_logger,
    run_off_policy,
)

__all__ = [
    "CHECKPOINT_CHECKSUMS",
    "FilledReplayBufferAdapter",
    "GaussianExploration",
    "NoPickleStateDictAdapter",
    "OffPolicyAgent",
    "OffPolicyConfig",
    "TRANSITION_KEYS",
    "TrainResult",
    "action_half_range",
    "build_replay_buffer",
    "derive_seed",
    "evaluate",
    "gaussian_exploration",
    "make_evaluator",
    "make_logger",
    "run_off_policy",
    "seal_checkpoint",
    "verify_checkpoint",
]
