"""Source-policy trainers: TD3 (continuous actions), DQN (one-hot discrete actions), and the
collection of a trained policy's transition samples.

Both trainers return a :class:`TrainResult` whose ``policy`` is
``torchrl_bpr.policies.make_policy(result.policy_config)`` with trained weights, so a policy
library can store it as config + ``state_dict``. They train on ``config.device`` (``"cpu"``, or
``"cuda"`` where a GPU is), the environments staying on the CPU; the policy and the
checkpoints come back on the CPU (:mod:`torchrl_bpr.trainers.devices`).

Examples:
    >>> from torchrl.envs import GymEnv
    >>> from torchrl_bpr.trainers import TD3Config, collect_transitions, train_td3
    >>> cfg = TD3Config(total_frames=400, init_random_frames=200, frames_per_batch=100,
    ...                 checkpoint_every=200, batch_size=32, num_cells=(16,),
    ...                 eval_every=400, eval_episodes=1, eval_max_steps=50)
    >>> result = train_td3(lambda: GymEnv("Pendulum-v1"), cfg, progress=False)
    >>> data = collect_transitions(lambda: GymEnv("Pendulum-v1"), result.policy, 100)
    >>> data.batch_size
    torch.Size([100])
"""

from __future__ import annotations

from torchrl_bpr.trainers.checkpoints import seal_checkpoint, verify_checkpoint
from torchrl_bpr.trainers.config import OffPolicyConfig, TrainResult
from torchrl_bpr.trainers.data import (
    SAMPLE_KEYS,
    collect_mixed_transitions,
    collect_transitions,
    exploration_module,
)
from torchrl_bpr.trainers.dqn import DQNConfig, dqn_policy_config, train_dqn
from torchrl_bpr.trainers.solve import evaluate_policy, train_until_solved
from torchrl_bpr.trainers.td3 import TD3Config, make_td3_agent, td3_policy_config, train_td3

__all__ = [
    "DQNConfig",
    "OffPolicyConfig",
    "SAMPLE_KEYS",
    "TD3Config",
    "TrainResult",
    "collect_mixed_transitions",
    "collect_transitions",
    "dqn_policy_config",
    "evaluate_policy",
    "exploration_module",
    "make_td3_agent",
    "seal_checkpoint",
    "td3_policy_config",
    "train_dqn",
    "train_td3",
    "train_until_solved",
    "verify_checkpoint",
]
