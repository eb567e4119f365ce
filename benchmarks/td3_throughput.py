"""Frames per second of the project's TD3 source trainer against the loops a user would otherwise
write or pick, with the same settings, in one run, and the evaluation return each reaches.

    python benchmarks/td3_throughput.py --out benchmarks/results/td3_throughput.json

Methods, on Pendulum-v1 and Ant-v5 (gymnasium, through torchrl's ``GymEnv`` for the torchrl ones):

- ``ours``: :func:`torchrl_bpr.trainers.train_td3` with ``TD3Config(update="torchrl")``, each
  gradient step through ``TD3Loss`` and ``SoftUpdate`` (no ``out_dir``: nothing written; its
  own evaluation reduced to one episode at the end, so that it costs about what the other
  loops' do);
- ``ours_plain``: the same trainer with ``TD3Config(update="plain")``, its default: each
  gradient step in plain torch on the loss module's parameters (same math and random draws);
- ``torchrl_plain``: the loop of torchrl's ``sota-implementations/td3`` example, written here from
  torchrl primitives: ``StepCounter``/``InitTracker``/``DoubleToFloat``/``RewardSum`` transforms,
  ``Collector``, ``TensorDictReplayBuffer`` over ``LazyTensorStorage`` (``prefetch=3`` as the
  example), ``TD3Loss``, ``SoftUpdate``, ``AdditiveGaussianModule``, one ``replay_buffer.sample()``
  and one update per frame after each collector batch, actor and targets every second update;
- ``sb3``: stable-baselines3's ``TD3`` (``train_freq=1, gradient_steps=1``) when it is
  importable, else a row with ``skipped``.

Shared settings: batch 256, 256x256 ReLU actor and critics (two critics), Adam lr 3e-4, gamma
0.99, Polyak tau 0.005, policy delay 2, one update per frame, 1000 random frames first, target
smoothing noise 0.2 clipped at 0.5 and Gaussian exploration std 0.1, all as fractions of the
action half-range (the project's convention and the action-normalised one of
stable-baselines3; on Ant, whose bounds are +-1, these are the torchrl example's values). The
replay buffer holds every frame of the run (it never fills, as with the usual 1M).

Each row has the frames, the wall time of the whole training call (construction included) and
``fps``, ``ours_speedup`` = ours fps / this row's fps (target >= 1.0 against both peers), and the
mean return of ``eval_episodes`` deterministic evaluation episodes of the final policy, run by
one evaluation function for all methods (gymnasium env, fixed seeds), so that speed is never
bought with learning. For ``ours``, ``ours_plain`` and ``sb3`` it also has the learning curve
of the training episodes (exploration noise on): ``training_returns``, each ``(frame, return)``
(ours: the trainer's logged ``train/episode_return``, the mean of the episodes that ended in a
collector batch; stable-baselines3: its ``Monitor``'s episodes), and ``learning_curve``, their
mean in each fifth of the run. Recording them costs nothing the trainers do not already do.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torchrl
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    ExplorationType,
    GymEnv,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss
from torchrl.record.loggers import Logger

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.trainers import TD3Config, train_td3

ENV_IDS = ("Pendulum-v1", "Ant-v5")
HYPER = dict(lr=3e-4, gamma=0.99, tau=0.005, policy_delay=2, policy_noise=0.2, noise_clip=0.5,
             exploration_sigma=0.1)
FULL = dict(frames=20_000, init_random_frames=1000, frames_per_batch=200, batch_size=256,
            num_cells=(256, 256), eval_episodes=10, eval_max_steps=1000)
QUICK = dict(frames=300, init_random_frames=100, frames_per_batch=100, batch_size=32,
             num_cells=(16,), eval_episodes=1, eval_max_steps=50)
METHODS = ("ours", "ours_plain", "torchrl_plain", "sb3")
#: The learning curves' spans: the mean training-episode return in each fifth of a run.
CURVE_BINS = 5


def _torchrl_env(env_id: str):
    env = GymEnv(env_id)
    if any(s.dtype == torch.float64 for s in env.observation_spec.values(True, True)):
        env = TransformedEnv(env, DoubleToFloat())  # Ant's observations are float64
    return env


def _half_range(action_spec) -> float:
    half = (action_spec.space.high - action_spec.space.low) / 2
    return float(half.flatten()[0])


# -- the common evaluation -------------------------------------------------------------------
def evaluate(env_id: str, act, episodes: int, max_steps: int, seed: int = 12345) -> list[float]:
    """Undiscounted returns of ``episodes`` episodes of ``act(obs) -> action`` (numpy)."""
    env = gym.make(env_id)
    returns = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            total = 0.0
            for _ in range(max_steps):
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                total += float(reward)
                if terminated or truncated:
                    break
            returns.append(total)
    finally:
        env.close()
    return returns


def torch_actor(actor):
    def act(obs):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = TensorDict(observation=torch.as_tensor(obs, dtype=torch.float32))
            return actor(td)["action"].numpy()
    return act


# -- ours ------------------------------------------------------------------------------------
class EpisodeReturnLog(Logger):
    """A torchrl logger that keeps the trainer's ``train/episode_return`` scalars in memory:
    ``(frame, mean return of the training episodes that ended in that collector batch)``."""

    def __init__(self):
        super().__init__(exp_name="td3_throughput", log_dir="")
        self.points: list[tuple[int, float]] = []

    def _create_experiment(self):
        return None

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if name == "train/episode_return":
            self.points.append((int(step), float(value)))

    def log_video(self, *args, **kwargs) -> None:
        pass

    def log_hparams(self, *args, **kwargs) -> None:
        pass

    def log_histogram(self, *args, **kwargs) -> None:
        pass

    def __repr__(self) -> str:
        return "EpisodeReturnLog()"


def train_ours(env_id: str, cfg: dict, seed: int, update: str = "torchrl"):
    frames = cfg["frames"]
    config = TD3Config(
        total_frames=frames, init_random_frames=cfg["init_random_frames"],
        frames_per_batch=cfg["frames_per_batch"], batch_size=cfg["batch_size"],
        buffer_size=frames, num_cells=tuple(cfg["num_cells"]), lr=HYPER["lr"],
        gamma=HYPER["gamma"], tau=HYPER["tau"], policy_update_delay=HYPER["policy_delay"],
        policy_noise=HYPER["policy_noise"], noise_clip=HYPER["noise_clip"],
        exploration_sigma=HYPER["exploration_sigma"], eval_every=frames, eval_episodes=1,
        eval_max_steps=cfg["eval_max_steps"], checkpoint_every=min(10_000, frames), seed=seed,
        update=update,
    )
    log = EpisodeReturnLog()
    result = train_td3(lambda: _torchrl_env(env_id), config, progress=False, logger=log)
    info = {"trainer_wall_seconds": result.wall_seconds, "trainer_eval_return": result.eval_return,
            "training_returns": log.points}
    return torch_actor(result.policy), info


# -- the plain torchrl loop (sota-implementations/td3) ---------------------------------------
def train_torchrl_plain(env_id: str, cfg: dict, seed: int):
    torch.manual_seed(seed)
    np.random.seed(seed)
    train_env = TransformedEnv(GymEnv(env_id), Compose(StepCounter(), InitTracker(),
                                                       DoubleToFloat(), RewardSum()))
    train_env.set_seed(seed)
    action_spec = train_env.action_spec_unbatched
    half = _half_range(action_spec)
    cells = list(cfg["num_cells"])
    actor = TensorDictSequential(
        TensorDictModule(MLP(num_cells=cells, out_features=action_spec.shape[-1],
                             activation_class=nn.ReLU), in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=action_spec),
    )
    qvalue = ValueOperator(MLP(num_cells=cells, out_features=1, activation_class=nn.ReLU),
                           in_keys=["action", "observation"])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # lazy layers
        td = train_env.fake_tensordict()
        actor(td)
        qvalue(td)
    exploration_policy = TensorDictSequential(actor, AdditiveGaussianModule(
        spec=action_spec, sigma_init=1.0, sigma_end=1.0, mean=0.0,
        std=HYPER["exploration_sigma"] * half))
    loss_module = TD3Loss(
        actor_network=actor, qvalue_network=qvalue, num_qvalue_nets=2, loss_function="l2",
        delay_actor=True, delay_qvalue=True, action_spec=action_spec,
        policy_noise=HYPER["policy_noise"] * half, noise_clip=HYPER["noise_clip"] * half)
    loss_module.make_value_estimator(gamma=HYPER["gamma"])
    target_net_updater = SoftUpdate(loss_module, eps=1 - HYPER["tau"])
    optimizer_actor = torch.optim.Adam(
        list(loss_module.actor_network_params.flatten_keys().values()), lr=HYPER["lr"])
    optimizer_critic = torch.optim.Adam(
        list(loss_module.qvalue_network_params.flatten_keys().values()), lr=HYPER["lr"])
    collector = Collector(
        train_env, exploration_policy, init_random_frames=cfg["init_random_frames"],
        frames_per_batch=cfg["frames_per_batch"], total_frames=cfg["frames"],
        auto_register_policy_transforms=False)
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg["frames"]), batch_size=cfg["batch_size"], prefetch=3,
        pin_memory=False)

    def update(sampled_tensordict, update_actor):
        q_loss, *_ = loss_module.value_loss(sampled_tensordict)
        q_loss.backward()
        optimizer_critic.step()
        optimizer_critic.zero_grad(set_to_none=True)
        if update_actor:
            actor_loss, *_ = loss_module.actor_loss(sampled_tensordict)
            actor_loss.backward()
            optimizer_actor.step()
            optimizer_actor.zero_grad(set_to_none=True)
            target_net_updater.step()
        return q_loss.detach()

    collected, update_counter = 0, 0
    num_updates = cfg["frames_per_batch"]  # utd_ratio 1
    try:
        for tensordict in collector:
            collector.update_policy_weights_()
            collected += tensordict.numel()
            replay_buffer.extend(tensordict.reshape(-1))
            if collected >= cfg["init_random_frames"]:
                for _ in range(num_updates):
                    update_counter += 1
                    update(replay_buffer.sample(), update_counter % HYPER["policy_delay"] == 0)
    finally:
        collector.shutdown()
    # The example's periodic evaluation: one deterministic rollout (here once, at the end).
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = train_env.rollout(cfg["eval_max_steps"], exploration_policy)
    train_env.close()
    info = {"loop_eval_return": float(rollout["next", "reward"].sum()), "updates": update_counter}
    return torch_actor(actor), info


# -- stable-baselines3 -----------------------------------------------------------------------
def sb3_available() -> bool:
    return importlib.util.find_spec("stable_baselines3") is not None


def make_sb3_td3(env, cfg: dict, seed: int, **overrides):
    """stable-baselines3's ``TD3`` with the shared settings (``overrides``: e.g. buffer size)."""
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    act_dim = env.action_space.shape[-1]
    kwargs = dict(
        learning_rate=HYPER["lr"], buffer_size=cfg["frames"],
        learning_starts=cfg["init_random_frames"], batch_size=cfg["batch_size"],
        tau=HYPER["tau"], gamma=HYPER["gamma"], train_freq=1, gradient_steps=1,
        # stable-baselines3 adds the noise in its [-1, 1]-normalised action space: fractions of
        # the half-range, as above.
        action_noise=NormalActionNoise(np.zeros(act_dim),
                                       HYPER["exploration_sigma"] * np.ones(act_dim)),
        policy_delay=HYPER["policy_delay"], target_policy_noise=HYPER["policy_noise"],
        target_noise_clip=HYPER["noise_clip"],
        policy_kwargs=dict(net_arch=list(cfg["num_cells"]), activation_fn=nn.ReLU),
        seed=seed, device="cpu", verbose=0,
    )
    return TD3("MlpPolicy", env, **{**kwargs, **overrides})


