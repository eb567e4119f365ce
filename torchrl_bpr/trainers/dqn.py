"""DQN source-policy trainer for one-hot discrete actions, on :class:`~torchrl.objectives.DQNLoss`.

Why DQN and not REINFORCE (the paper's CartPole learner): a source policy only has to be good on
its own task, and REINFORCE's Monte-Carlo gradient is high-variance and on-policy, so each of the
many CartPole source tasks (different constant pushing forces) would need many thousand episodes
and several seeds to be trusted. DQN re-uses every transition from a replay buffer; with
double-Q targets and Huber loss it reached the 500-step cap of CartPole-v1 by 20k frames and
ended at 500 after 50k frames for both seeds tried (0 and 1, ~140 s each on one CPU thread).
The defaults are adapted from the rl-baselines3-zoo CartPole DQN. Like any DQN on CartPole, the
evaluation curve oscillates on the way (one seed dipped to 16 at 40k frames before recovering),
so check ``result.history``. DQN also shares the whole off-policy loop (checkpoints, evaluation,
logging) with TD3.

Pieces: a greedy :class:`~torchrl.modules.QValueActor` (:func:`torchrl_bpr.policies.make_policy`,
kind ``"qvalue"``), :class:`~torchrl.modules.EGreedyModule` exploration annealed linearly over
``eps_annealing_frames``, :class:`~torchrl.objectives.DQNLoss` (``double_dqn`` optional),
:class:`~torchrl.objectives.HardUpdate` of the target network, gradient-norm clipping.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import OneHot
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.record.loggers import Logger

from torchrl_bpr.policies import make_policy
from torchrl_bpr.trainers.config import OffPolicyAgent, OffPolicyConfig, TrainResult
from torchrl_bpr.trainers.devices import check_device, is_cpu, to_device
from torchrl_bpr.trainers.loop import run_off_policy
from torchrl_bpr.trainers.warm_start import load_initial_policy


@dataclass(frozen=True)
class DQNConfig(OffPolicyConfig):
    """DQN hyperparameters; the shared ones are documented on :class:`OffPolicyConfig`.

    The defaults differ from TD3's where DQN wants it (rl-baselines3-zoo CartPole-v1 settings:
    large learning rate, small batches, half an update per frame run in bursts).

    Attributes:
        eps_init: initial epsilon of the epsilon-greedy exploration.
        eps_end: final epsilon.
        eps_annealing_frames: frames over which epsilon decays linearly (from the first frame).
        target_update_interval: gradient steps between hard target-network copies.
        double_dqn: use the online network to pick the target action (double DQN).
        loss_function: ``"smooth_l1"`` (Huber, as in the DQN paper) or ``"l2"``.
        max_grad_norm: gradient-norm clip (``None``: no clipping).

    Examples:
        >>> DQNConfig(total_frames=50_000).double_dqn
        True
    """

    total_frames: int = 50_000
    frames_per_batch: int = 250
    batch_size: int = 64
    buffer_size: int = 100_000
    lr: float = 2.3e-3
    utd_ratio: float = 0.5
    checkpoint_every: int = 10_000
    eval_every: int = 5_000
    eval_max_steps: int = 500
    eps_init: float = 1.0
    eps_end: float = 0.04
    eps_annealing_frames: int = 8_000
    target_update_interval: int = 125
    double_dqn: bool = True
    loss_function: str = "smooth_l1"
    max_grad_norm: float | None = 10.0


def dqn_policy_config(env: EnvBase, config: DQNConfig) -> dict:
    """The ``make_policy`` config of a Q-value actor for ``env`` (1-D obs, one-hot action)."""
    obs_spec = env.observation_spec_unbatched["observation"]
    action_spec = env.action_spec_unbatched
    if not isinstance(action_spec, OneHot):
        raise TypeError(
            f"DQN trainer needs a OneHot action spec, got {type(action_spec).__name__} "
            "(GymEnv's default for Discrete spaces is one-hot)"
        )
    if obs_spec.ndim != 1:
        raise ValueError(f"DQN trainer expects a 1-D observation, got {obs_spec.shape}")
    return {
        "kind": "qvalue",
        "observation_dim": int(obs_spec.shape[-1]),
        "num_actions": int(action_spec.shape[-1]),
        "num_cells": list(config.num_cells),
        "activation": config.activation,
    }


def train_dqn(
    make_env: Callable[[], EnvBase],
    config: DQNConfig,
    *,
    out_dir: str | Path | None = None,
    logger: Logger | str | None = None,
    progress: bool = True,
    resume: bool = True,
    init_policy: torch.nn.Module | None = None,
) -> TrainResult:
    """Train a greedy Q-value source policy with DQN.

    Arguments, checkpointing, evaluation, logging and seeding are those of
    :func:`~torchrl_bpr.trainers.train_td3`.

    Args:
        make_env: builds one torchrl env with a 1-D ``"observation"`` and a ``OneHot`` action.
        config: hyperparameters.

    Keyword Args:
        out_dir: folder for checkpoints and default CSV logs; ``None``: nothing is written.
        logger: torchrl logger, ``get_logger`` type name, or ``None`` (CSV in ``out_dir``).
        progress: show a tqdm progress bar.
        resume: continue from the checkpoint in ``out_dir`` if there is one.
        init_policy: a Q-value actor of the same architecture whose weights the Q-network (and
            so its target copy) starts from (:mod:`torchrl_bpr.trainers.warm_start`).

    Returns:
        :class:`TrainResult`; ``result.policy`` is ``make_policy(result.policy_config)`` (a greedy
        ``QValueActor``) with trained weights.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> cfg = DQNConfig(total_frames=512, init_random_frames=256, frames_per_batch=128,
        ...                 checkpoint_every=256, num_cells=(16,), eval_every=512,
        ...                 eval_episodes=1, eval_max_steps=50)
        >>> result = train_dqn(lambda: GymEnv("CartPole-v1"), cfg, progress=False)
        >>> result.policy_config["kind"]
        'qvalue'
    """
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    agent = make_dqn_agent(make_env, config, init_policy=init_policy)
    return run_off_policy(
        make_env, config, agent, out_dir=out_dir, logger=logger, progress=progress, resume=resume
    )


def make_dqn_agent(make_env: Callable[[], EnvBase], config: DQNConfig,
                   *, init_policy: torch.nn.Module | None = None) -> OffPolicyAgent:
    """The Q-network, DQN loss, optimiser, epsilon-greedy exploration and one-gradient-step
    ``update`` that :func:`train_dqn` drives; seed torch before calling it for reproducible
    weights. ``init_policy``: the Q-network's starting weights (:func:`train_dqn`'s warm
    start)."""
    device = check_device(config.device)  # before any work: a clear error for a missing GPU
    probe = make_env()
    try:
        policy_config = dqn_policy_config(probe, config)
        action_spec = probe.action_spec_unbatched
    finally:
        probe.close()

    actor = make_policy(policy_config)
    load_initial_policy(actor, init_policy)  # after the seeded init: the other draws are kept
    # Moved before the loss is made from it: the loss shares its parameters.
    to_device(device, actor)
    if not is_cpu(device):
        action_spec = action_spec.to(device)
    loss = DQNLoss(
        actor,
        loss_function=config.loss_function,
        delay_value=True,
        double_dqn=config.double_dqn,
        action_space=action_spec,
    )
    loss.make_value_estimator(gamma=config.gamma)
    target_updater = HardUpdate(loss, value_network_update_interval=config.target_update_interval)
    params = list(loss.value_network_params.flatten_keys().values())
    optimizer = torch.optim.Adam(params, lr=config.lr)
    greedy = EGreedyModule(
        action_spec,
        eps_init=config.eps_init,
        eps_end=config.eps_end,
        annealing_num_steps=config.eps_annealing_frames,
    )
    to_device(device, greedy)
    exploration_policy = TensorDictSequential(actor, greedy)
    update = functools.partial(_dqn_update, loss, optimizer, params, target_updater,
                               config.max_grad_norm)
    return OffPolicyAgent(
        algo="dqn",
        policy=actor,
        policy_config=policy_config,
        exploration_policy=exploration_policy,
        update=update,
        exploration_step=greedy.step,
        components={
            "loss_module": loss,
            "optimizer": optimizer,
            "target_updater": target_updater,
            "exploration": greedy,
        },
    )


def _dqn_update(loss: DQNLoss, optimizer: torch.optim.Optimizer, params: list[torch.Tensor],
                target_updater: HardUpdate, max_grad_norm: float | None,
                batch: TensorDictBase, index: int) -> dict[str, torch.Tensor]:
    """One gradient step of ``loss``, its gradient norm clipped to ``max_grad_norm``, then the
    target updater's step (a hard copy every ``target_update_interval`` of them)."""
    loss_value = loss(batch)["loss"]
    optimizer.zero_grad(set_to_none=True)
    loss_value.backward()
    if max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()
    target_updater.step()
    return {"loss": loss_value.detach()}
