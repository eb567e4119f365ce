"""Train a policy until it solves its task: the loop shared by the source recipe
(``recipes/train_sources.py``) and the continual agent's learning phase."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, ExplorationType, GymLikeEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.utils import set_exploration_type
from torchrl.record.loggers import Logger

from torchrl_bpr._io import atomic_torch_save, load_torch, verify_checksums, write_checksums
from torchrl_bpr.policies import make_policy
from torchrl_bpr.trainers.checkpoints import checkpoint_frames
from torchrl_bpr.trainers.config import OffPolicyConfig, TrainResult
from torchrl_bpr.trainers.dqn import DQNConfig, train_dqn
from torchrl_bpr.trainers.loop import make_logger
from torchrl_bpr.trainers.td3 import train_td3


def evaluate_policy(
    make_env: Callable[[], EnvBase],
    policy,
    episodes: int,
    *,
    seed: int = 0,
    success_key: str | None = None,
) -> dict:
    """Deterministic episodes of ``policy`` in ``make_env()``'s task (episode e seeded
    ``seed + e``): ``mean_return``, ``returns``, ``terminated_rate`` (episodes the task ended:
    goal reached, or a fall), ``mean_length``; with ``success_key``, the gymnasium ``info``
    entry that says the goal was reached (``TaskFamily.success_key``), also ``success_rate``
    (episodes whose last step has it set), read by torchrl's ``default_info_dict_reader``."""
    returns, ended, succeeded, lengths = [], [], [], []
    env = make_env()
    if success_key is not None:
        _read_info_flag(env, success_key)
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for e in range(episodes):
                env.set_seed(seed + e)
                traj = env.rollout(100_000, policy)
                returns.append(float(traj["next", "reward"].sum()))
                ended.append(bool(traj["next", "terminated"][-1]))
                lengths.append(int(traj.shape[0]))
                if success_key is not None:
                    succeeded.append(bool(traj["next", success_key][-1]))
    finally:
        if not env.is_closed:
            env.close()
    out = {"mean_return": sum(returns) / episodes, "returns": returns,
           "terminated_rate": sum(ended) / episodes, "mean_length": sum(lengths) / episodes}
    if success_key is not None:
        out["success_rate"] = sum(succeeded) / episodes
    return out


def _read_info_flag(env: EnvBase, key: str) -> None:
    base = getattr(env, "base_env", env)
    if not isinstance(base, GymLikeEnv):
        raise TypeError(f"success_key={key!r} needs a gym-like env to read info from, got {type(base)}")
    # The spec makes reset (whose info lacks the flag) fill False instead of failing.
    spec = Composite({key: Unbounded((*base.batch_size,), dtype=torch.bool)}, shape=base.batch_size)
    base.set_info_dict_reader(default_info_dict_reader([key], spec=spec))


