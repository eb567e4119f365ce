"""The observation signal: which parts of a transition (s, a, r, s') a transition model sees.

The paper fits P_j(y | x) with x = (s, a) and y a chosen part of (r, s'): (s, a, r) on 2-D
Navigation and Humanoid, (s, a, s') on CartPole and LunarLander, (s, a, r, s') on Ant.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import NestedKey, TensorDictBase

_TARGETS = ("reward", "next_observation")


@dataclass(frozen=True)
class TransitionSignal:
    """How a transition becomes a regression pair (x, y).

    Args:
        observation_dim: size of the (flat) observation.
        action_dim: size of the continuous action, or the number of discrete actions.

    Keyword Args:
        targets: the parts of the transition that form y, in order: any of ``"reward"`` and
            ``"next_observation"``.
        discrete: discrete actions enter x one-hot. Both a one-hot action (torchrl's default
            for ``GymEnv("CartPole-v1")``) and an integer index are accepted.
        delta: the next-observation target is ``s' - s`` rather than ``s'`` (easier to fit with
            a zero-mean GP; it changes no likelihood ordering for a fixed ``s``).

    Examples:
        >>> import torch
        >>> sig = TransitionSignal(2, 2, targets=("reward",))
        >>> sig.input_dim, sig.target_dim
        (4, 1)
        >>> sig.targets_of(torch.zeros(2), torch.tensor([-3.0]), torch.ones(2))
        tensor([-3.])
    """

    observation_dim: int
    action_dim: int
    targets: tuple[str, ...] = ("reward", "next_observation")
    discrete: bool = False
    delta: bool = True

    def __post_init__(self):
        object.__setattr__(self, "targets", tuple(self.targets))
        if self.observation_dim < 1 or self.action_dim < 1:
            raise ValueError(
                f"observation_dim and action_dim must be positive, got {self.observation_dim}, "
                f"{self.action_dim}"
            )
        if not self.targets or any(t not in _TARGETS for t in self.targets):
            raise ValueError(f"targets must be a non-empty subset of {_TARGETS}, got {self.targets}")
        if len(set(self.targets)) != len(self.targets):
            raise ValueError(f"targets repeat an entry: {self.targets}")

    @property
    def input_dim(self) -> int:
        return self.observation_dim + self.action_dim

    @property
    def target_dim(self) -> int:
        return sum(1 if t == "reward" else self.observation_dim for t in self.targets)

    @property
    def uses_reward(self) -> bool:
        return "reward" in self.targets

    @property
    def uses_next_observation(self) -> bool:
        return "next_observation" in self.targets

    def to_dict(self) -> dict:
        return {**asdict(self), "targets": list(self.targets)}

    @classmethod
    def from_dict(cls, d: dict) -> TransitionSignal:
        return cls(**d)

    # -- tensors -> (x, y) ---------------------------------------------------------------
    def _check_observation(self, name: str, obs: torch.Tensor) -> None:
        if obs.ndim == 0 or obs.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{name} has shape {tuple(obs.shape)}: the signal expects a last dimension of "
                f"{self.observation_dim} (observation_dim)"
            )

    def is_one_hot(self, action: torch.Tensor, batch: torch.Size) -> bool:
        """Whether ``action`` of a discrete signal comes one-hot (``[*B, n]``), not as an index."""
        return action.shape == (*batch, self.action_dim) and not (
            self.action_dim == 1 and not action.is_floating_point())

    @staticmethod
    def valid_one_hot(action: torch.Tensor) -> torch.Tensor:
        """``[*B]`` rows of a one-hot ``action`` that hold a single 1 and 0 elsewhere."""
        return ((action == 0) | (action == 1)).all(-1) & (action.sum(-1) == 1)

    @staticmethod
    def one_hot_error(action: torch.Tensor, valid: torch.Tensor) -> ValueError:
        return ValueError(
            f"discrete action is not a valid one-hot (a single 1, the rest 0) in "
            f"{int((~valid).sum())} of {valid.numel()} rows, e.g. {action[~valid][0].tolist()}")

    def inputs(self, observation: torch.Tensor, action: torch.Tensor, dtype=None, *,
               check_one_hot: bool = True) -> torch.Tensor:
        """x = (s, a) with shape ``[*B, input_dim]``; a discrete action is one-hot encoded.

        ``check_one_hot=False`` leaves the validity of a one-hot action to the caller (the belief
        transform folds it into the one host sync of its step)."""
        self._check_observation("observation", observation)
        batch = observation.shape[:-1]
        dtype = dtype or (observation.dtype if observation.is_floating_point() else torch.float32)
        if self.discrete:
            if self.is_one_hot(action, batch):
                action = action.to(dtype)  # already one-hot
                if check_one_hot:
                    valid = self.valid_one_hot(action)
                    if not bool(valid.all()):
                        raise self.one_hot_error(action, valid)
            elif action.shape in (batch, (*batch, 1)) and not action.is_floating_point():
                index = action.reshape(batch).long()
                if index.numel() and (index.min() < 0 or index.max() >= self.action_dim):
                    raise ValueError(
                        f"discrete action index out of range [0, {self.action_dim}): "
                        f"{index.min().item()}..{index.max().item()}"
                    )
                action = torch.nn.functional.one_hot(index, self.action_dim).to(dtype)
            else:
                raise ValueError(
                    f"action has shape {tuple(action.shape)} and dtype {action.dtype}: expected a "
                    f"one-hot [*B, {self.action_dim}] or an integer index [*B] for batch {tuple(batch)}"
                )
        elif action.shape != (*batch, self.action_dim):
            raise ValueError(
                f"action has shape {tuple(action.shape)}: expected {(*batch, self.action_dim)} "
                f"(batch {tuple(batch)}, action_dim {self.action_dim})"
            )
        if observation.dtype == action.dtype:  # one conversion of the pair: the same numbers
            return torch.cat([observation, action], dim=-1).to(dtype)
        return torch.cat([observation.to(dtype), action.to(dtype)], dim=-1)

    def targets_of(
        self,
        observation: torch.Tensor,
        reward: torch.Tensor | None,
        next_observation: torch.Tensor | None,
        dtype=None,
    ) -> torch.Tensor:
        """y with shape ``[*B, target_dim]``, in the order of ``targets``."""
        self._check_observation("observation", observation)
        batch = observation.shape[:-1]
        dtype = dtype or (observation.dtype if observation.is_floating_point() else torch.float32)
        parts = []
        for t in self.targets:
            if t == "reward":
                if reward is None:
                    raise KeyError("the signal uses the reward but none was given")
                if reward.shape == batch:
                    reward = reward.unsqueeze(-1)
                if reward.shape != (*batch, 1):
                    raise ValueError(
                        f"reward has shape {tuple(reward.shape)}: expected {(*batch, 1)} or {tuple(batch)}"
                    )
                parts.append(reward.to(dtype))
            else:
                if next_observation is None:
                    raise KeyError("the signal uses the next observation but none was given")
                self._check_observation("next observation", next_observation)
                if next_observation.shape != observation.shape:
                    raise ValueError(
                        f"next observation has shape {tuple(next_observation.shape)} but the "
                        f"observation has {tuple(observation.shape)}"
                    )
                nxt = next_observation.to(dtype)
                parts.append(nxt - observation.to(dtype) if self.delta else nxt)
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def split(
        self,
        transitions: TensorDictBase,
        dtype=None,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        next_observation_key: NestedKey = ("next", "observation"),
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(x, y) of a dataset of transitions (a tensordict with batch ``[N]``), read from the
        given keys (a likelihood passes the keys it was built with)."""
        keys = [observation_key, action_key]
        if self.uses_reward:
            keys.append(reward_key)
        if self.uses_next_observation:
            keys.append(next_observation_key)
        missing = [k for k in keys if k not in transitions.keys(include_nested=True)]
        if missing:
            raise KeyError(f"transition data lacks the keys {missing} needed by the signal {self}")
        if transitions.batch_dims != 1:
            raise ValueError(
                f"transition data must have one batch dimension [N], got {tuple(transitions.batch_size)}"
            )
        obs = transitions.get(observation_key)
        x = self.inputs(obs, transitions.get(action_key), dtype=dtype)
        y = self.targets_of(
            obs,
            transitions.get(reward_key, None) if self.uses_reward else None,
            transitions.get(next_observation_key, None) if self.uses_next_observation else None,
            dtype=dtype,
        )
        return x, y
