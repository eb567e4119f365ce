"""The types the off-policy trainers share: their common hyperparameters
(:class:`OffPolicyConfig`), what an algorithm hands to the loop (:class:`OffPolicyAgent`), what a
trainer returns (:class:`TrainResult`), and the seeds a run derives from its own.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_bpr._config import Config
from torchrl_bpr.trainers.devices import check_device


@dataclass(frozen=True)
class OffPolicyConfig(Config):
    """Hyperparameters shared by the off-policy trainers
    (:class:`~torchrl_bpr.trainers.TD3Config`, :class:`~torchrl_bpr.trainers.DQNConfig`).

    Frozen: a variant is ``dataclasses.replace(config, total_frames=...)``. ``to_dict()`` is what
    a checkpoint records and a resumed run is compared with; ``from_dict`` reads it back.

    Attributes:
        total_frames: environment frames to train for.
        init_random_frames: frames collected with a uniform random policy before learning starts.
        frames_per_batch: frames per collector batch; the gradient steps of a batch run after it.
        batch_size: transitions per gradient step.
        buffer_size: replay-buffer capacity (transitions).
        num_cells: hidden-layer widths of the actor and critic MLPs.
        activation: ``"relu"``, ``"tanh"`` or ``"elu"`` (ReLU is ~20% faster on CPU).
        lr: Adam learning rate.
        gamma: discount factor.
        utd_ratio: gradient updates per environment frame.
        eval_every: frames between deterministic evaluations (one more at the end).
        eval_episodes: episodes per evaluation, from a fixed seed so evaluations are comparable.
        eval_max_steps: step cap of an evaluation episode.
        checkpoint_every: frames per training segment: the training env is reset and reseeded
            at each segment start, and a checkpoint is written at each segment end when
            ``out_dir`` is given. Must be a multiple of ``frames_per_batch``.
        seed: seeds torch, the training environments and the evaluation episodes.
        num_threads: ``torch.set_num_threads`` value (process-wide); ``None`` leaves torch's
            setting alone.
        device: where the networks, their optimisers, the replay buffer and the gradient steps
            live (``"cpu"``, ``"cuda"``, ``"cuda:1"``); the environments stay on the CPU and the
            trained policy and checkpoints come back on it
            (:mod:`~torchrl_bpr.trainers.devices`). Checked when the config is made: a string
            that names no torch device, or CUDA where ``torch.cuda.is_available()`` is
            ``False``, is a ``ValueError``. Like ``num_threads``, a setting of where the run
            happens: a run resumes on another device.
    """

    total_frames: int = 20_000
    init_random_frames: int = 1000
    frames_per_batch: int = 200
    batch_size: int = 256
    buffer_size: int = 1_000_000
    num_cells: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    lr: float = 3e-4
    gamma: float = 0.99
    utd_ratio: float = 1.0
    eval_every: int = 5000
    eval_episodes: int = 5
    eval_max_steps: int = 1000
    checkpoint_every: int = 10_000
    seed: int = 0
    num_threads: int | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        object.__setattr__(self, "num_cells", tuple(int(c) for c in self.num_cells))
        object.__setattr__(self, "device", str(check_device(self.device)))
        for name in ("total_frames", "checkpoint_every"):
            value = getattr(self, name)
            if value <= 0 or value % self.frames_per_batch:
                raise ValueError(
                    f"{name}={value} must be a positive multiple of "
                    f"frames_per_batch={self.frames_per_batch}"
                )
        if self.utd_ratio < 0:
            raise ValueError(f"utd_ratio must be >= 0, got {self.utd_ratio}")
        if self.eval_every <= 0 or self.eval_episodes <= 0:
            raise ValueError("eval_every and eval_episodes must be positive")


@dataclass
class TrainResult:
    """What a trainer returns.

    Attributes:
        policy: the trained actor, a :func:`torchrl_bpr.policies.make_policy` module in eval mode.
        policy_config: the config that rebuilds ``policy`` with ``make_policy``.
        eval_return: mean return of the final deterministic evaluation.
        history: one ``{"frame", "eval_return", "wall"}`` dict per evaluation.
        frames: environment frames trained on.
        wall_seconds: training wall time, summed over resumed parts.
        checkpoint: path of the last checkpoint written, if any.
    """

    policy: TensorDictModule
    policy_config: dict
    eval_return: float
    history: list[dict] = field(default_factory=list)
    frames: int = 0
    wall_seconds: float = 0.0
    checkpoint: Path | None = None


@dataclass
class OffPolicyAgent:
    """What an algorithm hands to :func:`~torchrl_bpr.trainers.loop.run_off_policy`.

    Attributes:
        algo: short name (``"td3"``, ``"dqn"``), used for log and experiment names.
        policy: the deterministic actor being trained (a ``make_policy`` module).
        policy_config: its config.
        exploration_policy: the actor plus its exploration module, used by the collector.
        update: one gradient step ``(sampled_batch, update_index) -> {name: detached loss}``,
            including the target-network update when due.
        exploration_step: called with the number of new frames after every batch (annealing).
        components: checkpointable state (``state_dict`` objects), e.g. loss module, optimisers.
    """

    algo: str
    policy: TensorDictModule
    policy_config: dict
    exploration_policy: TensorDictModule
    update: Callable[[TensorDictBase, int], Mapping[str, torch.Tensor]]
    exploration_step: Callable[[int], None]
    components: dict[str, Any]


def derive_seed(seed: int, *tags: Any) -> int:
    """A 31-bit seed derived from ``seed`` and ``tags``, stable across runs and processes.

    Examples:
        >>> derive_seed(0, "train", 0) == derive_seed(0, "train", 0) != derive_seed(0, "eval")
        True
    """
    text = "/".join(str(t) for t in (seed, *tags))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF
