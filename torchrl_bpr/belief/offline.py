"""The belief along a stored rollout, offline: what :meth:`BeliefTransform.forward
<torchrl_bpr.BeliefTransform.forward>` computes, step by step as the transform would have online."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from .keys import _as_tuple

__all__ = ["filter_rollout"]


def filter_rollout(belief: Transform, tensordict: TensorDictBase) -> TensorDictBase:
    """Write the belief of the :class:`~torchrl_bpr.BeliefTransform` ``belief`` along the
    rollout ``tensordict`` (a dimension named ``"time"``), as its ``forward`` documents."""
    names = list(tensordict.names)
    if "time" not in names:
        raise ValueError(
            "BeliefTransform offline: one dimension of the tensordict must be named 'time' "
            "(env.rollout names it; or call tensordict.refine_names(..., 'time'))")
    time_dim = names.index("time")
    lik = belief.likelihood
    missing = [k for k in lik.in_keys if tensordict.get(k, None) is None]
    if missing:
        raise KeyError(f"BeliefTransform offline: the rollout lacks the keys {missing}")
    steps = tensordict.transpose(time_dim, -1) if time_dim != tensordict.batch_dims - 1 \
        else tensordict
    action = steps.get(lik.action_key)
    # stacklevel: a skipped transition's warning names the frame of forward, as it always did
    log_lik, ok = belief._score(
        steps.get(lik.observation_key), action,
        steps.get(lik.reward_key, None) if lik.signal.uses_reward else None,
        steps.get(lik.next_observation_key, None) if lik.signal.uses_next_observation
        else None, belief.prior.dtype, stacklevel=4)  # [*B, T, n]
    if lik.signal.discrete and lik.signal.is_one_hot(action, log_lik.shape[:-1]):
        valid = lik.signal.valid_one_hot(action)
        if not bool(valid.all()):
            raise lik.signal.one_hot_error(action, valid)
    top = log_lik.max() if log_lik.numel() else torch.zeros(())
    if torch.isnan(top) | (top == float("inf")):
        raise ValueError(f"the likelihood returned NaN or +inf for finite inputs: {log_lik}")
    done = steps.get(belief._env_keys()[1], None)
    before, after = _filter(belief, log_lik, ok, done)
    out = {belief.belief_key: before, ("next", *_as_tuple(belief.belief_key)): after,
           ("next", *_as_tuple(belief.log_likelihood_key)): log_lik}
    for key, value in out.items():
        if time_dim != tensordict.batch_dims - 1:
            value = value.transpose(time_dim, -2)
        tensordict.set(key, value)
    return tensordict


def _filter(belief: Transform, log_lik: torch.Tensor, ok: torch.Tensor | None,
            done: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The beliefs before and after each step (``[*B, T, n]``) of the scored steps ``log_lik``
    (``ok``: the finite ones, ``None`` when all are; ``done``: where the episodes end)."""
    batch, T, n = log_lik.shape[:-2], log_lik.shape[-2], belief.num_tasks
    prior = belief.prior.expand(*batch, n)
    state = prior.clone()
    pending = torch.zeros_like(state) if belief.update_every > 1 else None
    count = (torch.zeros((*batch, 1), dtype=torch.int64, device=state.device)
             if belief.update_every > 1 else None)
    before, after = [], []
    for t in range(T):
        before.append(state)
        step_done = None if done is None else done[..., t, :].reshape(*batch, 1).bool()
        state, pending, count = belief._advance(
            state, log_lik[..., t, :], None if ok is None else ok[..., t], pending, count,
            step_done)
        after.append(state)
        if step_done is not None and not belief.carry_over:
            state = torch.where(step_done, prior, state)
            if belief.update_every > 1:
                pending = torch.where(step_done, torch.zeros_like(pending), pending)
                count = torch.where(step_done, torch.zeros_like(count), count)
    if not T:
        return log_lik, log_lik
    return torch.stack(before, -2), torch.stack(after, -2)
