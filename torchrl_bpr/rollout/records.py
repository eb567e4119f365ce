"""What the episode loop hands back: each finished episode (:class:`EpisodeEnd`), and K
episodes of every env gathered (:class:`EpisodeLog`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["EpisodeEnd", "EpisodeLog"]


@dataclass
class EpisodeEnd:
    """One finished episode of one env of the batch (what
    :func:`~torchrl_bpr.rollout.play_episodes` yields).

    Attributes:
        env: the env's index in the batch.
        episode: the episode's index in that env (0 to K - 1).
        ret: the undiscounted return.
        discounted: the discounted return ``sum_t gamma^t r_t`` (t from 0 in the episode).
        length: steps of the episode.
        first_step: the collector iteration of the episode's first step.
        policy_index: ``[length]`` the policy acted with at each step.
        belief: ``[length, n]`` the belief after each step's update, or ``None``.
        log_likelihood: ``[length, n]`` ``log P_j`` of each step's transition under every
            source model, as the belief's update computed it (the transform's
            ``log_likelihood_key``), or ``None`` (``play_episodes(record_log_likelihood=False)``).
    """

    env: int
    episode: int
    ret: float
    discounted: float
    length: int
    first_step: int
    policy_index: torch.Tensor
    belief: torch.Tensor | None = None
    log_likelihood: torch.Tensor | None = None


@dataclass
class EpisodeLog:
    """What :func:`~torchrl_bpr.rollout.run_episodes` records, per env b of the batch.

    Attributes:
        returns: ``[B, K]`` undiscounted return of each episode (what the tables report).
        discounted: ``[B, K]`` discounted return (what the episodic baselines learn from).
        lengths: ``[B, K]`` steps of each episode.
        policy_index: ``[B, S]`` policy acted with at each step, ``-1`` after the env's last
            recorded step (S is the longest env's step count).
        episode: ``[B, S]`` episode index of each step, ``-1`` after the last recorded step.
        belief: ``[B, S, n]`` the belief after each step's update (``("next", "belief")``), NaN
            after the last recorded step; ``None`` when the method has no belief transform.
        executed: sub-env steps the loop ran (``None``: every env stepped S times).
    """

    returns: torch.Tensor
    discounted: torch.Tensor
    lengths: torch.Tensor
    policy_index: torch.Tensor
    episode: torch.Tensor
    belief: torch.Tensor | None = None
    executed: int | None = None

    @property
    def steps(self) -> torch.Tensor:
        """``[B]`` recorded steps per env (the K episodes together)."""
        return self.lengths.sum(-1)

    @property
    def executed_steps(self) -> int:
        """Sub-env steps the loop executed, the recorded ones in the compacted loop; in the
        full-batch loop every env steps until the slowest has finished (B * S)."""
        return int(self.policy_index.numel()) if self.executed is None else int(self.executed)

    @property
    def recorded_steps(self) -> int:
        """Env steps inside the K episodes of some env (what the results are made of)."""
        return int(self.lengths.sum())