def train_sb3(env_id: str, cfg: dict, seed: int):
    import stable_baselines3

    env = gym.make(env_id)
    model = make_sb3_td3(env, cfg, seed)
    model.learn(total_timesteps=cfg["frames"])
    monitor = model.get_env().envs[0]  # stable-baselines3 wraps the env in a Monitor
    ends = np.cumsum(monitor.get_episode_lengths()).tolist()
    training_returns = [(int(f), float(r)) for f, r in zip(ends, monitor.get_episode_rewards())]
    env.close()

    def act(obs):
        return model.predict(obs, deterministic=True)[0]
    return act, {"sb3": stable_baselines3.__version__,
                 "updates": int(getattr(model, "_n_updates", -1)),
                 "training_returns": training_returns}


TRAIN = {"ours": train_ours, "ours_plain": functools.partial(train_ours, update="plain"),
         "torchrl_plain": train_torchrl_plain, "sb3": train_sb3}


def bench(env_id: str, cfg: dict, seed: int, methods, out: list) -> None:
    rows = {}
    for method in methods:
        row = dict(env=env_id, method=method, seed=seed, frames=cfg["frames"],
                   batch_size=cfg["batch_size"], num_cells=list(cfg["num_cells"]))
        if method == "sb3" and not sb3_available():
            row["skipped"] = "skipped: not installed"
            rows[method] = row
            continue
        t0 = time.perf_counter()
        act, info = TRAIN[method](env_id, cfg, seed)
        wall = time.perf_counter() - t0
        returns = evaluate(env_id, act, cfg["eval_episodes"], cfg["eval_max_steps"])
        row.update(wall_seconds=wall, fps=cfg["frames"] / wall,
                   eval_return=statistics.fmean(returns), eval_returns=returns, **info)
        if "training_returns" in row:
            row["learning_curve"] = learning_curve(row["training_returns"], cfg["frames"])
        rows[method] = row
    ours_fps = rows["ours"]["fps"] if "fps" in rows.get("ours", {}) else None
    plain_fps = rows["ours_plain"]["fps"] if "fps" in rows.get("ours_plain", {}) else None
    for method in methods:
        row = rows[method]
        if ours_fps is not None and "fps" in row:
            row["ours_speedup"] = ours_fps / row["fps"]
        if plain_fps is not None and "fps" in row:
            row["ours_plain_speedup"] = plain_fps / row["fps"]
        out.append(row)
        print(_fmt(row), flush=True)


