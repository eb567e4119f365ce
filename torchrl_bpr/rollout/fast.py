"""The episode loop's fast paths, each the same numbers as the reference path it replaces.

:func:`~torchrl_bpr.rollout.play_episodes` runs them where they apply while
:func:`~torchrl_bpr.rollout.fast_paths` is on (the default); off, or with ``compact=False``,
it runs its reference path, a torchrl ``Collector`` over every env of the batch. Each
comparison runs both paths in one process on the same inputs.

- The compacted loop (``compact``, :func:`_compacted_loop`) replaces the full-batch loop
  (the ``Collector``, in which the envs that are done keep stepping until the slowest env has
  finished). At each batched step it steps only the sub-envs whose K episodes are not over
  (an env that finishes its K-th episode leaves the batch; one that finishes an earlier
  episode is reset and goes on), calling each gymnasium sub-env of
  :func:`~torchrl_bpr.rollout.make_batched_env`'s vector backend directly (:class:`_SubEnvs`,
  :class:`_Step`: the conversions torchrl's ``GymWrapper`` applies) and the transform's
  ``_step`` / ``_reset`` itself. Each env's trajectory does not depend on the others' (each
  sub-env has its own random generator) and the selector's hooks see the same masks at the
  same steps. What would differ are the last bits of the models' outputs: a float matrix
  product gives a row results that depend on the batch size (on nav2d about one row in ten of
  a GP log-likelihood batch, and a few policy actions in a hundred, change by an ulp between
  batch sizes). So with ``model_rows="all"`` the policies and the observation model still see
  all B rows, those of the finished envs frozen (their last observation and belief, their
  last policy choice, a stand-in step whose update is dropped): every number is then the
  full-batch loop's, where an env's later choices do not change after it finished (an
  episodic method's never do; "ours"'s frozen belief keeps its last argmax, which the
  full-batch loop's continuing belief may leave in the rare run whose belief never settles).
  ``model_rows="live"`` drops those rows from the model calls too
  (:meth:`~torchrl_bpr.baselines.ReuseSelector.select_rows`,
  :meth:`~torchrl_bpr.BeliefTransform.keep_rows`): cheaper where the observation model
  dominates, the same results up to those last bits; ``selection="sample"`` then draws for
  the acting rows only (the same distribution, other draws). Proven by
  ``tests/test_compaction.py``: every method's reuse run on nav2d and cartpole, bit for bit
  against the full-batch loop and within the determinism contract against a recorded one;
  the loop's choice and stats; every family's vector backend compacts.
- The raw-tensor step (``fast``, :class:`_RawRows`) replaces the compacted loop's tensordict
  step (:class:`~torchrl_bpr.rollout.tensordict_rows._TensorDictRows`): the transform's update
  on the observation, action, reward and next observation tensors
  (:meth:`~torchrl_bpr.BeliefTransform._update`: the same likelihood call, the same
  :func:`~torchrl_bpr.bayes_update` with the same evidence cap, floor and temperature, the
  same checks and errors as its ``_step``); resets still go through the transform's
  ``_reset``, so ``carry_over``, the prior and the rule-out warning behave as online.
- Its actor (:class:`_FastActor`) replaces the selector's ``forward``: the policy index, and
  the action of each chosen source policy on the rows that chose it (as
  :func:`~torchrl_bpr.selector.act_with`), from the observation tensor. The policies run as
  plain functions of it through the selector's own ``_PolicyActions``, which stays in
  :mod:`torchrl_bpr.selector`: the selectors' ``forward`` uses it too.

  The raw step and its actor apply to a :class:`~torchrl_bpr.baselines.BeliefSelector` or an
  :class:`~torchrl_bpr.baselines.EpisodicSelector` (every baseline) that keeps the base
  class's ``forward`` and ``current_index``, whose source policies read ``"observation"``
  only, with no transform or a :class:`~torchrl_bpr.BeliefTransform` (that keeps its
  ``_step``) with ``update_every=1`` and a likelihood on the env's keys; anything else runs
  the tensordict step (``fast=None``) or is refused (``fast=True``, with the reason). Proven
  by ``tests/test_fast_loop.py``: returns, beliefs, policy indices and log-likelihoods
  against the ``Collector`` loop and the tensordict step on nav2d (every method) and
  cartpole, the refusals, grad mode; and each policy's function against its module.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    ExplorationType,
    GymWrapper,
    TransformedEnv,
)
from torchrl.envs.utils import set_exploration_type

from ..belief import BeliefTransform
from ..reuse_selector import BeliefSelector, EpisodicSelector, ReuseSelector
from ..selector import BPRActorSelector
from .records import EpisodeEnd
from .tensordict_rows import _TensorDictRows


def _choose_paths(env: EnvBase, selector: ReuseSelector, transform, compact: bool | None,
            fast: bool | None) -> tuple[_SubEnvs | None, _FastActor | None]:
    """The fast paths that run: the sub-envs of the compacted loop (``None``: the full-batch
    loop) and the raw step's actor (``None``: the tensordict step). ``compact`` and ``fast`` are
    :func:`~torchrl_bpr.rollout.play_episodes`'s, already resolved by the switch; a ``True``
    whose fast path does not apply is a ``ValueError``."""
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
    return envs_, actor


# Acting only, no graph through the policies or the model. As a decorator of a generator,
# no_grad holds while the loop runs, not across its yields: the caller keeps its grad mode.
@torch.no_grad()
def _compacted_loop(env, sub_envs, selector, transform, K, gamma, belief_key, limit, stats,
                    model_rows, fast, log_key=None):
    """Only the envs whose K episodes are not over step (see the module's docstring).

    The per-env records (:class:`_LiveEnvs`) are kept in live order and shrink with the
    batch; the policy indices and beliefs go to ``[steps, B]`` buffers (:class:`_Columns`),
    from which each finished episode takes its column. With ``model_rows="all"`` the selector
    and the transform act on all B rows: a finished env's row stays as it was (its
    observation, its belief, its last policy choice), and its step is a stand-in (the same
    observation, reward 0, not done) whose belief update is dropped. ``fast`` (a
    :class:`_FastActor`) runs the step on raw tensors (:class:`_RawRows`), else through the
    tensordicts (:class:`~torchrl_bpr.rollout.tensordict_rows._TensorDictRows`).
    """
    B = env.batch_size[0]
    all_rows = model_rows == "all"
    state = (_RawRows(env, sub_envs, selector, transform, fast) if fast is not None
             else _TensorDictRows(env, sub_envs, selector, transform))
    live = _LiveEnvs(B)
    columns = _Columns(B, belief_key is not None, log_key is not None)
    selector.select_rows(None)
    try:
        for iteration in range(limit + 1):
            if iteration >= limit:
                raise RuntimeError(f"the episode loop ran {limit} steps without finishing {K} "
                                   "episodes")
            L = len(live.rows_list)
            partial = all_rows and L < B
            index, action = state.act()
            step = sub_envs.step(live.rows_list, action[live.rows] if partial else action)
            belief = state.advance(step, live.rows, live.mask, partial)
            stats["iterations"] = iteration + 1
            stats["executed_steps"] += L
            live.add(step.reward.numpy().reshape(L).astype(np.float64), gamma)
            columns.write(iteration, live, partial, index, belief,
                          state.log_likelihood if log_key is not None else None)
            if not step.any_done:
                continue
            pos = step.done_rows
            ended = [live.episode_end(p, iteration, columns) for p in pos]
            finished = torch.zeros(B, dtype=torch.bool)
            finished[[live.rows_list[p] for p in pos]] = True
            selector.end_episode(finished, torch.from_numpy(live.acc_disc[pos]))
            live.next_episode(pos, iteration)
            _go_on_or_leave(live, pos, K, selector, state, transform, all_rows)
            yield ended
            if not live.rows_list:
                return
    finally:
        selector.select_rows(None)
        if not env.is_closed:
            env.close()


def _go_on_or_leave(live, pos, K, selector, state, transform, all_rows) -> None:
    """After the episodes of the live rows ``pos`` ended: the envs with episodes to go begin
    the next one (reset), the others leave the batch (and, under ``model_rows="live"``, the
    models' rows)."""
    B = live.mask.shape[0]
    done = np.zeros(len(live.rows_list), dtype=np.bool_)
    done[pos] = True
    again = done & (live.episode < K)  # live order
    again_t = torch.from_numpy(again)
    begin = torch.zeros(B, dtype=torch.bool)
    begin[live.rows[again_t]] = True
    selector.begin_episode(begin)
    if again.any():
        state.reset(begin if all_rows else again_t, live.rows[again_t].tolist())
    keep = ~done | again
    if not keep.all():  # envs that played their K episodes leave the batch
        keep = live.keep(keep)
        if not all_rows:
            state.keep(keep)
            if transform is not None and hasattr(transform, "keep_rows"):
                transform.keep_rows(keep)
            selector.select_rows(live.rows if live.rows_list else None)


class _LiveEnvs:
    """The envs still in the batch (``rows``, ascending, also as ``rows_list``; ``mask``:
    ``[B]``) and, in their order, each one's episode index, return, discounted return,
    discount and episode start. The records are numpy arrays: a step's few float64 adds and
    products on them are the torch ones' IEEE results at a fraction of a torch op's
    dispatch."""

    _RECORDS = ("episode", "acc", "acc_disc", "discount", "start")

    def __init__(self, B: int):
        self.rows = torch.arange(B)
        self.rows_list = list(range(B))
        self.mask = torch.ones(B, dtype=torch.bool)
        self.episode = np.zeros(B, dtype=np.int64)
        self.acc = np.zeros(B, dtype=np.float64)
        self.acc_disc = np.zeros(B, dtype=np.float64)
        self.discount = np.ones(B, dtype=np.float64)
        self.start = np.zeros(B, dtype=np.int64)

    def add(self, reward: np.ndarray, gamma: float) -> None:
        """One step's ``[L]`` float64 rewards."""
        self.acc += reward
        self.acc_disc += self.discount * reward
        self.discount *= gamma

    def episode_end(self, p: int, iteration: int, columns: _Columns) -> EpisodeEnd:
        """The record of the episode of live row ``p`` that ended at ``iteration``."""
        b, s0 = self.rows_list[p], int(self.start[p])
        index, belief, log_likelihood = columns.of(b, s0, iteration + 1)
        return EpisodeEnd(env=b, episode=int(self.episode[p]), ret=float(self.acc[p]),
                          discounted=float(self.acc_disc[p]), length=iteration + 1 - s0,
                          first_step=s0, policy_index=index, belief=belief,
                          log_likelihood=log_likelihood)

    def next_episode(self, pos: list[int], iteration: int) -> None:
        """The live rows ``pos`` start their next episode after ``iteration``."""
        self.episode[pos] += 1
        self.acc[pos] = 0.0
        self.acc_disc[pos] = 0.0
        self.discount[pos] = 1.0
        self.start[pos] = iteration + 1

    def keep(self, keep: np.ndarray) -> torch.Tensor:
        """Only the live rows ``keep`` (``[L]``, live order) stay; returns it as a tensor."""
        keep_t = torch.from_numpy(keep)
        self.mask[self.rows[~keep_t]] = False
        self.rows = self.rows[keep_t]
        for name in self._RECORDS:
            setattr(self, name, getattr(self, name)[keep])
        self.rows_list = self.rows.tolist()
        return keep_t


class _Columns:
    """The ``[steps, B]`` policy indices (and ``[steps, B, n]`` beliefs and log-likelihoods) of
    the compacted loop, ``-1`` / NaN where an env did not step; each finished episode takes its
    column. numpy too: a row's write costs less."""

    def __init__(self, B: int, belief: bool, log_likelihood: bool):
        self.B = B
        self.index = np.full((64, B), -1, dtype=np.int64)
        self.record_belief, self.record_log_likelihood = belief, log_likelihood
        self.belief = None  # made at the first step, when n is known
        self.log_likelihood = None

    def _grow(self, iteration: int) -> None:
        if iteration >= self.index.shape[0]:  # double the buffers
            self.index = np.concatenate([self.index, np.full_like(self.index, -1)])
            if self.belief is not None:
                self.belief = np.concatenate([self.belief, np.full_like(self.belief, math.nan)])
            if self.log_likelihood is not None:
                self.log_likelihood = np.concatenate([self.log_likelihood,
                                                      np.full_like(self.log_likelihood,
                                                                   math.nan)])

    def _new(self, width: int) -> np.ndarray:
        return np.full((self.index.shape[0], self.B, width), math.nan, dtype=np.float64)

    def write(self, iteration: int, live: _LiveEnvs, partial: bool, index: torch.Tensor,
              belief: torch.Tensor | None, log_likelihood: torch.Tensor | None) -> None:
        """Step ``iteration``'s policy index, belief and log-likelihood of the live envs
        (``partial``: the tensors hold all B rows, the finished envs' too)."""
        self._grow(iteration)
        rows, rows_list = live.rows, live.rows_list
        full = len(rows_list) == self.B
        index = index.reshape(-1)
        if full:
            self.index[iteration] = index.numpy()
        else:
            self.index[iteration, rows_list] = (index[rows] if partial else index).numpy()
        if self.record_belief:
            belief = belief.reshape(belief.shape[0], -1)
            belief = belief[rows] if partial else belief
            if self.belief is None:
                self.belief = self._new(belief.shape[-1])
            if full:  # (a float64 copy, as .to(torch.float64))
                self.belief[iteration] = belief.numpy()
            else:
                self.belief[iteration, rows_list] = belief.numpy()
        if self.record_log_likelihood:
            log_lik = log_likelihood.reshape(log_likelihood.shape[0], -1).to(torch.float64)
            log_lik = log_lik[rows] if partial else log_lik
            if self.log_likelihood is None:
                self.log_likelihood = self._new(log_lik.shape[-1])
            self.log_likelihood[iteration, rows_list] = log_lik.numpy()

    def of(self, b: int, start: int, stop: int) -> tuple:
        """Env ``b``'s policy indices, beliefs (or ``None``) and log-likelihoods (or ``None``)
        of the steps ``start`` to ``stop - 1``."""
        return (torch.from_numpy(self.index[start:stop, b].copy()),
                None if not self.record_belief else
                torch.from_numpy(self.belief[start:stop, b].copy()),
                None if not self.record_log_likelihood else
                torch.from_numpy(self.log_likelihood[start:stop, b].copy()))


class _RawRows:
    """The compacted loop's rows as raw tensors: the observation and the belief. The step is
    the transform's own update of the belief (:meth:`~torchrl_bpr.BeliefTransform._update`, the
    math and checks of its ``_step``) and the chosen policies' actions (:class:`_FastActor`),
    without the tensordicts around them; resets go through the transform's ``_reset``. Every
    number is the tensordict path's
    (:class:`~torchrl_bpr.rollout.tensordict_rows._TensorDictRows`)."""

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
        """The rows in ``mask`` reset, as
        :func:`~torchrl_bpr.rollout.tensordict_rows._reset_rows` does for the tensordict
        path."""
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
    """The gymnasium sub-envs of :func:`~torchrl_bpr.rollout.make_batched_env`'s vector
    backend, stepped one by one for the live rows only, with the conversions of torchrl's
    ``GymWrapper`` (and ``DoubleToFloat``): the action through the action spec's ``to_numpy``,
    the observations stacked in the observation space's dtype and read in the spec's, the
    rewards as the vector env's float64 and then the reward spec's dtype,
    ``done = terminated | truncated``."""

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
        """The sub-envs of ``env`` if it is what :func:`~torchrl_bpr.rollout.make_batched_env`
        builds, else ``None``."""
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

