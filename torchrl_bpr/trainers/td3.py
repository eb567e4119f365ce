"""TD3 source-policy trainer (continuous actions), on :class:`~torchrl.objectives.TD3Loss`.

The agent is the one of ``pytorch/rl:sota-implementations/td3``: a deterministic actor
(:func:`torchrl_bpr.policies.make_policy`, kind ``"deterministic"``: MLP then
:class:`~torchrl.modules.TanhModule` into the action bounds), two Q-networks inside
:class:`~torchrl.objectives.TD3Loss` (clipped double-Q, target policy smoothing), Polyak target
updates with :class:`~torchrl.objectives.SoftUpdate`, delayed actor updates, and Gaussian
exploration with :class:`~torchrl.modules.AdditiveGaussianModule`. The loop, checkpoints,
evaluation and logging are shared with the DQN trainer (:mod:`torchrl_bpr.trainers.loop`).

Noise scales are fractions of the action half-range (``max_action`` for symmetric bounds), as in
the TD3 paper and its reference code: ``exploration_sigma`` is the std of the additive
exploration noise, ``policy_noise``/``noise_clip`` those of the target-policy smoothing. (torchrl's
modules take action units; the trainer converts, so Pendulum's bound of 2 gives an exploration std
of 0.2.)

Measured with the defaults on Pendulum-v1 (one CPU thread, ~85 frames/s while learning): the
deterministic evaluation return was -1382 / -684 after 5k frames (seeds 0 / 1), and -98 / -152
after 10k frames (solved from ~7-8k frames on); an untrained actor scores about -1500.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Bounded
from torchrl.envs import EnvBase, ExplorationType
from torchrl.envs.utils import exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss
from torchrl.record.loggers import Logger

from torchrl_bpr.policies import _ACTIVATIONS, _action_function, make_policy
from torchrl_bpr.presets.family import TD3_UPDATES
from torchrl_bpr.trainers.config import OffPolicyAgent, OffPolicyConfig, TrainResult
from torchrl_bpr.trainers.devices import check_device, is_cpu, to_device
from torchrl_bpr.trainers.exploration import action_half_range, gaussian_exploration
from torchrl_bpr.trainers.loop import run_off_policy
from torchrl_bpr.trainers.warm_start import load_initial_policy


@dataclass(frozen=True)
class TD3Config(OffPolicyConfig):
    """TD3 hyperparameters; the shared ones are documented on :class:`OffPolicyConfig`.

    Attributes:
        tau: Polyak factor of the target updates (``target <- (1 - tau) target + tau online``).
        policy_noise: std of the target-policy smoothing noise (fraction of the half-range).
        noise_clip: clip of the smoothing noise (fraction of the half-range).
        exploration_sigma: std of the Gaussian exploration noise (fraction of the half-range).
        policy_update_delay: critic steps per actor (and target) step.
        loss_function: critic regression loss, ``"l2"`` (the TD3 paper) or ``"smooth_l1"``.
        fused_adam: use ``torch.optim.Adam(fused=True)`` (fewer kernel launches per step).
        update: ``"plain"`` (default): each gradient step on the parameter tensors of
            :class:`~torchrl.objectives.TD3Loss` in plain torch (both critics as one batched
            matmul per layer, in-place hidden activations, the actor loss through Q1 alone,
            Polyak by ``torch._foreach_lerp_``), with the loss module, optimisers and
            checkpoints unchanged; ``"torchrl"``: the step through ``TD3Loss``'s
            ``value_loss`` / ``actor_loss`` and :class:`~torchrl.objectives.SoftUpdate`. Same
            math and random draws (equal to rounding, not bit for bit); ``"plain"`` has fewer
            TensorDict operations and less Python per step (with it the trainer ran at about
            1.3x the frames/s of stable-baselines3's TD3 on Pendulum and Ant-v5,
            ``benchmarks/td3_throughput.py``).

    Examples:
        >>> TD3Config(total_frames=5000, seed=1).utd_ratio
        1.0
    """

    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    exploration_sigma: float = 0.1
    policy_update_delay: int = 2
    loss_function: str = "l2"
    fused_adam: bool = True
    update: str = "plain"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.update not in TD3_UPDATES:
            raise ValueError(f"TD3Config.update is one of {TD3_UPDATES}, got {self.update!r}")


def td3_policy_config(env: EnvBase, config: TD3Config) -> dict:
    """The ``make_policy`` config of a TD3 actor for ``env`` (1-D observation, bounded action)."""
    obs_spec = env.observation_spec_unbatched["observation"]
    action_spec = env.action_spec_unbatched
    if not isinstance(action_spec, Bounded):
        raise TypeError(f"TD3 needs a Bounded action spec, got {type(action_spec).__name__}")
    if obs_spec.ndim != 1 or action_spec.ndim != 1:
        raise ValueError(
            f"TD3 trainer expects 1-D observation and action, got {obs_spec.shape}, "
            f"{action_spec.shape}"
        )
    return {
        "kind": "deterministic",
        "observation_dim": int(obs_spec.shape[-1]),
        "action_dim": int(action_spec.shape[-1]),
        "low": [float(x) for x in action_spec.space.low],
        "high": [float(x) for x in action_spec.space.high],
        "num_cells": list(config.num_cells),
        "activation": config.activation,
    }


def train_td3(
    make_env: Callable[[], EnvBase],
    config: TD3Config,
    *,
    out_dir: str | Path | None = None,
    logger: Logger | str | None = None,
    progress: bool = True,
    resume: bool = True,
    init_policy: torch.nn.Module | None = None,
) -> TrainResult:
    """Train a deterministic source policy with TD3.

    Args:
        make_env: builds one torchrl env (1-D ``"observation"``, ``Bounded`` ``"action"``);
            called for each training segment and once for evaluation.
        config: hyperparameters.

    Keyword Args:
        out_dir: folder for checkpoints (``out_dir/checkpoints``) and the default CSV logs
            (``out_dir/logs``). ``None``: nothing is written.
        logger: a torchrl :class:`~torchrl.record.loggers.Logger`, a ``get_logger`` type name
            (``"csv"``, ``"tensorboard"``, ``"wandb"``), or ``None`` for CSV in ``out_dir``.
        progress: show a tqdm progress bar.
        resume: continue from the checkpoint in ``out_dir`` if there is one; ``False`` deletes
            it and starts over.
        init_policy: a policy of the same architecture whose weights the actor starts from (a
            warm start, :mod:`torchrl_bpr.trainers.warm_start`); the critics start fresh. A
            resumed run takes its checkpoint's weights instead.

    Returns:
        :class:`TrainResult`; ``result.policy`` is ``make_policy(result.policy_config)`` with
        trained weights.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> cfg = TD3Config(total_frames=400, init_random_frames=200, frames_per_batch=100,
        ...                 checkpoint_every=200, batch_size=32, num_cells=(16,),
        ...                 eval_every=400, eval_episodes=1, eval_max_steps=50)
        >>> result = train_td3(lambda: GymEnv("Pendulum-v1"), cfg, progress=False)
        >>> result.frames, result.policy_config["kind"]
        (400, 'deterministic')
    """
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    agent = make_td3_agent(make_env, config, init_policy=init_policy)
    return run_off_policy(
        make_env, config, agent, out_dir=out_dir, logger=logger, progress=progress, resume=resume
    )


def make_td3_agent(make_env: Callable[[], EnvBase], config: TD3Config,
                   *, init_policy: torch.nn.Module | None = None) -> OffPolicyAgent:
    """The networks, TD3 loss, optimisers and one-gradient-step ``update`` that
    :func:`train_td3` drives; seed torch before calling it for reproducible weights.
    ``init_policy``: the actor's starting weights (:func:`train_td3`'s warm start).

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> agent = make_td3_agent(lambda: GymEnv("Pendulum-v1"), TD3Config(num_cells=(16,)))
        >>> sorted(agent.components)[:2]
        ['exploration', 'loss_module']
    """
    device = check_device(config.device)  # before any work: a clear error for a missing GPU
    probe = make_env()
    try:
        policy_config = td3_policy_config(probe, config)
        action_spec = probe.action_spec_unbatched
    finally:
        probe.close()

    actor = make_policy(policy_config)
    load_initial_policy(actor, init_policy)  # after the seeded init: the other draws are kept
    qvalue = _critic(policy_config, config)
    # Built on the CPU, then moved before the loss is made from them: the loss shares the
    # actor's parameters, and moving the loss itself would give it new ones instead.
    to_device(device, actor, qvalue)
    if not is_cpu(device):
        action_spec = action_spec.to(device)
    half_range = action_half_range(action_spec)
    loss = TD3Loss(
        actor_network=actor,
        qvalue_network=qvalue,
        action_spec=action_spec,
        num_qvalue_nets=2,
        # TD3Loss takes noise in action units: scale the relative values by the half-range.
        policy_noise=config.policy_noise * half_range,
        noise_clip=config.noise_clip * half_range,
        loss_function=config.loss_function,
        delay_actor=True,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=config.gamma)
    target_updater = SoftUpdate(loss, tau=config.tau)
    adam = {"lr": config.lr, "fused": config.fused_adam}
    optim_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), **adam)
    optim_critic = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), **adam)
    noise = gaussian_exploration(action_spec, config.exploration_sigma)
    to_device(device, noise)
    exploration_policy = _exploration_policy(actor, noise)

    if config.update == "plain":
        update = plain_td3_update(loss, optim_actor, optim_critic, config,
                                  activation=_ACTIVATIONS[config.activation]())
    else:
        update = functools.partial(_torchrl_update, loss, optim_actor, optim_critic,
                                   target_updater, config.policy_update_delay)

    return OffPolicyAgent(
        algo="td3",
        policy=actor,
        policy_config=policy_config,
        exploration_policy=exploration_policy,
        update=update,
        exploration_step=noise.step,
        components={
            "loss_module": loss,
            "optimizer_actor": optim_actor,
            "optimizer_critic": optim_critic,
            "target_updater": target_updater,
            "exploration": noise,
        },
    )


def _critic(policy_config: dict, config: TD3Config) -> ValueOperator:
    """A Q(s, a) network of the actor's sizes and activation (from the table make_policy
    reads)."""
    obs_dim, act_dim = policy_config["observation_dim"], policy_config["action_dim"]
    return ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(config.num_cells),
            activation_class=_ACTIVATIONS[config.activation]),
        in_keys=["observation", "action"],
    )


class _NoisyActor(TensorDictModuleBase):
    """``TensorDictSequential(actor, noise)`` as one module call: the actor's own ops on the
    observation (:func:`torchrl_bpr.policies._action_function`), then ``noise``'s draw and
    projection when the exploration type is random, as ``AdditiveGaussianModule.forward``
    decides. Writes only ``"action"`` (not the actor's intermediate ``"param"``)."""

    def __init__(self, actor: TensorDictModuleBase, noise: AdditiveGaussianModule,
                 act: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], [noise.action_key]
        self.actor, self.noise = actor, noise
        self._act = act

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._act(tensordict.get("observation"))
        if exploration_type() in (ExplorationType.RANDOM, None):
            action = self.noise._add_noise(action)
        tensordict.set(self.noise.action_key, action)
        return tensordict


def _exploration_policy(actor: TensorDictModuleBase,
                        noise: AdditiveGaussianModule) -> TensorDictModuleBase:
    """The collector's policy: ``actor`` then ``noise``, in one module when the actor is a
    ``make_policy`` deterministic actor (fewer tensordict dispatches per frame)."""
    act = _action_function(actor)
    if act is None or noise.action_key != "action":
        return TensorDictSequential(actor, noise)
    return _NoisyActor(actor, noise, act)


def _torchrl_update(loss, optim_actor, optim_critic, target_updater, delay: int,
                    batch: TensorDictBase, index: int) -> dict[str, torch.Tensor]:
    """One gradient step through torchrl's ``TD3Loss`` and ``SoftUpdate``."""
    loss_q, _ = loss.value_loss(batch)
    optim_critic.zero_grad(set_to_none=True)
    loss_q.backward()
    optim_critic.step()
    out = {"loss_qvalue": loss_q.detach()}
    if index % delay == 0:
        # actor_loss reads detached critic parameters, so no critic gradient leaks in here.
        loss_pi, _ = loss.actor_loss(batch)
        optim_actor.zero_grad(set_to_none=True)
        loss_pi.backward()
        optim_actor.step()
        target_updater.step()
        out["loss_actor"] = loss_pi.detach()
    return out


# In-place versions of the activations whose backward reads only their output.
_INPLACE_ACTIVATIONS = {torch.nn.ReLU: torch.relu_, torch.nn.Tanh: torch.tanh_}


def _linear_layers(params, prefix: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(weight, bias)]`` of an MLP's linear layers, in order, from flat parameter keys
    ``<prefix><i>.weight`` / ``<prefix><i>.bias``."""
    flat = params.flatten_keys()
    index = sorted(int(k[len(prefix):].split(".")[0]) for k in flat.keys()
                   if k.startswith(prefix) and k.endswith(".weight"))
    return [(flat[f"{prefix}{i}.weight"], flat[f"{prefix}{i}.bias"]) for i in index]


def plain_td3_update(loss: TD3Loss, optim_actor: torch.optim.Optimizer,
                     optim_critic: torch.optim.Optimizer, config: TD3Config, *,
                     activation: torch.nn.Module) -> Callable[[TensorDictBase, int], dict]:
    """TD3's gradient step (:attr:`TD3Config.update` ``"plain"``) on the parameters of
    ``loss``, in plain torch.

    The math is ``TD3Loss``'s: smoothing noise drawn first (``randn_like(action)``, as
    ``value_loss`` does, so the random streams agree), ``y = r + gamma (1 - terminated)
    min_i Q'_i(s', clamp(pi'(s') + noise))``, critic loss ``mean_b sum_i (Q_i(s, a) - y)^2``,
    actor loss ``-mean_b Q_1(s, pi(s))`` with the critic detached, then
    ``target <- lerp(target, online, tau)`` every ``policy_update_delay`` steps. The two critics
    are one stacked ``[2, in, out]`` matmul per layer; the tensors are the loss module's own, so
    its optimisers, checkpoints and the actor module see every step.
    """
    critic = _linear_layers(loss.qvalue_network_params, "module.")
    target_critic = _linear_layers(loss.target_qvalue_network_params, "module.")
    actor = _linear_layers(loss.actor_network_params, "module.0.module.")
    target_actor = _linear_layers(loss.target_actor_network_params, "module.0.module.")
    flat_actor = loss.actor_network_params.flatten_keys()
    low, high = flat_actor["module.1.action_low"], flat_actor["module.1.action_high"]
    critic_1 = [(w[:1], b[:1]) for w, b in critic]  # views: Q1's slice of the stack
    online = [t for layer in (*critic, *actor) for t in layer]
    targets = [t for layer in (*target_critic, *target_actor) for t in layer]
    min_action, max_action = loss.min_action, loss.max_action
    policy_noise, noise_clip = loss.policy_noise, loss.noise_clip
    gamma, tau, delay = float(config.gamma), float(config.tau), config.policy_update_delay
    regression = _regression(loss.loss_function)

    # The hidden activations run in place on the fresh matmul outputs (whose backward does not
    # read them): one allocation less per layer, same values and gradients.
    act_ = _INPLACE_ACTIVATIONS.get(type(activation), activation)
    critic_params = [p for g in optim_critic.param_groups for p in g["params"]]
    actor_params = [p for g in optim_actor.param_groups for p in g["params"]]

    def policy(layers, obs):
        return low + (high - low) * (_mlp(layers, obs, act_).tanh() + 1) / 2

    def critics(layers, obs, act, detach: bool = False):  # [2, B, 1]
        return _stacked_critics(layers, obs, act, act_, detach)

    def update(batch: TensorDictBase, index: int) -> dict[str, torch.Tensor]:
        obs, act = batch["observation"], batch["action"]
        noise = (torch.randn_like(act) * policy_noise).clamp(-noise_clip, noise_clip)
        with torch.no_grad():
            next_obs = batch["next", "observation"]
            next_act = (policy(target_actor, next_obs) + noise).clamp(min_action, max_action)
            next_q = critics(target_critic, next_obs, next_act).amin(0)  # [B, 1]
            target = batch["next", "reward"] + gamma * (
                ~batch["next", "terminated"]).to(next_q.dtype) * next_q
        loss_q = regression(critics(critic, obs, act) - target).sum(0).mean()
        _zero_grad(critic_params)
        loss_q.backward()
        optim_critic.step()
        out = {"loss_qvalue": loss_q.detach()}
        if index % delay == 0:
            q1 = critics(critic_1, obs, policy(actor, obs), detach=True)[0]  # Q1 alone
            loss_pi = -q1.mean()
            _zero_grad(actor_params)
            loss_pi.backward()
            optim_actor.step()
            with torch.no_grad():
                torch._foreach_lerp_(targets, online, tau)
            out["loss_actor"] = loss_pi.detach()
        return out

    return update


def _regression(loss_function: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """The elementwise critic regression loss of ``TD3Loss``'s ``loss_function``, of the
    difference ``Q - y``."""
    if loss_function not in ("l2", "smooth_l1"):
        raise ValueError(f"the plain TD3 update has no loss {loss_function!r}")
    return ((lambda d: d.pow(2)) if loss_function == "l2" else
            (lambda d: torch.nn.functional.smooth_l1_loss(d, torch.zeros_like(d),
                                                          reduction="none")))


def _zero_grad(params) -> None:
    """``optimizer.zero_grad(set_to_none=True)``, without its overhead."""
    for p in params:
        p.grad = None


def _mlp(layers, x: torch.Tensor, act_) -> torch.Tensor:
    """The MLP of ``layers`` (``[(weight, bias)]``) on ``x``, ``act_`` between layers."""
    for i, (w, b) in enumerate(layers):
        x = torch.addmm(b, x, w.t())
        if i < len(layers) - 1:
            x = act_(x)
    return x


def _stacked_critics(layers, obs: torch.Tensor, act: torch.Tensor, act_,
                     detach: bool = False) -> torch.Tensor:
    """The critics stacked in ``layers`` (``[(weight [n, in, out], bias [n, out])]``) on
    ``(obs, act)``, one batched matmul per layer: ``[n, B, 1]``; ``detach``: no gradient to
    their parameters."""
    x = torch.cat([obs, act], -1)
    for i, (w, b) in enumerate(layers):
        if detach:
            w, b = w.detach(), b.detach()
        x = torch.baddbmm(b.unsqueeze(-2), x.expand(w.shape[0], *x.shape[-2:]),
                          w.transpose(-1, -2))
        if i < len(layers) - 1:
            x = act_(x)
    return x