def learning_curve(points: list[tuple[int, float]], frames: int, bins: int = CURVE_BINS
                   ) -> list[float | None]:
    """The mean of the training returns ``(frame, return)`` in each of ``bins`` equal spans of
    the run (``None`` where no episode ended)."""
    width = frames / bins
    sums, counts = [0.0] * bins, [0] * bins
    for frame, value in points:
        b = min(bins - 1, max(0, int((frame - 1) // width)))
        sums[b] += value
        counts[b] += 1
    return [s / c if c else None for s, c in zip(sums, counts)]


def _fmt(r):
    if "skipped" in r:
        return f"{r['env']:>12} {r['method']:>14}  {r['skipped']}"
    speed = f"  ours x{r['ours_speedup']:.2f}" if "ours_speedup" in r else ""
    speed += f"  ours_plain x{r['ours_plain_speedup']:.2f}" if "ours_plain_speedup" in r else ""
    return (f"{r['env']:>12} {r['method']:>14} seed {r['seed']}  {r['fps']:7.1f} frames/s "
            f"({r['wall_seconds']:.1f}s){speed}  eval return {r['eval_return']:.1f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--envs", nargs="+", choices=ENV_IDS, default=list(ENV_IDS))
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--frames", type=int, default=None, help="frames per training run")
    p.add_argument("--init-random-frames", type=int, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(QUICK if args.quick else FULL)
    if args.frames is not None:
        cfg["frames"] = args.frames
    if args.init_random_frames is not None:
        cfg["init_random_frames"] = args.init_random_frames
    rows: list[dict] = []
    t0 = time.perf_counter()
    for env_id in args.envs:
        for seed in args.seeds:
            # Rotate the order of the methods between seeds (load drift on a shared machine).
            k = seed % len(args.methods)
            bench(env_id, cfg, seed, args.methods[k:] + args.methods[:k], rows)
    result = benchmark_record(
        "td3_throughput", argv, started=t0, quick=args.quick, threads=args.threads,
        config={**{k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}, **HYPER},
        torchrl=torchrl.__version__, sb3_installed=sb3_available(), rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
