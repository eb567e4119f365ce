"""Running episodes of a reuse method: the batch of tasks, the one episode loop, evaluations.

- :func:`make_batched_env`: one torchrl env holding many tasks of a domain (the batch the trials
  of all targets run in). The default backend is gymnasium's ``SyncVectorEnv`` with auto-reset
  disabled, wrapped by torchrl's :class:`~torchrl.envs.GymWrapper`: a batch of B tasks steps in
  one call, with partial resets on the ``"_reset"`` mask, so a
  :class:`~torchrl_bpr.BeliefTransform` on top works on ``[B, n]``. On nav2d it is about 10x
  faster than a :class:`~torchrl.envs.SerialEnv` of ``envs.make`` envs (about 35 us against
  330 us per sub-env step); ``backend="serial"`` builds that instead (the same tasks; the same
  returns on the deterministic nav2d, as the tests check).
- :func:`play_episodes`: the episode loop. A torchrl ``Collector`` yields one step of every env
  per iteration (``frames_per_batch = B``); between iterations the loop adds up each env's
  return, and where an episode ended it calls the method's ``end_episode`` with the discounted
  return and ``begin_episode`` for the next one (the collector has already reset that env, and
  its next policy call acts with the new choice), then yields the finished episodes. An env
  that has finished its K episodes keeps stepping until the slowest env is done; those steps are
  not recorded. The harness (:func:`run_episodes`) and the continual agent both run it.
- :func:`run_episodes`: K episodes on every env, gathered into an :class:`EpisodeLog`.
- :func:`evaluate_policies`: every policy on every task, in one batched env.
- :func:`identification_steps`: steps until a belief trajectory settles on the correct source.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_bpr.baselines import FixedSelector
    >>> from torchrl_bpr.rollout import make_batched_env, run_episodes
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

import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import (
    DoubleToFloat,
    EnvBase,
    ExplorationType,
    GymWrapper,
    SerialEnv,
    TransformedEnv,
)

from . import envs
from .baselines.base import FixedSelector, ReuseSelector, policies_of

__all__ = [
    "EpisodeEnd",
    "EpisodeLog",
    "evaluate_policies",
    "identification_steps",
    "make_batched_env",
    "play_episodes",
    "run_episodes",
]


def make_batched_env(
    domain: str,
    tasks: Sequence[dict[str, Any]],
    *,
    seed: int | None = None,
    backend: Literal["vector", "serial"] = "vector",
) -> EnvBase:
    """A torchrl env of batch ``[len(tasks)]``, sub-env i being ``tasks[i]`` of ``domain``.

    Args:
        domain: a domain of :mod:`torchrl_bpr.envs`.
        tasks: the task parameters of each sub-env (dicts of ``TaskFamily.param_names``).

    Keyword Args:
        seed: seeds the sub-envs, each differently (``seed + i`` for sub-env i of the vector
            backend; torchrl's seed chain for the serial one).
        backend: ``"vector"`` (gymnasium ``SyncVectorEnv``, default) or ``"serial"``
            (torchrl ``SerialEnv`` of :func:`torchrl_bpr.envs.make`).

    Observations are float32 in every domain, as :func:`torchrl_bpr.envs.make` makes them.
    """
    tasks = [dict(t) for t in tasks]
    if not tasks:
        raise ValueError("make_batched_env needs at least one task")
    if backend == "serial":
        fns = [functools.partial(envs.make, domain, **t) for t in tasks]
        env = SerialEnv(len(tasks), fns)
    elif backend == "vector":
        fns = [functools.partial(envs.make_gym, domain, **t) for t in tasks]
        vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        env = GymWrapper(vec)
        if any(spec.dtype == torch.float64 for spec in env.observation_spec.values(True, True)):
            env = TransformedEnv(env, DoubleToFloat())
    else:
        raise ValueError(f"backend must be 'vector' or 'serial', got {backend!r}")
    if seed is not None:
        env.set_seed(int(seed))
    return env


@dataclass
class EpisodeEnd:
    """One finished episode of one env of the batch (what :func:`play_episodes` yields).

    Attributes:
        env: the env's index in the batch.
        episode: the episode's index in that env (0 to K - 1).
        ret: the undiscounted return.
        discounted: the discounted return ``sum_t gamma^t r_t`` (t from 0 in the episode).
        length: steps of the episode.
        first_step: the collector iteration of the episode's first step.
        policy_index: ``[length]`` the policy acted with at each step.
        belief: ``[length, n]`` the belief after each step's update, or ``None``.
    """

    env: int
    episode: int
    ret: float
    discounted: float
    length: int
    first_step: int
    policy_index: torch.Tensor
    belief: torch.Tensor | None = None


def play_episodes(
    env: EnvBase,
    selector: ReuseSelector,
    episodes: int,
    *,
    gamma: float = 0.99,
    seed: int | None = 0,
    record_belief: bool | None = None,
    max_iterations: int | None = None,
) -> Iterator[list[EpisodeEnd]]:
    """Play ``episodes`` episodes of ``selector`` on every env of the batched ``env``.

    A generator: after every collector iteration in which episodes ended, it yields their
    :class:`EpisodeEnd` records (in env order), once the selector's ``end_episode`` and
    ``begin_episode`` hooks have run. Stop early by closing it (``break`` out of a ``for``
    loop, or ``contextlib.closing``): the collector is shut down either way.

    The selector gets fresh state (``reset``) and its transform, if any, is appended to
    ``env``; the env should be fresh too, so that nothing carries over from another target.

    Args:
        env: a batched torchrl env (batch ``[B]``), e.g. :func:`make_batched_env`.
        selector: the reuse method (:class:`~torchrl_bpr.baselines.ReuseSelector`).
        episodes: K, the episodes per env.

    Keyword Args:
        gamma: discount of the return handed to ``end_episode``.
        seed: seeds the selector's draws (the env is seeded by its builder).
        record_belief: record ``("next", belief)`` at every step (default: when the selector's
            transform has a ``belief_key``).
        max_iterations: a guard against envs that never end (default ``episodes * 100_000``).
    """
    _check_loop(env, episodes)
    transform = selector.make_transform()
    if transform is not None:
        env = TransformedEnv(env, transform, auto_unwrap=True)  # one env: env's transforms + it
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
    episode = torch.zeros(B, dtype=torch.long)
    acc = torch.zeros(B, dtype=torch.float64)
    acc_disc = torch.zeros(B, dtype=torch.float64)
    discount = torch.ones(B, dtype=torch.float64)
    start = torch.zeros(B, dtype=torch.long)  # iteration of each env's current episode start
    index_log: list[torch.Tensor] = []
    belief_log: list[torch.Tensor] = []
    grad = torch.is_grad_enabled()
    torch.set_grad_enabled(False)  # acting only: no graph through the policies or the model
    try:
        for iteration, batch in enumerate(collector):
            if iteration >= limit:
                raise RuntimeError(f"the episode loop ran {limit} steps without finishing {K} "
                                   "episodes")
            step = batch.reshape(B)
            reward = step.get(("next", "reward")).reshape(B).to(torch.float64)
            done = step.get(("next", "done")).reshape(B)
            active = episode < K
            acc += torch.where(active, reward, 0.0)
            acc_disc += torch.where(active, discount * reward, 0.0)
            discount *= gamma
            index_log.append(step.get(selector.policy_index_key).reshape(B))
            if record_belief:
                belief_log.append(step.get(("next", belief_key)).reshape(B, -1).to(torch.float64))
            finished = done & active
            if not finished.any():
                continue
            rows = finished.nonzero().reshape(-1)
            first = int(start[rows].min())  # one stack of the steps since the oldest start
            indices = torch.stack(index_log[first:])
            beliefs = torch.stack(belief_log[first:]) if record_belief else None
            ended = []
            for b in rows.tolist():
                s0 = int(start[b])
                ended.append(EpisodeEnd(
                    env=b, episode=int(episode[b]), ret=float(acc[b]),
                    discounted=float(acc_disc[b]), length=iteration + 1 - s0, first_step=s0,
                    policy_index=indices[s0 - first:, b],
                    belief=None if beliefs is None else beliefs[s0 - first:, b]))
            selector.end_episode(finished, acc_disc[finished])
            episode[finished] += 1
            acc[finished] = 0.0
            acc_disc[finished] = 0.0
            discount[finished] = 1.0
            start[finished] = iteration + 1
            selector.begin_episode(finished & (episode < K))
            yield ended
            if not (episode < K).any():
                return
    finally:
        torch.set_grad_enabled(grad)
        collector.shutdown()


def _check_loop(env: EnvBase, episodes: int) -> None:
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if len(env.batch_size) != 1:
        raise ValueError(f"the episode loop needs a batched env of batch [B], got "
                         f"{tuple(env.batch_size)}")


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

    @property
    def executed_steps(self) -> int:
        """Env steps the batch executed: every env steps until the slowest has finished."""
        return int(self.policy_index.numel())

    @property
    def recorded_steps(self) -> int:
        """Env steps inside the K episodes of some env: what the results are made of."""
        return int(self.lengths.sum())


def run_episodes(env: EnvBase, selector: ReuseSelector, episodes: int, **loop) -> EpisodeLog:
    """:func:`play_episodes` to the end, gathered per env: an :class:`EpisodeLog`.

    The arguments, and the keyword arguments ``loop`` (``gamma``, ``seed``, ``record_belief``,
    ``max_iterations``), are those of :func:`play_episodes`.
    """
    _check_loop(env, episodes)
    B, K = env.batch_size[0], int(episodes)
    ended: list[EpisodeEnd] = []
    for finished in play_episodes(env, selector, episodes, **loop):
        ended += finished
    returns = torch.zeros(B, K, dtype=torch.float64)
    discounted = torch.zeros(B, K, dtype=torch.float64)
    lengths = torch.zeros(B, K, dtype=torch.long)
    for e in ended:
        returns[e.env, e.episode] = e.ret
        discounted[e.env, e.episode] = e.discounted
        lengths[e.env, e.episode] = e.length
    S = int(lengths.sum(-1).max()) if ended else 0
    policy_index = torch.full((B, S), -1, dtype=torch.long)
    episode_steps = torch.full((B, S), -1, dtype=torch.long)
    has_belief = bool(ended) and ended[0].belief is not None
    belief = torch.full((B, S, ended[0].belief.shape[-1]), float("nan"), dtype=torch.float64) \
        if has_belief else None
    for e in ended:  # each env's episodes are contiguous from step 0
        steps = slice(e.first_step, e.first_step + e.length)
        policy_index[e.env, steps] = e.policy_index
        episode_steps[e.env, steps] = e.episode
        if has_belief:
            belief[e.env, steps] = e.belief
    return EpisodeLog(returns=returns, discounted=discounted, lengths=lengths,
                      policy_index=policy_index, episode=episode_steps, belief=belief)


def evaluate_policies(
    domain: str,
    tasks: Sequence[dict],
    policies,
    *,
    episodes: int,
    gamma: float = 0.99,
    seed: int = 0,
    max_batch: int = 256,
) -> dict[str, torch.Tensor]:
    """Every policy on every task, ``episodes`` episodes each, in one batched env.

    Each (task, policy) pair gets ``copies`` sub-envs (as many as ``max_batch`` allows, at most
    ``episodes``) that play ``ceil(episodes / copies)`` episodes each; the first ``episodes``
    returns are kept.

    Args:
        domain: the task family.
        tasks: task parameters (dicts).
        policies: a :class:`~torchrl_bpr.PolicyLibrary` or a sequence of policy modules.

    Keyword Args:
        episodes: episodes per (task, policy) pair.
        gamma: discount of ``discounted``.
        seed: seeds the envs.
        max_batch: the largest batch of sub-envs.

    Returns:
        ``{"returns": [n_tasks, n_policies, episodes], "discounted": [...], "lengths": [...]}``.
    """
    policies = policies_of(policies)
    n_tasks, n_pol = len(tasks), len(policies)
    pairs = n_tasks * n_pol
    copies = max(1, min(int(episodes), max_batch // max(pairs, 1)))
    per_env = math.ceil(episodes / copies)
    sub_tasks, index = [], []
    for t in tasks:
        for j in range(n_pol):
            sub_tasks += [t] * copies
            index += [j] * copies
    env = make_batched_env(domain, sub_tasks, seed=seed)
    log = run_episodes(env, FixedSelector(policies, index=torch.tensor(index)), per_env,
                       gamma=gamma, seed=seed)

    def arrange(x):  # [pairs * copies, per_env] -> [n_tasks, n_pol, episodes]
        return x.reshape(n_tasks, n_pol, copies * per_env)[..., :episodes]

    return {"returns": arrange(log.returns), "discounted": arrange(log.discounted),
            "lengths": arrange(log.lengths)}


def identification_steps(
    belief: torch.Tensor, recorded: torch.Tensor, correct: torch.Tensor
) -> torch.Tensor:
    """Steps until the belief's argmax is the correct source and stays so: ``[R]`` floats.

    Args:
        belief: ``[R, S, n]`` the belief after each step of each run.
        recorded: ``[R, S]`` which steps belong to the run (its K episodes, counted together:
            the belief carries over episode boundaries).
        correct: ``[R]`` the correct source of each run.

    Step t (1-based) means the belief after the t-th transition and every later one has the
    correct argmax; 1 is the best possible (the prior is never counted). NaN when the last
    belief of the run is wrong (not identified).

    Examples:
        >>> import torch
        >>> b = torch.tensor([[[0.6, 0.4], [0.3, 0.7], [0.6, 0.4], [0.2, 0.8], [0.1, 0.9]]])
        >>> identification_steps(b, torch.ones(1, 5, dtype=torch.bool), torch.tensor([1]))
        tensor([4.], dtype=torch.float64)
    """
    R, S = recorded.shape
    wrong = (belief.argmax(-1) != correct.reshape(R, 1)) & recorded
    steps = torch.arange(1, S + 1).expand(R, S)
    last_wrong = torch.where(wrong, steps, 0).amax(-1)  # 1-based, 0 when never wrong
    length = recorded.sum(-1)
    out = (last_wrong + 1).to(torch.float64)
    return torch.where((last_wrong < length) & (length > 0), out, float("nan"))
