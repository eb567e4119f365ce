"""Running episodes of a reuse method: the batch of tasks, the one episode loop, evaluations.

- :func:`make_batched_env`: one torchrl env holding many tasks of a domain (the batch the trials
  of all targets run in). The default backend is gymnasium's ``SyncVectorEnv`` with auto-reset
  disabled, wrapped by torchrl's :class:`~torchrl.envs.GymWrapper`: a batch of B tasks steps in
  one call, with partial resets on the ``"_reset"`` mask, so a
  :class:`~torchrl_bpr.BeliefTransform` on top works on ``[B, n]``. On nav2d it is about 10x
  faster than a :class:`~torchrl.envs.SerialEnv` of ``envs.make`` envs (about 35 us against
  330 us per sub-env step); ``backend="serial"`` builds that instead (the same tasks; the same
  returns on the deterministic nav2d, as the tests check).
- :func:`play_episodes`: the episode loop. Each batched step acts in the envs whose K episodes
  are not over (an env that finishes its K-th episode leaves the batch, so the batch shrinks
  to the slowest env's run instead of stepping every env until the slowest is done); between
  steps the loop adds up each env's return, and where an episode ended it calls the method's
  ``end_episode`` with the discounted return and ``begin_episode`` for the next one (the env
  is reset, and its next policy call acts with the new choice), then yields the finished
  episodes. The results are bit for bit those of the full-batch loop, a torchrl
  ``Collector`` over every env (``compact=False`` runs it). Its step runs on raw tensors where
  it can (``fast``): the transform's belief update and the chosen source policies' actions
  without the tensordicts around them, the same numbers. The harness (:func:`run_episodes`)
  and the continual agent both run it.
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

import contextlib
import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    ExplorationType,
    GymWrapper,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import set_exploration_type

from . import envs
from .belief import BeliefTransform
from .reuse_selector import (
    BeliefSelector,
    EpisodicSelector,
    FixedSelector,
    ReuseSelector,
    policies_of,
)
from .selector import BPRActorSelector

__all__ = [
    "EpisodeEnd",
    "EpisodeLog",
    "evaluate_policies",
    "identification_steps",
    "make_batched_env",
    "play_episodes",
    "run_episodes",
]


@contextlib.contextmanager
def _keeping_num_threads() -> Iterator[None]:
    """Leaves the process's intra-op thread count as it was on entry.

    torchrl's batched envs (``SerialEnv``, ``ParallelEnv``) set it when they close, to
    ``min(threads at torchrl's import, threads now + workers)``: they give back what a
    ``ParallelEnv`` took at start, and a ``SerialEnv``, which took none, raises it. Results depend
    on the thread count (a float64 reduction splits differently), so a ``--threads 1`` run that
    closed an env would run what follows with more threads, and other numbers.
    """
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


class _SerialEnv(SerialEnv):
    """torchrl's ``SerialEnv`` whose ``close`` (explicit or from ``__del__``) keeps the process's
    thread count (:func:`_keeping_num_threads`)."""

    def close(self, *args, **kwargs):
        with _keeping_num_threads():
            return super().close(*args, **kwargs)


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
        env = _SerialEnv(len(tasks), fns)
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
    :class:`EpisodeEnd` records (in env order), once the selector's ``end_episode`` and
    ``begin_episode`` hooks have run. Stop early by closing it (``break`` out of a ``for``
    loop, or ``contextlib.closing``): the loop's resources are released either way.

    The selector gets fresh state (``reset``) and its transform, if any, is appended to
    ``env``; the env should be fresh too, so that nothing carries over from another target.
    The env is used up: build a new one for the next call.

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
        record_log_likelihood: record each step's ``log P_j`` (``EpisodeEnd.log_likelihood``:
            the numbers the belief's update used, not computed again); needs a
            :class:`~torchrl_bpr.BeliefTransform`.
        compact: ``None`` (default): the compacted loop where it applies (the vector backend
            of :func:`make_batched_env`, a selector with no transform or a
            :class:`~torchrl_bpr.BeliefTransform`), else the full-batch loop; ``True``
            requires the compacted loop, ``False`` runs the full-batch one.
        model_rows: in the compacted loop, ``"all"`` (default): the selector (the policies) and
            the transform (the observation model) act on every env of the batch, the finished
            ones frozen, so that each live row's numbers are those of the full-batch loop;
            ``"live"``: on the live envs only (cheaper models, the same results up to the last
            bits: see below).
        fast: in the compacted loop, ``None`` (default): the raw-tensor step where it applies
            (see below), else the tensordict step; ``True`` requires it (a ``ValueError`` says
            why it does not apply); ``False``: the tensordict step.
        stats: a dict the loop fills with ``executed_steps`` (sub-env steps run, all envs
            together), ``iterations`` (batched steps), ``compact`` and ``fast`` (which loop
            ran).

    The compacted loop steps, at each batched step, only the sub-envs whose K episodes are not
    over (an env that finishes its K-th episode leaves the batch; one that finishes an earlier
    episode is reset and goes on), calling each gymnasium sub-env directly with the
    conversions torchrl's ``GymWrapper`` applies, and the transform's ``_step`` / ``_reset``
    itself. Each env's trajectory does not depend on the others' (each sub-env has its own
    random generator) and the selector's hooks see the same masks at the same steps as in the
    full-batch loop. What would differ are the last bits of the models' outputs: a float
    matrix product gives a row results that depend on the batch size (on nav2d about one row
    in ten of a GP log-likelihood batch, and a few policy actions in a hundred, change by an
    ulp between batch sizes). So with ``model_rows="all"`` the policies and the observation
    model still see all B rows, those of the finished envs frozen (their last observation and
    belief, their last policy choice, a stand-in step whose update is dropped): every number is
    then the full-batch loop's (the tests check it bit for bit on nav2d and cartpole), where
    an env's later choices do not change after it finished: an episodic method's never do;
    "ours"'s frozen belief keeps its last argmax, which the old loop's continuing belief may
    leave in the rare run whose belief never settles. ``model_rows="live"`` drops those rows
    from the model calls too (with :meth:`~torchrl_bpr.baselines.ReuseSelector.select_rows`
    and :meth:`~torchrl_bpr.BeliefTransform.keep_rows`): cheaper where the observation model
    dominates, the same results up to those last bits. ``selection="sample"`` of
    :class:`~torchrl_bpr.baselines.BeliefSelector` draws for the acting rows only under
    ``"live"``: the same distribution, other draws.

    The raw-tensor step (``fast``) runs the compacted loop's step without the tensordicts around
    the modules: the transform's update on the observation, action, reward and next observation
    tensors (:meth:`~torchrl_bpr.BeliefTransform._update`: the same likelihood call, the same
    :func:`~torchrl_bpr.bayes_update` with the same evidence cap, floor and temperature, the
    same checks and errors as its ``_step``), the selector's policy index, and the action of
    each chosen source policy on the rows that chose it (as
    :func:`~torchrl_bpr.selector.act_with`); resets still go through the transform's
    ``_reset``, so ``carry_over``, the prior and the rule-out warning behave as online. Every
    number is the tensordict step's, bit for bit (the tests check returns, beliefs and policy
    indices against the ``Collector`` loop on nav2d and cartpole). It applies to

    - a :class:`~torchrl_bpr.baselines.BeliefSelector` (argmax or ``selection="sample"``) or an
      :class:`~torchrl_bpr.baselines.EpisodicSelector` (every baseline: BPR, PR-DRL, OPS-DRL,
      the oracle, :class:`~torchrl_bpr.baselines.FixedSelector`) that keeps the base class's
      ``forward`` and ``current_index``, whose source policies read ``"observation"`` only;
    - no transform, or a :class:`~torchrl_bpr.BeliefTransform` (a subclass that keeps its
      ``_step``) with ``update_every=1`` and a likelihood on the env's keys
      (``"observation"``, ``"action"``, ``("next", "reward")``, ``("next", "observation")``).

    Anything else runs the tensordict step (``fast=None``) or is refused (``fast=True``).

    The full-batch loop runs the batch in a torchrl ``Collector`` (one step of every env per
    iteration) until the slowest env has finished; the envs that are done keep stepping, and
    those steps are not recorded.

    Either loop closes ``env`` when it ends (or is closed), and then sets torch's intra-op
    thread count back to what it was when the loop started: closing a torchrl ``SerialEnv`` or
    ``ParallelEnv`` changes it, and the numbers of what runs next depend on it.
    """
    _check_loop(env, episodes)
    if model_rows not in ("all", "live"):
        raise ValueError(f"model_rows must be 'all' or 'live', got {model_rows!r}")
    transform = selector.make_transform()
    envs_ = None
    if compact is not False:
        envs_ = _SubEnvs.of(env) if transform is None or isinstance(
            transform, BeliefTransform) else None
        if envs_ is None and compact:
            raise ValueError("compact=True needs make_batched_env's vector backend and a selector "
                             "whose transform is None or a BeliefTransform")
    actor = None
    if fast is not False:
        if envs_ is None:
            reason = "it runs in the compacted loop only (compact=False or an env it cannot compact)"
        else:
            actor = _FastActor.of(selector, transform)
            reason = actor if isinstance(actor, str) else None
        if reason is not None:
            actor = None
            if fast:
                raise ValueError(f"fast=True: the raw-tensor step does not apply: {reason}")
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


# Acting only, no graph through the policies or the model. As a decorator of a generator,
# no_grad holds while the loop runs, not across its yields: the caller keeps its grad mode.
@torch.no_grad()
def _compacted_loop(env, sub_envs, selector, transform, K, gamma, belief_key, limit, stats,
                    model_rows, fast, log_key=None):
    """Only the envs whose K episodes are not over step (see :func:`play_episodes`).

    The per-env records (episode, returns, discount, episode start) are kept in live order and
    shrink with the batch; the policy indices and beliefs go to ``[steps, B]`` buffers, from
    which each finished episode takes its column. With ``model_rows="all"`` the selector and
    the transform act on all B rows: a finished env's row stays as it was (its observation,
    its belief, its last policy choice), and its step is a stand-in (the same observation,
    reward 0, not done) whose belief update is dropped. ``fast`` (a :class:`_FastActor`) runs
    the step on raw tensors (:class:`_RawRows`), else through the tensordicts
    (:class:`_TensorDictRows`).
    """
    B = env.batch_size[0]
    all_rows = model_rows == "all"
    state = (_RawRows(env, sub_envs, selector, transform, fast) if fast is not None
             else _TensorDictRows(env, sub_envs, selector, transform))
    rows = torch.arange(B)
    rows_list = list(range(B))
    live = torch.ones(B, dtype=torch.bool)
    # Per-env records in live order, as numpy arrays: a step's few float64 adds and products
    # on them are the torch ones' IEEE results at a fraction of a torch op's dispatch.
    episode = np.zeros(B, dtype=np.int64)
    acc = np.zeros(B, dtype=np.float64)
    acc_disc = np.zeros(B, dtype=np.float64)
    discount = np.ones(B, dtype=np.float64)
    start = np.zeros(B, dtype=np.int64)
    index_buf = np.full((64, B), -1, dtype=np.int64)  # numpy too: a row's write costs less
    belief_buf = None
    log_lik_buf = None
    selector.select_rows(None)
    try:
        for iteration in range(limit + 1):
            if iteration >= limit:
                raise RuntimeError(f"the episode loop ran {limit} steps without finishing {K} "
                                   "episodes")
            L = len(rows_list)
            partial = all_rows and L < B
            index, action = state.act()
            step = sub_envs.step(rows_list, action[rows] if partial else action)
            belief = state.advance(step, rows, live, partial)
            stats["iterations"] = iteration + 1
            stats["executed_steps"] += L
            reward = step.reward.numpy().reshape(L).astype(np.float64)
            acc += reward
            acc_disc += discount * reward
            discount *= gamma
            if iteration >= index_buf.shape[0]:  # double the buffers
                index_buf = np.concatenate([index_buf, np.full_like(index_buf, -1)])
                if belief_buf is not None:
                    belief_buf = np.concatenate([belief_buf, np.full_like(belief_buf, math.nan)])
                if log_lik_buf is not None:
                    log_lik_buf = np.concatenate([log_lik_buf,
                                                  np.full_like(log_lik_buf, math.nan)])
            index = index.reshape(-1)
            if L == B:
                index_buf[iteration] = index.numpy()
            else:
                index_buf[iteration, rows_list] = (index[rows] if partial else index).numpy()
            if belief_key is not None:
                belief = belief.reshape(belief.shape[0], -1)
                belief = belief[rows] if partial else belief
                if belief_buf is None:
                    belief_buf = np.full((index_buf.shape[0], B, belief.shape[-1]), math.nan,
                                         dtype=np.float64)
                if L == B:  # (a float64 copy, as .to(torch.float64))
                    belief_buf[iteration] = belief.numpy()
                else:
                    belief_buf[iteration, rows_list] = belief.numpy()
            if log_key is not None:
                log_lik = state.log_likelihood
                log_lik = log_lik.reshape(log_lik.shape[0], -1).to(torch.float64)
                log_lik = log_lik[rows] if partial else log_lik
                if log_lik_buf is None:
                    log_lik_buf = np.full((index_buf.shape[0], B, log_lik.shape[-1]), math.nan,
                                          dtype=np.float64)
                log_lik_buf[iteration, rows_list] = log_lik.numpy()
            if not step.any_done:
                continue
            pos = step.done_rows
            done = np.zeros(L, dtype=np.bool_)
            done[pos] = True
            ended = []
            for p in pos:
                b, s0 = rows_list[p], int(start[p])
                ended.append(EpisodeEnd(
                    env=b, episode=int(episode[p]), ret=float(acc[p]),
                    discounted=float(acc_disc[p]), length=iteration + 1 - s0, first_step=s0,
                    policy_index=torch.from_numpy(index_buf[s0:iteration + 1, b].copy()),
                    belief=None if belief_key is None else
                    torch.from_numpy(belief_buf[s0:iteration + 1, b].copy()),
                    log_likelihood=None if log_key is None else
                    torch.from_numpy(log_lik_buf[s0:iteration + 1, b].copy())))
            finished = torch.zeros(B, dtype=torch.bool)
            finished[[rows_list[p] for p in pos]] = True
            selector.end_episode(finished, torch.from_numpy(acc_disc[pos]))
            episode[pos] += 1
            acc[pos] = 0.0
            acc_disc[pos] = 0.0
            discount[pos] = 1.0
            start[pos] = iteration + 1
            again = done & (episode < K)  # live order
            again_t = torch.from_numpy(again)
            begin = torch.zeros(B, dtype=torch.bool)
            begin[rows[again_t]] = True
            selector.begin_episode(begin)
            if again.any():
                state.reset(begin if all_rows else again_t, rows[again_t].tolist())
            keep = ~done | again
            if not keep.all():  # envs that played their K episodes leave the batch
                keep_t = torch.from_numpy(keep)
                live[rows[~keep_t]] = False
                rows = rows[keep_t]
                episode, acc, acc_disc, discount, start = (
                    x[keep] for x in (episode, acc, acc_disc, discount, start))
                rows_list = rows.tolist()
                keep = keep_t
                if not all_rows:
                    state.keep(keep)
                    if transform is not None and hasattr(transform, "keep_rows"):
                        transform.keep_rows(keep)
                    selector.select_rows(rows if rows_list else None)
            yield ended
            if not rows_list:
                return
    finally:
        selector.select_rows(None)
        if not env.is_closed:
            env.close()


#: The done entries of a step: the compacted loop's next input does not carry them.
_DONE_KEYS = ("done", "terminated", "truncated")


class _TensorDictRows:
    """The compacted loop's rows through the modules' tensordict interface: the selector
    called on the tensordict, the transform's ``_step`` and ``_reset``; ``td`` is the next
    step's input."""

    def __init__(self, env, sub_envs, selector, transform):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()  # one full reset, as the collector makes
        self.td = td.exclude(*_DONE_KEYS)
        self.sub_envs, self.selector, self.transform = sub_envs, selector, transform
        self.state_keys = [k for k in getattr(transform, "out_keys", ())
                           if k in self.td.keys(True, True)]
        self.belief_key = getattr(transform, "belief_key", None)
        self.log_likelihood_key = getattr(transform, "log_likelihood_key", None)
        self.log_likelihood = None  # the last step's log P_j, [B, n] (a BeliefTransform's)
        self.B = env.batch_size[0]

    def act(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy index and action of every row."""
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            self.td = self.selector(self.td)
        return self.td.get(self.selector.policy_index_key), self.td.get(self.selector.action_key)

    def advance(self, step: _Step, rows, live, partial) -> torch.Tensor | None:
        """The rows after the sub-envs' ``step``; returns the belief after it (``None``
        without a transform)."""
        td = self.td
        next_td = step.tensordict()
        if partial:
            next_td = _stand_ins(td, next_td, rows, self.B)
        if self.transform is not None:
            next_td = self.transform._step(td, next_td)
            if partial:  # the finished envs' state stays as it was
                mask = live.reshape(self.B, 1)
                for key in self.state_keys:
                    old, new = td.get(key), next_td.get(key)
                    next_td.set(key, torch.where(mask.reshape(self.B, *[1] * (new.ndim - 1)),
                                                 new, old))
        if self.log_likelihood_key is not None:
            self.log_likelihood = next_td.get(self.log_likelihood_key)
        self.td = next_td.exclude("reward", *_DONE_KEYS)
        return None if self.belief_key is None else next_td.get(self.belief_key)

    def reset(self, mask: torch.Tensor, reset_envs: list[int]) -> None:
        self.td = _reset_rows(self.sub_envs, self.transform, self.td, mask, reset_envs)

    def keep(self, keep: torch.Tensor) -> None:
        self.td = self.td[keep]


class _RawRows:
    """The compacted loop's rows as raw tensors: the observation and the belief. The step is
    the transform's own update of the belief (:meth:`~torchrl_bpr.BeliefTransform._update`, the
    math and checks of its ``_step``) and the chosen policies' actions (:class:`_FastActor`),
    without the tensordicts around them; resets go through the transform's ``_reset``. Every
    number is the tensordict path's (:class:`_TensorDictRows`)."""

    def __init__(self, env, sub_envs, selector, transform, actor: _FastActor):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()  # one full reset, as the collector makes
        self.obs = td.get("observation")
        self.belief = None if transform is None else td.get(transform.belief_key)
        self.sub_envs, self.transform, self.actor = sub_envs, transform, actor
        self.B = env.batch_size[0]
        self.action = None
        self.log_likelihood = None  # the last step's log P_j, [B, n]

    def act(self) -> tuple[torch.Tensor, torch.Tensor]:
        index, self.action = self.actor(self.obs, self.belief)
        return index, self.action

    def advance(self, step: _Step, rows, live, partial) -> torch.Tensor | None:
        obs, reward = step.observation, step.reward
        if partial:  # the stand-ins of the finished envs: their observation again, reward 0
            obs = self.obs.index_put((rows,), obs)
            reward = reward.new_zeros((self.B, *reward.shape[1:])).index_put((rows,), reward)
        if self.transform is not None:
            belief, self.log_likelihood = self.transform._update(self.belief, self.obs,
                                                                 self.action, reward, obs)
            if partial:  # the finished envs' belief stays as it was
                belief = torch.where(live.reshape(self.B, 1), belief, self.belief)
            self.belief = belief
        self.obs = obs
        return self.belief

    def reset(self, mask: torch.Tensor, reset_envs: list[int]) -> None:
        """The rows in ``mask`` reset, as :func:`_reset_rows` does for the tensordict path."""
        L = mask.shape[0]
        obs = self.obs.clone()
        obs[mask] = self.sub_envs.reset(reset_envs)
        if self.transform is not None:
            key = self.transform.belief_key
            td_in = TensorDict({key: self.belief, "_reset": mask.reshape(L, 1)}, batch_size=[L])
            reset_td = self.transform._reset(td_in, TensorDict({"observation": obs},
                                                                batch_size=[L]))
            self.belief = torch.where(mask.reshape(L, 1), reset_td.get(key), self.belief)
        self.obs = obs

    def keep(self, keep: torch.Tensor) -> None:
        self.obs = self.obs[keep]
        if self.belief is not None:
            self.belief = self.belief[keep]


