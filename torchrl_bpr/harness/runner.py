"""Run a reuse method for K episodes on every env of a batch, inside torchrl's ``Collector``.

The collector yields one step of every env per iteration (``frames_per_batch = B``). Between
iterations the runner adds up each env's return, and where an episode ended it calls the
method's ``end_episode`` with the discounted return and ``begin_episode`` for the next one: the
collector has already reset that env, and its next policy call acts with the new choice.
An env that has finished its K episodes keeps stepping until the slowest env is done; those
steps are not recorded.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_bpr.baselines import FixedSelector
    >>> from torchrl_bpr.harness import make_batched_env, run_episodes
    >>> toward = TensorDictModule(lambda o: (torch.tensor([3.0, 0.0]) - o).clamp(-1, 1),
    ...                           ["observation"], ["action"])
    >>> env = make_batched_env("nav2d", [{"goal": (3.0, 0.0)}] * 2, seed=0)
    >>> log = run_episodes(env, FixedSelector([toward], index=0), episodes=2)
    >>> log.returns, log.lengths
    (tensor([[-3.3000, -3.3000],
            [-3.3000, -3.3000]], dtype=torch.float64), tensor([[3, 3],
            [3, 3]]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ExplorationType, TransformedEnv

from ..baselines.base import ReuseSelector

__all__ = ["EpisodeLog", "run_episodes"]


@dataclass
class EpisodeLog:
    """What :func:`run_episodes` records, per env b of the batch.

    Attributes:
        returns: ``[B, K]`` undiscounted return of each episode (what the tables report).
        discounted: ``[B, K]`` discounted return (what the episodic baselines learn from).
        lengths: ``[B, K]`` steps of each episode.
        policy_index: ``[B, S]`` policy acted with at each step, ``-1`` after the env's last
            recorded step (S is the longest env's step count).
        episode: ``[B, S]`` episode index of each step, ``-1`` after the last recorded step.
        belief: ``[B, S, n]`` the belief after each step's update (``("next", "belief")``), NaN
            after the last recorded step; ``None`` when the method has no belief transform.
    """

    returns: torch.Tensor
    discounted: torch.Tensor
    lengths: torch.Tensor
    policy_index: torch.Tensor
    episode: torch.Tensor
    belief: torch.Tensor | None = None

    @property
    def steps(self) -> torch.Tensor:
        """``[B]`` recorded steps per env (the K episodes together)."""
        return self.lengths.sum(-1)


def run_episodes(
    env: EnvBase,
    selector: ReuseSelector,
    episodes: int,
    *,
    gamma: float = 0.99,
    seed: int | None = 0,
    record_belief: bool | None = None,
    max_iterations: int | None = None,
) -> EpisodeLog:
    """Play ``episodes`` episodes of ``selector`` on every env of the batched ``env``.

    The selector gets fresh state (``reset``) and its transform, if any, is appended to
    ``env``; the env (closed at the end) should be fresh too, so that nothing carries over from
    another target task.

    Args:
        env: a batched torchrl env (batch ``[B]``), e.g. :func:`make_batched_env`.
        selector: the reuse method (:class:`~torchrl_bpr.baselines.ReuseSelector`).
        episodes: K, the episodes per env.

    Keyword Args:
        gamma: discount of the return handed to ``end_episode``
            (``U = sum_t gamma^t r_t``, t from 0 within the episode).
        seed: seeds the selector's draws (the env is seeded by its builder).
        record_belief: record ``("next", "belief")`` at every step (default: when the
            selector's transform has a ``belief_key``).
        max_iterations: a guard against envs that never end (default ``episodes * 100_000``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if len(env.batch_size) != 1:
        raise ValueError(f"run_episodes needs a batched env of batch [B], got {tuple(env.batch_size)}")
    transform = selector.make_transform()
    if transform is not None:
        env = TransformedEnv(env, transform)
    belief_key = getattr(transform, "belief_key", None)
    if record_belief is None:
        record_belief = belief_key is not None
    if record_belief and belief_key is None:
        raise ValueError("record_belief=True but the selector's transform keeps no belief")
    B, K = env.batch_size[0], int(episodes)
    limit = max_iterations if max_iterations is not None else K * 100_000

    selector.reset(torch.Size([B]), seed=seed)
    selector.begin_episode(torch.ones(B, dtype=torch.bool))
    collector = Collector(
        env, selector, frames_per_batch=B, total_frames=-1,
        exploration_type=ExplorationType.DETERMINISTIC, auto_register_policy_transforms=False,
    )

    returns = torch.zeros(B, K, dtype=torch.float64)
    discounted = torch.zeros(B, K, dtype=torch.float64)
    lengths = torch.zeros(B, K, dtype=torch.long)
    episode = torch.zeros(B, dtype=torch.long)
    acc = torch.zeros(B, dtype=torch.float64)
    acc_disc = torch.zeros(B, dtype=torch.float64)
    discount = torch.ones(B, dtype=torch.float64)
    t_in_episode = torch.zeros(B, dtype=torch.long)
    rows = torch.arange(B)
    index_log, episode_log, belief_log = [], [], []
    grad = torch.is_grad_enabled()
    torch.set_grad_enabled(False)  # acting only: no graph through the policies or the model
    try:
        for iteration, batch in enumerate(collector):
            if iteration >= limit:
                raise RuntimeError(f"run_episodes: {limit} steps without finishing {K} episodes")
            step = batch.reshape(B)
            reward = step.get(("next", "reward")).reshape(B).to(torch.float64)
            done = step.get(("next", "done")).reshape(B)
            active = episode < K
            acc += torch.where(active, reward, 0.0)
            acc_disc += torch.where(active, discount * reward, 0.0)
            discount *= gamma
            t_in_episode += active.long()
            index_log.append(step.get(selector.policy_index_key).reshape(B))
            episode_log.append(torch.where(active, episode, -1))
            if record_belief:
                belief_log.append(step.get(("next", belief_key)).reshape(B, -1).to(torch.float64))
            finished = done & active
            if finished.any():
                r, k = rows[finished], episode[finished]
                returns[r, k] = acc[finished]
                discounted[r, k] = acc_disc[finished]
                lengths[r, k] = t_in_episode[finished]
                selector.end_episode(finished, acc_disc[finished])
                episode[finished] += 1
                acc[finished] = 0.0
                acc_disc[finished] = 0.0
                discount[finished] = 1.0
                t_in_episode[finished] = 0
                selector.begin_episode(finished & (episode < K))
            if not (episode < K).any():
                break
    finally:
        torch.set_grad_enabled(grad)
        collector.shutdown()

    episode_steps = torch.stack(episode_log, dim=1)  # [B, S]
    recorded = episode_steps >= 0
    policy_index = torch.where(recorded, torch.stack(index_log, dim=1), -1)
    belief = None
    if record_belief:
        belief = torch.stack(belief_log, dim=1)
        belief = torch.where(recorded.unsqueeze(-1), belief, float("nan"))
    return EpisodeLog(returns=returns, discounted=discounted, lengths=lengths,
                      policy_index=policy_index, episode=episode_steps, belief=belief)
