"""The off-policy loop shared by the TD3 and DQN source-policy trainers.

Why a plain loop and not :class:`torchrl.trainers.Trainer` / ``TD3Trainer``: the loop below is
the one of ``pytorch/rl:sota-implementations/td3/td3.py`` (collector batch -> replay buffer ->
``utd_ratio * frames`` gradient steps -> periodic deterministic evaluation). ``TD3Trainer`` works
here (once its ``exploration_module`` argument is given, so its weight-sync hook matches the
collector's policy) and is not faster: on Pendulum-v1 with 256x256 networks, 1 thread, 3000 frames
and 2200 updates each, it took 23.6 s against 23.9 s for this loop (25.8 s against 27.6 s with the
runs in the other order): the same ~11 ms per update, which is the networks' own compute. It is
not used because it is marked experimental (it warns so) and because exact resume needs the
training environment reset and reseeded at each checkpoint (below), which its collector-driven
loop does not offer. Everything inside the loop is torchrl:
:class:`~torchrl.collectors.Collector`, :class:`~torchrl.data.TensorDictReplayBuffer` over
:class:`~torchrl.data.LazyTensorStorage`, :class:`~torchrl.collectors.Evaluator`,
:mod:`torchrl.checkpoint` and :mod:`torchrl.record.loggers`.

A run is a sequence of *segments* of ``config.checkpoint_every`` frames, each from a freshly
seeded training environment, with a checkpoint at every segment end
(:mod:`torchrl_bpr.trainers.checkpoints` says why and what it holds). A collector batch goes
through three steps: collect (into the replay buffer), learn (its gradient steps, then the
exploration's annealing) and, when one is due, evaluate.

On a ``config.device`` other than the CPU, the replay buffer, the collected batches, the
gradient steps and the policy of the evaluations are there, while the environments stay on the
CPU (:mod:`torchrl_bpr.trainers.devices`); the returned policy is a CPU copy.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, Evaluator
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType
from torchrl.envs.transforms import RewardSum
from torchrl.record.loggers import CSVLogger, Logger, generate_exp_name, get_logger

from torchrl_bpr.trainers.checkpoints import open_checkpoints
from torchrl_bpr.trainers.config import OffPolicyAgent, OffPolicyConfig, TrainResult, derive_seed
from torchrl_bpr.trainers.devices import cpu_policy, is_cpu, placed_env

_has_tqdm = importlib.util.find_spec("tqdm") is not None
if _has_tqdm:
    from tqdm.auto import tqdm

log = logging.getLogger(__name__)

#: Keys a source-policy transition carries; the replay buffer stores only these (the losses need
#: ("next", "terminated") to tell termination from time-limit truncation).
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
_EPISODE_REWARD = "episode_reward"


def run_off_policy(
    make_env: Callable[[], EnvBase],
    config: OffPolicyConfig,
    agent: OffPolicyAgent,
    *,
    out_dir: str | Path | None = None,
    logger: Logger | str | None = None,
    progress: bool = True,
    resume: bool = True,
) -> TrainResult:
    """Train ``agent`` off-policy on ``make_env``: the loop behind ``train_td3`` and ``train_dqn``.

    See the module docstring for the segments and :mod:`torchrl_bpr.trainers.checkpoints` for
    the checkpoints. ``torch.manual_seed(config.seed)`` must have been called by the algorithm
    *before* building its networks.

    Returns:
        A :class:`TrainResult` with the trained ``agent.policy`` (in eval mode; on a device
        other than the CPU, a CPU copy of it).
    """
    out_dir = None if out_dir is None else Path(out_dir)
    replay_buffer = build_replay_buffer(config)
    run_state: dict[str, Any] = {"frames": 0, "updates": 0, "history": [], "wall_seconds": 0.0}
    checkpoints = open_checkpoints(out_dir, config, agent, replay_buffer, run_state,
                                   resume=resume)
    run = _start_run(make_env, config, agent, replay_buffer, run_state, out_dir=out_dir,
                     logger=logger, progress=progress)
    try:
        while run_state["frames"] < config.total_frames:
            _train_segment(make_env, run)
            run_state["wall_seconds"] = run.wall()
            checkpoints.save(run_state["frames"])
        if not run_state["history"] or run_state["history"][-1]["frame"] != run_state["frames"]:
            # Defensive: the loop above always ends on an evaluation of the final frame.
            _evaluate(run)
    finally:
        run.close()

    return TrainResult(
        policy=cpu_policy(agent.policy, agent.policy_config),
        policy_config=dict(agent.policy_config),
        eval_return=run_state["history"][-1]["eval_return"],
        history=[dict(h) for h in run_state["history"]],
        frames=run_state["frames"],
        wall_seconds=run_state["wall_seconds"],
        checkpoint=checkpoints.last_path,
    )


@dataclass
class _Run:
    """What the steps of one call of :func:`run_off_policy` share.

    ``state`` is the run state a checkpoint holds (frame and update counters, evaluation
    history, wall time); it is changed in place, never replaced, since the checkpoint holds
    this very dict.
    """

    config: OffPolicyConfig
    agent: OffPolicyAgent
    replay_buffer: TensorDictReplayBuffer
    state: dict[str, Any]
    eval_env: EnvBase
    evaluator: Evaluator
    eval_seed: int
    logger: Logger | None
    pbar: Any
    wall_at_start: float
    t_start: float

    def wall(self) -> float:
        """Training wall time so far, the resumed parts' included."""
        return self.wall_at_start + time.perf_counter() - self.t_start

    def log_scalars(self, values: Mapping[str, float], step: int) -> None:
        if self.logger is not None:
            for name, value in values.items():
                self.logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        if self.pbar is not None:
            self.pbar.close()
        self.evaluator.shutdown()
        if not self.eval_env.is_closed:
            self.eval_env.close()