class _FastActor:
    """The selector's policy index and the chosen source policies' actions from raw tensors:
    what :class:`~torchrl_bpr.baselines.ReuseSelector`'s ``forward`` (through
    :func:`~torchrl_bpr.selector.act_with`) computes, each chosen policy run once on the rows
    that chose it, from the observation alone.

    :meth:`of` builds it for the selectors and transforms it reproduces, or says why not.
    """

    def __init__(self, selector: ReuseSelector, belief_based: bool):
        self.selector, self.belief_based = selector, belief_based
        self.actions = (selector.actor if belief_based else selector)._actions

    @classmethod
    def of(cls, selector: ReuseSelector, transform) -> _FastActor | str:
        """The fast actor of ``selector`` (whose transform is ``transform``), or the reason
        the raw-tensor step cannot reproduce it."""
        kind = type(selector)
        if isinstance(selector, BeliefSelector):
            actor = type(selector.actor)
            if not (kind.forward is BeliefSelector.forward
                    and kind.current_index is BeliefSelector.current_index
                    and isinstance(selector.actor, BPRActorSelector)
                    and actor.forward is BPRActorSelector.forward
                    and actor.act is BPRActorSelector.act
                    and actor.select_index is BPRActorSelector.select_index):
                return (f"{kind.__name__} overrides how BeliefSelector acts (forward, "
                        "current_index or its actor's)")
            belief_based, policy_in = True, selector.actor._policy_in_keys
        elif isinstance(selector, EpisodicSelector):
            if not (kind.forward is ReuseSelector.forward
                    and kind.current_index is EpisodicSelector.current_index):
                return f"{kind.__name__} overrides forward or current_index"
            belief_based, policy_in = False, selector._policy_in_keys
        else:
            return (f"{kind.__name__} is neither a BeliefSelector nor an EpisodicSelector "
                    "(the selectors whose actions it reproduces)")
        if list(policy_in) != ["observation"]:
            return f"the source policies read {list(policy_in)}, not only 'observation'"
        if transform is not None:
            reason = _raw_transform_reason(transform, selector)
            if reason:
                return reason
        elif belief_based:
            return "a BeliefSelector needs its BeliefTransform"
        return cls(selector, belief_based)

    def __call__(self, obs: torch.Tensor, belief: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(policy index [L], action [L, ...])`` for the rows ``obs`` ``[L, d]``."""
        sel = self.selector
        if self.belief_based:
            index = sel.actor.select_index(belief, sample=sel.actor.selection == "sample")
        else:
            index = sel.index.clone() if sel.rows is None else sel.index[sel.rows]
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return index, self.actions.act_rows(obs, index)


def _raw_transform_reason(transform, selector) -> str | None:
    """Why the raw-tensor step cannot reproduce ``transform``'s ``_step`` (``None``: it can)."""
    if not isinstance(transform, BeliefTransform):
        return f"the transform is a {type(transform).__name__}, not a BeliefTransform"
    if type(transform)._step is not BeliefTransform._step:
        return f"{type(transform).__name__} overrides BeliefTransform._step"
    if transform.update_every != 1:
        return f"update_every={transform.update_every} (the raw step updates every step)"
    lik = transform.likelihood
    keys = {"observation_key": "observation", "action_key": "action"}
    if lik.signal.uses_reward:
        keys["reward_key"] = ("next", "reward")
    if lik.signal.uses_next_observation:
        keys["next_observation_key"] = ("next", "observation")
    wrong = {k: getattr(lik, k) for k, v in keys.items() if getattr(lik, k) != v}
    if wrong:
        return f"the likelihood reads other keys than the env's: {wrong}"
    if getattr(selector, "action_key", "action") != "action":
        return f"the selector writes its action to {selector.action_key!r}, not 'action'"
    belief_key = getattr(selector, "belief_key", transform.belief_key)
    if belief_key != transform.belief_key:
        return (f"the selector reads the belief from {belief_key!r} and the transform writes "
                f"{transform.belief_key!r}")
    return None


def _stand_ins(td, sub_next, rows, B):
    """The ``[B]`` next step of ``model_rows="all"``: the live envs' step at ``rows``; for the
    finished envs, their observation again, reward 0 and not done."""
    out = {}
    for key in ("observation", "reward", "done", "terminated", "truncated"):
        value = sub_next.get(key)
        full = td.get(key) if key == "observation" else value.new_zeros((B, *value.shape[1:]))
        out[key] = full.index_put((rows,), value)
    return TensorDict._new_unsafe(out, batch_size=torch.Size([B]))


def _reset_rows(sub_envs, transform, td, mask, reset_envs):
    """``td`` (the next input) with the rows in ``mask`` reset: their sub-env's (``reset_envs``,
    in row order) reset observation, and what the transform's ``_reset`` sets (the belief)."""
    L = mask.shape[0]
    obs = td.get("observation").clone()
    obs[mask] = sub_envs.reset(reset_envs)
    if transform is None:
        td.set("observation", obs)
        return td
    reset_td = TensorDict({"observation": obs}, batch_size=[L])
    td_in = td.clone(False)
    td_in.set("_reset", mask.reshape(L, 1))
    reset_td = transform._reset(td_in, reset_td)
    out = td.clone(False)
    for key in reset_td.keys(True, True):
        value = reset_td.get(key)
        old = td.get(key, None)
        if old is None or key == "observation":
            out.set(key, value)
        else:
            out.set(key, torch.where(mask.reshape(L, *([1] * (value.ndim - 1))), value, old))
    return out


class _Step:
    """One step of some sub-envs, as torchrl's ``GymWrapper`` reads it: the ``[L, ...]``
    observation and reward tensors, the ended episodes as the envs' flags (the ``[L, 1]`` done
    tensors are made when asked for)."""

    __slots__ = ("observation", "reward", "_terminated", "_truncated", "any_done")

    def __init__(self, observation, reward, terminated: list, truncated: list):
        self.observation, self.reward = observation, reward
        self._terminated, self._truncated = terminated, truncated
        self.any_done = any(terminated) or any(truncated)

    def _flags(self, flags: list) -> torch.Tensor:
        return torch.as_tensor(np.asarray(flags, dtype=np.bool_)).reshape(len(flags), 1)

    @property
    def terminated(self) -> torch.Tensor:
        return self._flags(self._terminated)

    @property
    def truncated(self) -> torch.Tensor:
        return self._flags(self._truncated)

    @property
    def done_rows(self) -> list[int]:
        """The rows whose episode ended."""
        return [i for i, (te, tr) in enumerate(zip(self._terminated, self._truncated))
                if te or tr]

    def tensordict(self) -> TensorDict:
        term, trunc = self.terminated, self.truncated
        return TensorDict._new_unsafe(
            {"observation": self.observation, "reward": self.reward, "done": term | trunc,
             "terminated": term, "truncated": trunc}, batch_size=self.observation.shape[:1])


class _SubEnvs:
    """The gymnasium sub-envs of :func:`make_batched_env`'s vector backend, stepped one by one
    for the live rows only, with the conversions of torchrl's ``GymWrapper`` (and
    ``DoubleToFloat``): the action through the action spec's ``to_numpy``, the observations
    stacked in the observation space's dtype and read in the spec's, the rewards as the
    vector env's float64 and then the reward spec's dtype, ``done = terminated | truncated``."""

    def __init__(self, base: GymWrapper, to_float: bool):
        vec = base._env
        self.envs = list(vec.envs)
        self.obs_np_dtype = vec.single_observation_space.dtype
        self.obs_dtype = base.observation_spec["observation"].dtype
        self.to_float = to_float and self.obs_dtype == torch.float64
        self.reward_dtype = base.reward_spec.dtype
        self.action_spec = base.full_action_spec["action"]

    @classmethod
    def of(cls, env: EnvBase) -> _SubEnvs | None:
        """The sub-envs of ``env`` if it is what :func:`make_batched_env` builds, else ``None``."""
        base, to_float = env, False
        if isinstance(env, TransformedEnv):
            transforms = list(env.transform) if isinstance(env.transform, Compose) \
                else [env.transform]
            if not all(isinstance(t, DoubleToFloat) for t in transforms):
                return None
            base, to_float = env.base_env, bool(transforms)
        if type(base) is not GymWrapper:
            return None
        vec = getattr(base, "_env", None)
        if not (isinstance(vec, gym.vector.SyncVectorEnv)
                and vec.autoreset_mode == gym.vector.AutoresetMode.DISABLED):
            return None
        if (getattr(base, "wrapper_frame_skip", 1) != 1 or base.info_dict_reader
                or set(base.observation_spec.keys(True, True)) != {"observation"}
                or list(base.action_keys) != ["action"] or list(base.reward_keys) != ["reward"]
                or not isinstance(vec.single_action_space, (gym.spaces.Box, gym.spaces.Discrete))
                or len(vec.envs) != base.batch_size[0]):
            return None
        return cls(base, to_float)

    def _observations(self, observations: list) -> torch.Tensor:
        obs = torch.as_tensor(np.stack(observations).astype(self.obs_np_dtype, copy=False),
                              dtype=self.obs_dtype)
        return obs.to(torch.float32) if self.to_float else obs

    def step(self, rows: list[int], action: torch.Tensor) -> _Step:
        """One step of the sub-envs ``rows`` with ``action`` (``[len(rows), ...]``)."""
        actions = self.action_spec.to_numpy(action, safe=False)
        obs, rewards, terminated, truncated = [], [], [], []
        for b, a in zip(rows, actions):
            o, r, term, trunc, _ = self.envs[b].step(a)
            obs.append(o)
            rewards.append(r)
            terminated.append(term)
            truncated.append(trunc)
        reward = torch.as_tensor(np.asarray(rewards, dtype=np.float64),
                                 dtype=self.reward_dtype).reshape(len(rows), 1)
        return _Step(self._observations(obs), reward, terminated, truncated)

    def reset(self, rows: list[int]) -> torch.Tensor:
        """The reset observations of the sub-envs ``rows`` (``options={}``, as the vector env's
        partial reset passes)."""
        return self._observations([self.envs[b].reset(seed=None, options={})[0] for b in rows])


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