def train_until_solved(
    make_env: Callable[[], EnvBase],
    config: OffPolicyConfig,
    *,
    solved: Callable[[dict], bool] | None = None,
    max_frames: int | None = None,
    extend_frames: int | None = None,
    eval_episodes: int = 5,
    eval_seed: int = 0,
    out_dir: str | Path | None = None,
    progress: bool = False,
    success_key: str | None = None,
    keep_best: bool = False,
    confirm_seed: int | None = None,
    logger: Logger | str | None = None,
    init_policy: torch.nn.Module | None = None,
) -> tuple[TrainResult, dict]:
    """Train (TD3, or DQN for a :class:`DQNConfig`) for ``config.total_frames``; while the
    deterministic evaluation does not satisfy ``solved``, train on from the checkpoint in
    ``out_dir`` in steps of ``extend_frames`` (default half the budget) up to ``max_frames``.

    TD3 and DQN runs of a fixed length solve the same task at different frame counts per
    seed; this gives each the budget it needs, within a cap. Returns ``(result, evaluation)``
    with ``evaluation["solved"]`` (``None`` without a ``solved`` criterion),
    ``evaluation["frames"]`` (the returned policy's) and ``evaluation["trained_frames"]`` (the
    whole run's); ``success_key`` is passed to :func:`evaluate_policy`. Every evaluation is
    appended to ``out_dir/evaluations.jsonl``; a rerun goes on from the newest checkpoint's.

    ``keep_best``: when no evaluation solves, return the policy of the best one (highest mean
    return) instead of the last. A TD3 run whose return swings between evaluations (LunarLander)
    would otherwise hand back whatever its last step left; the trainer keeps only its newest
    checkpoint, so the best policy is saved as ``out_dir/best_policy.pt`` (written atomically,
    read back with ``weights_only=True``), and a resumed run compares against it.

    ``confirm_seed``: an evaluation that solves is confirmed on ``eval_episodes`` more episodes
    seeded from ``confirm_seed`` (recorded as ``evaluation["confirmation"]``), and the task
    counts as solved only when both do: no policy is stopped on lucky episode seeds.

    ``logger``: the trainer's (``make_logger``: ``None``, its CSV logger in ``out_dir``; a
    torchrl ``get_logger`` type name such as ``"tensorboard"``, made once here, so that the
    first run and its extensions log to one experiment; or a torchrl ``Logger``).

    ``init_policy``: the policy whose weights the run starts from (``train_td3``'s and
    ``train_dqn``'s warm start); the extensions go on from the run's own checkpoint.
    """
    train = train_dqn if isinstance(config, DQNConfig) else train_td3
    max_frames = max(max_frames or config.total_frames, config.total_frames)
    fpb = config.frames_per_batch
    step = max(fpb, (extend_frames or config.total_frames // 2) // fpb * fpb)
    if out_dir is None and solved is not None and max_frames > config.total_frames:
        raise ValueError("training on until solved resumes from a checkpoint: give out_dir")
    if keep_best and out_dir is None:
        raise ValueError("keep_best saves the best policy next to the checkpoints: give out_dir")
    best_path = None if out_dir is None else Path(out_dir) / "best_policy.pt"
    best = _load_best(best_path) if keep_best else None
    if isinstance(logger, str):
        logger = make_logger(logger, out_dir, "dqn" if isinstance(config, DQNConfig) else "td3")
    config = _resumed_segment(config, out_dir, step, max_frames)
    while True:
        result = train(make_env, config, out_dir=out_dir, progress=progress, logger=logger,
                       init_policy=init_policy)
        evaluation = evaluate_policy(
            make_env, result.policy, eval_episodes, seed=eval_seed, success_key=success_key
        )
        evaluation["frames"] = result.frames
        _log_evaluation(out_dir, evaluation)
        if keep_best:
            best = _better_best(best, result, evaluation, best_path)
        done = _passes(solved, evaluation, make_env, result.policy, confirm_seed,
                       eval_episodes, success_key, out_dir)
        if done or config.total_frames >= max_frames:
            break
        config = dataclasses.replace(config, total_frames=min(max_frames, config.total_frames + step))
    trained = result.frames
    if keep_best and not done and best["evaluation"]["frames"] != result.frames:
        result, evaluation = _best_result(result, best)
    # a best policy kept in place of an unsolved last one did not pass either
    evaluation["solved"] = None if solved is None else done
    evaluation["trained_frames"] = trained  # the run's; "frames" is the returned policy's
    return result, evaluation


def _resumed_segment(config: OffPolicyConfig, out_dir, step: int,
                     max_frames: int) -> OffPolicyConfig:
    """``config`` with ``total_frames`` at the end of the segment that the newest checkpoint in
    ``out_dir`` lies in. The segments before it were trained and evaluated by the run that
    wrote it (their evaluations logged, the best kept); re-evaluating the checkpoint once per
    segment it has passed would repeat one evaluation many times."""
    resumed = checkpoint_frames(out_dir) or 0
    while config.total_frames < min(resumed, max_frames):
        config = dataclasses.replace(config, total_frames=min(max_frames, config.total_frames + step))
    return config


def _better_best(best: dict | None, result: TrainResult, evaluation: dict, path: Path) -> dict:
    """``best``, or the policy of ``result`` (saved to ``path``) when ``evaluation`` returns
    more than ``best``'s."""
    if best is None or evaluation["mean_return"] > best["evaluation"]["mean_return"]:
        best = {"state_dict": {k: v.clone() for k, v in result.policy.state_dict().items()},
                "policy_config": result.policy_config,
                "evaluation": evaluation}
        _save_best(path, best)
    return best


def _best_result(result: TrainResult, best: dict) -> tuple[TrainResult, dict]:
    """``result`` with the kept best policy in place of the last one, and its evaluation."""
    policy = make_policy(best["policy_config"])
    policy.load_state_dict(best["state_dict"])
    result = dataclasses.replace(result, policy=policy.eval(), frames=best["evaluation"]["frames"],
                                 eval_return=best["evaluation"]["mean_return"], checkpoint=None)
    return result, dict(best["evaluation"])


def _passes(solved, evaluation: dict, make_env, policy, confirm_seed: int | None,
            episodes: int, success_key: str | None, out_dir) -> bool:
    """Whether ``evaluation`` solves, confirmed on the episodes of ``confirm_seed`` (their
    evaluation goes into ``evaluation["confirmation"]`` and the log)."""
    if solved is None:
        return True
    if not solved(evaluation):
        return False
    if confirm_seed is None:
        return True
    confirmation = evaluate_policy(make_env, policy, episodes, seed=confirm_seed,
                                   success_key=success_key)
    confirmation["frames"] = evaluation["frames"]
    confirmation["seed"] = confirm_seed
    _log_evaluation(out_dir, confirmation)
    evaluation["confirmation"] = {k: v for k, v in confirmation.items() if k != "returns"}
    return bool(solved(confirmation))


def _log_evaluation(out_dir, evaluation: dict) -> None:
    if out_dir is None:
        return
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(out_dir) / "evaluations.jsonl", "a") as f:
        f.write(json.dumps({k: evaluation[k] for k in ("frames", "mean_return", "terminated_rate",
                                                        "mean_length", "success_rate", "seed")
                            if k in evaluation}) + "\n")


#: The sha256 record of ``best_policy.pt``, written after it: a flipped bit or an edited
#: ``mean_return`` would otherwise make any policy the run's best.
BEST_RECORD = "best_policy.sha256.json"


def _save_best(path: Path, best: dict) -> None:
    # Only plain types and tensors, so that it loads back with weights_only=True.
    atomic_torch_save(best, path)
    write_checksums(path.parent, BEST_RECORD, [path.name])


def _load_best(path: Path | None) -> dict | None:
    if path is None or not path.exists():
        return None
    what = "the best-policy file of train_until_solved"
    try:
        verify_checksums(path.parent, BEST_RECORD, exact=False)
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"{path} ({what}) does not match its sha256 record: {err}. Delete "
                         f"it to train on without the best policy so far") from err
    best = load_torch(path, what)
    if not isinstance(best, dict) or not {"state_dict", "policy_config", "evaluation"} <= set(best):
        raise ValueError(f"{path} is not a best-policy file of train_until_solved: it lacks "
                         "state_dict, policy_config or evaluation")
    mean = (best["evaluation"] or {}).get("mean_return") if isinstance(
        best["evaluation"], dict) else None
    if isinstance(mean, bool) or not isinstance(mean, (int, float)) or not math.isfinite(mean):
        raise ValueError(f"{path} records the mean return {mean!r}, not a finite number")
    return best
