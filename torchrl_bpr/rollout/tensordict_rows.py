"""The compacted loop's step through the modules' tensordict interface (``fast=False``).

The selector is called on the tensordict, the transform's ``_step`` and ``_reset`` update it:
the modules as a torchrl rollout runs them, on the rows of the envs still in the batch. It is
the reference of the raw-tensor step (:mod:`torchrl_bpr.rollout.fast`), which
``tests/test_fast_loop.py`` checks against it bit for bit.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType
from torchrl.envs.utils import set_exploration_type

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

    def advance(self, step, rows, live, partial) -> torch.Tensor | None:
        """The rows after the sub-envs' ``step`` (the sub-envs' ``_Step``); returns the belief
        after it (``None`` without a transform)."""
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
