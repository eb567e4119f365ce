"""The episode loop of a reuse method, and what runs it to the end.

- :func:`play_episodes`: the episode loop, a torchrl ``Collector`` over every env of the
  batch. Between steps the loop adds up each env's return, and where an episode ended it calls
  the method's ``end_episode`` with the discounted return and ``begin_episode`` for the next
  one (the env is reset, and its next policy call acts with the new choice), then yields the
  finished episodes. Where they apply it runs its fast paths instead
  (:mod:`torchrl_bpr.rollout.fast`, behind :func:`~torchrl_bpr.rollout.fast_paths`), the same
  numbers bit for bit. The harness (:func:`run_episodes`) and the continual agent both run it.
- :func:`run_episodes`: K episodes on every env, gathered into an
  :class:`~torchrl_bpr.rollout.EpisodeLog`.
- :func:`evaluate_policies`: every policy on every task, in one batched env.
- :func:`identification_steps`: steps until a belief trajectory settles on the correct source.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ExplorationType, TransformedEnv

from ..reuse_selector import FixedSelector, ReuseSelector, policies_of
from . import switch
from .batched_env import _keeping_num_threads, make_batched_env
from .fast import _choose_paths, _compacted_loop
from .records import EpisodeEnd, EpisodeLog

__all__ = [
    "evaluate_policies",
    "identification_steps",
    "play_episodes",
    "run_episodes",
]


def play_episodes(
    env: EnvBase,
    selector: ReuseSelector,
    episodes: int,
    *,
    gamma: float = 0.99,
    seed: int | None = 0,
    record_belief: bool | None = None,
    max_iterations: int | None = None,
    compact: bool | None = None,
    model_rows: Literal["all", "live"] = "all",
    record_log_likelihood: bool = False,
    fast: bool | None = None,
    stats: dict | None = None,
) -> Iterator[list[EpisodeEnd]]:
    """Play ``episodes`` episodes of ``selector`` on every env of the batched ``env``.

    A generator: after every batched step in which episodes ended, it yields their
    :class:`~torchrl_bpr.rollout.EpisodeEnd` records (in env order), once the selector's
    ``end_episode`` and ``begin_episode`` hooks have run. Stop early by closing it (``break``
    out of a ``for`` loop, or ``contextlib.closing``): the loop's resources are released either
    way. The selector gets fresh state (``reset``) and its transform, if any, is appended to
    ``env``; the env should be fresh too, so that nothing carries over from another target.
    The env is used up: build a new one for the next call.

    The loop runs the batch in a torchrl ``Collector`` (one step of every env per iteration)
    until the slowest env has finished; the envs that are done keep stepping, and those steps
    are not recorded. Its fast paths (:mod:`torchrl_bpr.rollout.fast` says what they do and
    which tests prove them equal) give the same numbers bit for bit: the compacted loop
    (``compact``), in which an env that finished its K episodes leaves the batch, and its
    raw-tensor step (``fast``). For ``None``, each runs where it applies while
    :func:`~torchrl_bpr.rollout.fast_paths` is on (the default), never while it is off (but
    ``fast=True`` runs in the compacted loop).

    Args:
        env: a batched torchrl env (batch ``[B]``), e.g.
            :func:`~torchrl_bpr.rollout.make_batched_env`.
        selector: the reuse method (:class:`~torchrl_bpr.baselines.ReuseSelector`).
        episodes: K, the episodes per env.

    Keyword Args:
        gamma: discount of the return handed to ``end_episode``.
        seed: seeds the selector's draws (the env is seeded by its builder).
        record_belief: record ``("next", belief)`` at every step (default: when the selector's
            transform has a ``belief_key``).
        max_iterations: a guard against envs that never end (default ``episodes * 100_000``).
        compact: ``True`` requires the compacted loop (the vector backend of
            :func:`~torchrl_bpr.rollout.make_batched_env`, a selector with no transform or a
            :class:`~torchrl_bpr.BeliefTransform`), ``False`` runs the ``Collector`` loop.
        model_rows: in the compacted loop, ``"all"`` (default): the models (policies,
            observation model) act on every env of the batch, the finished ones frozen, as in
            the ``Collector`` loop; ``"live"``: on the live envs only (cheaper, the same
            results up to the last bits).
        record_log_likelihood: record each step's ``log P_j`` (``EpisodeEnd.log_likelihood``:
            the numbers the belief's update used); needs a :class:`~torchrl_bpr.BeliefTransform`.
        fast: ``True`` requires the raw-tensor step (a ``ValueError`` says why it does not
            apply), ``False`` runs the compacted loop's tensordict step.
        stats: a dict the loop fills with ``executed_steps`` (sub-env steps run, all envs
            together), ``iterations`` (batched steps), ``compact`` and ``fast`` (which ran).

    Either loop closes ``env`` when it ends (or is closed), and then sets torch's intra-op
    thread count back to what it was when the loop started: closing a torchrl ``SerialEnv`` or
    ``ParallelEnv`` changes it, and the numbers of what runs next depend on it.
    """
    compact, fast = switch._resolve(compact, fast)
    return _play(env, selector, episodes, gamma, seed, record_belief, max_iterations, compact,
                 model_rows, record_log_likelihood, fast, stats)


def _play(env, selector, episodes, gamma, seed, record_belief, max_iterations, compact,
          model_rows, record_log_likelihood, fast, stats):
    """:func:`play_episodes`, with ``compact`` and ``fast`` as the switch resolved them."""
    _check_loop(env, episodes)
    if model_rows not in ("all", "live"):
        raise ValueError(f"model_rows must be 'all' or 'live', got {model_rows!r}")
    transform = selector.make_transform()
    envs_, actor = _choose_paths(env, selector, transform, compact, fast)
    stats = {} if stats is None else stats
    stats.update(compact=envs_ is not None, fast=actor is not None, executed_steps=0,
                 iterations=0)
    if transform is not None:
        env = TransformedEnv(env, transform, auto_unwrap=True)  # one env: env's transforms + it
    belief_key = getattr(transform, "belief_key", None)
    if record_belief is None:
        record_belief = belief_key is not None
    if record_belief and belief_key is None:
        raise ValueError("record_belief=True but the selector's transform keeps no belief")
    log_key = getattr(transform, "log_likelihood_key", None) if record_log_likelihood else None
    if record_log_likelihood and log_key is None:
        raise ValueError("record_log_likelihood=True but the selector's transform computes no "
                         "likelihood (it is not a BeliefTransform)")
    B, K = env.batch_size[0], int(episodes)
    limit = max_iterations if max_iterations is not None else K * 100_000
    selector.reset(torch.Size([B]), seed=seed)
    selector.begin_episode(torch.ones(B, dtype=torch.bool))
    # The loop closes the env at its end: a torchrl batched env would then set the thread count.
    with _keeping_num_threads():
        if envs_ is not None:
            yield from _compacted_loop(env, envs_, selector, transform, K, gamma,
                                       belief_key if record_belief else None, limit, stats,
                                       model_rows, actor, log_key)
        else:
            yield from _full_batch_loop(env, selector, K, gamma,
                                        belief_key if record_belief else None, limit, stats,
                                        log_key)


@torch.no_grad()  # as _compacted_loop
def _full_batch_loop(env, selector, K, gamma, belief_key, limit, stats, log_key=None):
    """Every env steps until the slowest has finished (a torchrl ``Collector``)."""
    B = env.batch_size[0]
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
    log_lik_log: list[torch.Tensor] = []
    try:
        for iteration, batch in enumerate(collector):
            if iteration >= limit:
                raise RuntimeError(f"the episode loop ran {limit} steps without finishing {K} "
                                   "episodes")
            stats["iterations"] = iteration + 1
            stats["executed_steps"] += B
            step = batch.reshape(B)
            reward = step.get(("next", "reward")).reshape(B).to(torch.float64)
            done = step.get(("next", "done")).reshape(B)
            active = episode < K
            acc += torch.where(active, reward, 0.0)
            acc_disc += torch.where(active, discount * reward, 0.0)
            discount *= gamma
            index_log.append(step.get(selector.policy_index_key).reshape(B))
            if belief_key is not None:
                belief_log.append(step.get(("next", belief_key)).reshape(B, -1).to(torch.float64))
            if log_key is not None:
                log_lik_log.append(step.get(("next", log_key)).reshape(B, -1).to(torch.float64))
            finished = done & active
            if not finished.any():
                continue
            rows = finished.nonzero().reshape(-1)
            first = int(start[rows].min())  # one stack of the steps since the oldest start
            indices = torch.stack(index_log[first:])
            beliefs = torch.stack(belief_log[first:]) if belief_key is not None else None
            log_liks = torch.stack(log_lik_log[first:]) if log_key is not None else None
            ended = []
            for b in rows.tolist():
                s0 = int(start[b])
                ended.append(EpisodeEnd(
                    env=b, episode=int(episode[b]), ret=float(acc[b]),
                    discounted=float(acc_disc[b]), length=iteration + 1 - s0, first_step=s0,
                    policy_index=indices[s0 - first:, b],
                    belief=None if beliefs is None else beliefs[s0 - first:, b],
                    log_likelihood=None if log_liks is None else log_liks[s0 - first:, b]))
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
        collector.shutdown()


def _check_loop(env: EnvBase, episodes: int) -> None:
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if len(env.batch_size) != 1:
        raise ValueError(f"the episode loop needs a batched env of batch [B], got "
                         f"{tuple(env.batch_size)}")


def run_episodes(env: EnvBase, selector: ReuseSelector, episodes: int, **loop) -> EpisodeLog:
    """:func:`play_episodes` to the end, gathered per env: an :class:`EpisodeLog`.

    The arguments, and the keyword arguments ``loop`` (``gamma``, ``seed``, ``record_belief``,
    ``max_iterations``, ``compact``, ``model_rows``, ``fast``), are those of
    :func:`play_episodes`.
    """
    _check_loop(env, episodes)
    B, K = env.batch_size[0], int(episodes)
    ended: list[EpisodeEnd] = []
    stats: dict = {}
    for finished in play_episodes(env, selector, episodes, stats=stats, **loop):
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
                      policy_index=policy_index, episode=episode_steps, belief=belief,
                      executed=stats["executed_steps"])


def evaluate_policies(
    domain: str,
    tasks: Sequence[dict],
    policies,
    *,
    episodes: int,
    gamma: float = 0.99,
    seed: int = 0,
    max_batch: int = 256,
    compact: bool | None = None,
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
        compact: the episode loop (:func:`play_episodes`).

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
                       gamma=gamma, seed=seed, compact=compact)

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