def _start_run(
    make_env: Callable[[], EnvBase],
    config: OffPolicyConfig,
    agent: OffPolicyAgent,
    replay_buffer: TensorDictReplayBuffer,
    run_state: dict[str, Any],
    *,
    out_dir: Path | None,
    logger: Logger | str | None,
    progress: bool,
) -> _Run:
    """The evaluator, logger and progress bar of a run whose ``run_state`` is restored."""
    eval_env = placed_env(make_env(), torch.device(config.device))
    evaluator = make_evaluator(eval_env, agent.policy, config)
    eval_seed = derive_seed(config.seed, "eval")
    exp_logger = make_logger(logger, out_dir, agent.algo)
    if exp_logger is not None and run_state["frames"] == 0:
        exp_logger.log_hparams({"algo": agent.algo, **config.to_dict()})
    pbar = None
    if progress and _has_tqdm:
        pbar = tqdm(total=config.total_frames, initial=run_state["frames"], desc=agent.algo)
    elif progress:
        log.info("tqdm is not installed: no progress bar")
    return _Run(config, agent, replay_buffer, run_state, eval_env, evaluator, eval_seed,
                exp_logger, pbar, wall_at_start=run_state["wall_seconds"],
                t_start=time.perf_counter())


def _train_segment(make_env: Callable[[], EnvBase], run: _Run) -> None:
    """Train from the current frame to the end of its segment, on a fresh collector whose
    environment is seeded from the segment's start frame."""
    config = run.config
    start = run.state["frames"]
    every = config.checkpoint_every
    seg_end = min(config.total_frames, (start // every + 1) * every)
    collector = _collector(
        make_env,
        run.agent.exploration_policy,
        seed=derive_seed(config.seed, "train", start),
        frames_per_batch=config.frames_per_batch,
        total_frames=seg_end - start,
        init_random_frames=max(0, config.init_random_frames - start),
        device=torch.device(config.device),
    )
    episode_returns = _EpisodeReturns()  # a segment starts with a reset
    t_prev = time.perf_counter()
    try:
        for batch in collector:
            t_prev = _train_on_batch(run, batch, episode_returns, t_prev)
    finally:
        collector.shutdown()


def _train_on_batch(run: _Run, batch: TensorDictBase, episode_returns: _EpisodeReturns,
                    t_prev: float) -> float:
    """One collector batch: collect, learn, log, and evaluate when due; returns when it ended
    (the start of the next batch's frames-per-second)."""
    n = _collect(run, batch)
    frames = run.state["frames"]
    losses = _learn(run.agent, run.config, run.replay_buffer, run.state, n)
    run.agent.exploration_step(n)
    scalars = {f"train/{k}": v for k, v in losses.items()}
    episode_return = _train_episode_return(batch, episode_returns)
    if episode_return is not None:
        scalars["train/episode_return"] = episode_return
    now = time.perf_counter()
    scalars["train/fps"] = n / max(now - t_prev, 1e-9)  # collection + updates
    run.log_scalars(scalars, frames)
    due = frames // run.config.eval_every > (frames - n) // run.config.eval_every
    if due or frames >= run.config.total_frames:
        ret = _evaluate(run)
        run.log_scalars({"eval/return": ret}, frames)
        if run.pbar is not None:
            run.pbar.set_postfix(eval_return=f"{ret:.1f}")
    if run.pbar is not None:
        run.pbar.update(n)
    return now


def _collect(run: _Run, batch: TensorDictBase) -> int:
    """Store ``batch``'s transitions in the replay buffer and count its frames; returns them."""
    n = batch.numel()
    run.replay_buffer.extend(batch.reshape(-1).select(*TRANSITION_KEYS))
    run.state["frames"] = run.state["frames"] + n
    return n


def _train_episode_return(batch: TensorDictBase,
                          episode_returns: _EpisodeReturns) -> float | None:
    """The mean return of the training episodes that end in ``batch``, ``None`` if none does:
    from the env's ``RewardSum`` when it has one, else summed by ``episode_returns``."""
    done = batch["next", "done"].squeeze(-1)
    if _EPISODE_REWARD in batch["next"].keys():
        if done.any():
            return float(batch["next", _EPISODE_REWARD][done].mean())
        return None
    ended = episode_returns(batch["next", "reward"], done)
    return None if ended is None else float(ended.mean())


def _learn(
    agent: OffPolicyAgent,
    config: OffPolicyConfig,
    replay_buffer: TensorDictReplayBuffer,
    run_state: dict[str, Any],
    new_frames: int,
) -> dict[str, float]:
    """The gradient steps owed for ``new_frames`` new frames; mean losses of the batch."""
    if run_state["frames"] < config.init_random_frames:
        return {}
    num_updates = round(new_frames * config.utd_ratio)
    if num_updates == 0:
        return {}
    # One sample call for all the steps of a batch: the buffer does not change between them, so
    # this is the same i.i.d. uniform sampling as one call per step, with far less overhead.
    samples = replay_buffer.sample(num_updates * config.batch_size).reshape(
        num_updates, config.batch_size
    )
    totals: dict[str, list[torch.Tensor]] = {}
    for step_batch in samples.unbind(0):  # views, and cheaper than indexing step by step
        out = agent.update(step_batch, run_state["updates"])
        run_state["updates"] += 1
        for k, v in out.items():
            totals.setdefault(k, []).append(v)
    return {k: float(torch.stack(v).mean()) for k, v in totals.items()}


def _evaluate(run: _Run) -> float:
    """Evaluate the policy now and append it to the run's history; returns the mean return."""
    ret = evaluate(run.evaluator, run.eval_seed)
    wall = run.wall()
    run.state["history"].append({"frame": run.state["frames"], "eval_return": ret, "wall": wall})
    log.info("frame %d: eval return %.2f (%.0fs)", run.state["frames"], ret, wall)
    return ret


def evaluate(evaluator: Evaluator, seed: int) -> float:
    """Mean deterministic return of ``evaluator``'s episodes, seeded so repeats are identical.

    The :class:`~torchrl.collectors.Evaluator` runs under ``ExplorationType.DETERMINISTIC``, so
    exploration modules are inert; the torch RNG is forked so evaluating does not change training.
    """
    with torch.random.fork_rng(devices=[]):
        episodes = evaluator.evaluate_episodes(seed=seed)
    return float(episodes["episode_reward"].float().mean())


def make_evaluator(env: EnvBase, policy: TensorDictModule, config: OffPolicyConfig) -> Evaluator:
    """Deterministic-policy :class:`~torchrl.collectors.Evaluator` on ``env`` (thread backend)."""
    return Evaluator(
        env,
        policy,
        num_trajectories=config.eval_episodes,
        max_steps=config.eval_max_steps,
        exploration_type=ExplorationType.DETERMINISTIC,
    )


def make_logger(logger: Logger | str | None, out_dir: Path | None, algo: str) -> Logger | None:
    """Resolve the ``logger`` argument of the trainers.

    ``None``: a :class:`~torchrl.record.loggers.CSVLogger` writing ``out_dir/logs/scalars/*.csv``
    when ``out_dir`` is given (CSV files are appended to on resume), else no logger. A string:
    :func:`~torchrl.record.loggers.get_logger` of that type (``"csv"``, ``"tensorboard"``,
    ``"wandb"``, ...; ``""`` means none), under a new :func:`generate_exp_name` experiment each
    call (a resumed run therefore logs to a new experiment; pass a logger to continue one). A
    :class:`~torchrl.record.loggers.Logger`: used as is.
    """
    if isinstance(logger, Logger):
        return logger
    if logger is None:
        if out_dir is None:
            return None
        # video_format="pt" keeps the CSV logger free of video dependencies (get_logger's csv
        # default is mp4, which needs torchcodec).
        return CSVLogger(exp_name="logs", log_dir=str(out_dir), video_format="pt")
    if logger == "":
        return None
    return get_logger(
        logger,
        logger_name=str(out_dir if out_dir is not None else "runs"),
        experiment_name=generate_exp_name(algo.upper(), "bpr"),
    )


def build_replay_buffer(config: OffPolicyConfig) -> TensorDictReplayBuffer:
    """Uniform replay over a :class:`~torchrl.data.LazyTensorStorage` of ``config.buffer_size``
    on ``config.device``.

    No batch size is bound: :func:`run_off_policy` samples all the steps of a batch at once.
    """
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size, device=config.device))


