"""The learning phase's trainer: a new policy trained on the target until it beats the library."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl.envs import EnvBase

from ..trainers import DQNConfig, OffPolicyConfig, train_until_solved
from ..trainers._common import derive_seed


@dataclass
class LearnedPolicy:
    """What a learner returns: the new policy and how it was obtained.

    ``history`` is the trainer's in-run evaluations (``TrainResult.history``: frame, return,
    wall), ``warm_started`` whether training began from a given policy's weights.
    ``wall_seconds`` is the training wall time, summed over the runs that a resumed learning
    phase was split into (:attr:`torchrl_bpr.trainers.TrainResult.wall_seconds`), so that a
    continual run restarted from its checkpoints reports what its learning phases cost.
    """

    policy: Any
    policy_config: dict
    frames: int
    eval_return: float
    evaluation: dict = field(default_factory=dict)
    solved: bool | None = None
    wall_seconds: float = 0.0
    warm_started: bool = False
    history: list = field(default_factory=list)


@dataclass
class TrainerLearner:
    """Trains a new policy on a task with the project's trainers.

    ``config`` is a :class:`~torchrl_bpr.trainers.TD3Config` (continuous actions) or a
    :class:`~torchrl_bpr.trainers.DQNConfig` (CartPole); its ``seed`` is replaced by the one
    each call gets. With ``solved`` and ``max_frames``, training goes on in steps of
    ``extend_frames`` (default half of ``config.total_frames``) until the deterministic
    evaluation satisfies ``solved`` or ``max_frames`` is reached, as the source policies were
    trained (``recipes/train_sources.py``); it continues from the trainer's checkpoint (in
    ``out_dir``, or a temporary folder).

    Attributes:
        config: the trainer's hyperparameters.
        solved: ``evaluation dict -> bool`` (see :func:`~torchrl_bpr.trainers.evaluate_policy`),
            or ``None``.
        max_frames: the most frames to train for (default ``config.total_frames``).
        extend_frames: frames added per extension.
        eval_episodes: deterministic episodes of the evaluation.
        progress: the trainer's progress bar.
        keep_best: a policy that never satisfies the rule is its best-evaluated checkpoint,
            not its last (:func:`~torchrl_bpr.trainers.train_until_solved`).
        logger: the trainer's logger, a torchrl ``get_logger`` type (``"tensorboard"``,
            ``"wandb"``); ``None``: its CSV logger beside the checkpoints. It changes no result.
        warm_start: start from the ``init_policy`` a call is given (the continual agent gives
            the library's best policy on the target) instead of a fresh initialisation
            (:mod:`torchrl_bpr.trainers.warm_start`).
    """

    config: OffPolicyConfig
    solved: Callable[[dict], bool] | None = None
    max_frames: int | None = None
    extend_frames: int | None = None
    eval_episodes: int = 5
    progress: bool = False
    keep_best: bool = False
    logger: str | None = None
    warm_start: bool = False

    @property
    def algo(self) -> str:
        return "dqn" if isinstance(self.config, DQNConfig) else "td3"

    def __call__(
        self,
        make_env: Callable[[], EnvBase],
        *,
        seed: int,
        out_dir: str | Path | None = None,
        beat: float | None = None,
        init_policy: Any = None,
    ) -> LearnedPolicy:
        """Train on ``make_env()``'s task with seed ``seed``; checkpoints go to ``out_dir``.

        ``beat``: training goes on (up to ``max_frames``) until the evaluation's mean return
        is above it as well as satisfying ``solved``, and a policy that never gets there is
        its best-evaluated checkpoint: a new entry must do better on its task than the
        library it joins (:meth:`~torchrl_bpr.continual.ContinualAgent.learn` measures that
        return).

        ``init_policy``: with ``warm_start``, the policy whose weights training starts from;
        ignored otherwise."""
        init_policy = init_policy if self.warm_start else None
        config = dataclasses.replace(self.config, seed=int(seed))
        solved = self.solved if beat is None else functools.partial(
            _solves_and_beats, self.solved, float(beat))
        with contextlib.ExitStack() as stack:
            if out_dir is None:
                out_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="bpr-learn-"))
            result, evaluation = train_until_solved(
                make_env, config, solved=solved, max_frames=self.max_frames,
                extend_frames=self.extend_frames, eval_episodes=self.eval_episodes,
                eval_seed=derive_seed(seed, "evaluate"), out_dir=out_dir, progress=self.progress,
                keep_best=self.keep_best or beat is not None, logger=self.logger,
                init_policy=init_policy,
            )
        solved = evaluation["solved"]
        return LearnedPolicy(
            policy=result.policy, policy_config=result.policy_config, frames=result.frames,
            eval_return=float(evaluation["mean_return"]), evaluation=evaluation, solved=solved,
            wall_seconds=result.wall_seconds, warm_started=init_policy is not None,
            history=[dict(h) for h in result.history],
        )


def _takes(learner: Callable, keyword: str) -> bool:
    """Whether ``learner`` accepts the keyword argument ``keyword`` (a plain
    ``(make_env, *, seed, out_dir)`` learner takes neither ``beat`` nor ``init_policy``: it
    trains as it will, and the bar only decides whether its policy is kept)."""
    try:
        parameters = inspect.signature(learner).parameters
    except (TypeError, ValueError):
        return False
    return keyword in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())


def _solves_and_beats(solved: Callable[[dict], bool] | None, bar: float,
                      evaluation: dict) -> bool:
    """:meth:`TrainerLearner.__call__`'s rule with ``beat``: above ``bar``, and ``solved``."""
    return evaluation["mean_return"] > bar and (solved is None or bool(solved(evaluation)))


Learner = Callable[..., LearnedPolicy]