def _make_train_env(make_env: Callable[[], EnvBase], seed: int, device: torch.device) -> EnvBase:
    env = placed_env(make_env(), device)
    if _EPISODE_REWARD not in env.observation_spec.keys() and not _sums_own_returns(env):
        # RewardSum only feeds the training-return log; it is not stored in the replay buffer.
        env = env.append_transform(RewardSum())  # a TransformedEnv gets it appended: no nesting
    env.set_seed(seed)
    return env


def _sums_own_returns(env: EnvBase) -> bool:
    """Whether the loop sums the training-episode returns itself (:class:`_EpisodeReturns`)
    instead of a :class:`~torchrl.envs.transforms.RewardSum` on the env: a single unbatched env
    with one scalar reward, the case where the transform is only per-step overhead."""
    return (env.batch_size == torch.Size([]) and list(env.reward_keys) == ["reward"]
            and env.reward_spec.shape == torch.Size([1]) and "done" in env.done_keys)


class _EpisodeReturns:
    """The training-episode returns that :class:`~torchrl.envs.transforms.RewardSum` reports at
    each ``done`` step of an unbatched env, from the rewards of consecutive collector batches:
    the same sequential sum in the reward's dtype, restarted after each ``done``."""

    def __init__(self) -> None:
        self._carry: np.ndarray | None = None  # the open episode's partial sum

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor | None:
        """The returns of the episodes that end in this batch, or ``None`` if none does."""
        r = reward.reshape(-1).cpu().numpy()
        zero = r.dtype.type(0)
        carry = zero if self._carry is None else self._carry
        returns, start = [], 0
        for end in np.flatnonzero(done.reshape(-1).cpu().numpy()):
            returns.append(_sequential_sum(carry, r[start:end + 1]))
            carry, start = zero, end + 1
        self._carry = _sequential_sum(carry, r[start:])
        return torch.from_numpy(np.asarray(returns, dtype=r.dtype)) if returns else None


def _sequential_sum(carry: np.generic, r: np.ndarray) -> np.generic:
    """``carry + r[0] + r[1] + ...`` added one by one in ``r``'s dtype, as ``RewardSum`` adds."""
    return np.add.accumulate(np.concatenate(([carry], r)))[-1]


def _collector(
    make_env: Callable[[], EnvBase],
    policy: TensorDictModule,
    *,
    seed: int,
    frames_per_batch: int,
    total_frames: int,
    init_random_frames: int = 0,
    device: torch.device | str = "cpu",
) -> Collector:
    """The collector of a training segment: the env where it is (the CPU), the policy and the
    collected batches on ``device`` (torchrl moves the data between them)."""
    device = torch.device(device)
    env = _make_train_env(make_env, seed, device)
    placement = {} if is_cpu(device) else {
        "env_device": env.device, "policy_device": device, "storing_device": device}
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
        # No ("collector", "traj_ids"): the buffer keeps only TRANSITION_KEYS, and the per-step
        # bookkeeping was about a fifth of a Pendulum frame's collection time.
        track_traj_ids=False,
        **placement,
    )
