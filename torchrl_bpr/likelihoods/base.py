"""What every transition-likelihood module shares: keys, input checks, batching over tasks."""

from __future__ import annotations

import abc
from typing import Any, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .._config import Config
from .signal import TransitionSignal

#: The keyword arguments of every likelihood that are tensordict keys, not settings.
KEY_ARGS = ("observation_key", "action_key", "reward_key", "next_observation_key", "out_key")


class TransitionLikelihood(TensorDictModuleBase, abc.ABC):
    """The observation model of all n source tasks: ``log P_j(y | x)`` for every task j at once.

    Subclasses hold one model per source task and implement :meth:`_log_likelihood_xy`
    (x ``[M, input_dim]``, y ``[M, target_dim]`` -> ``[M, n]``), the per-task state
    (:meth:`task_state`, ``fit_task``) and :meth:`expand`.

    As a TensorDictModule it reads ``observation``, ``action``, ``("next", "reward")`` and
    ``("next", "observation")`` (those the signal uses) and writes
    ``("next", "transition_log_likelihood")`` with shape ``[*B, n]``.

    Its settings are a frozen :attr:`config_class` dataclass (:meth:`config`), given as
    ``config=`` or, field by field, as keywords.
    """

    kind: str = ""
    #: The settings that change how an observed y is scored but not the fitted task states
    #: (models that differ only in them share one fit).
    scoring_fields: tuple[str, ...] = ()
    #: The frozen dataclass of the settings shared by all tasks.
    config_class: type[Config] = Config
    _config: Config

    def __init__(
        self,
        signal: TransitionSignal,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        next_observation_key: NestedKey = ("next", "observation"),
        out_key: NestedKey = ("next", "transition_log_likelihood"),
    ):
        super().__init__()
        if not isinstance(signal, TransitionSignal):
            raise TypeError(f"signal must be a TransitionSignal, got {type(signal).__name__}")
        self.signal = signal
        self.observation_key = observation_key
        self.action_key = action_key
        self.reward_key = reward_key
        self.next_observation_key = next_observation_key
        in_keys = [observation_key, action_key]
        if signal.uses_reward:
            in_keys.append(reward_key)
        if signal.uses_next_observation:
            in_keys.append(next_observation_key)
        self.in_keys = in_keys
        self.out_keys = [out_key]

    # -- per-task models -----------------------------------------------------------------
    @property
    @abc.abstractmethod
    def num_tasks(self) -> int: ...

    @abc.abstractmethod
    def task_state(self, index: int) -> dict[str, Any]:
        """Everything that defines task ``index``'s model (tensors and plain values)."""

    def config(self) -> Config:
        """The settings shared by all tasks (with the task states, they rebuild the module)."""
        return self._config

    @abc.abstractmethod
    def expand(self, model: TensorDictBase | dict) -> TransitionLikelihood:
        """Add one source task, from its transition data or its task state, in place.

        The existing tasks' models are not refitted or changed. Returns ``self``.
        """

    @classmethod
    def from_task_states(
        cls, signal: TransitionSignal, states: Sequence[dict], *, config: Config | None = None,
        **kwargs,
    ) -> TransitionLikelihood:
        """The module of the given task states (:meth:`task_state`) and settings."""
        return cls(signal, states, config=config, **kwargs)

    @classmethod
    def _split_settings(
        cls, config: Config | None, kwargs: dict[str, Any]
    ) -> tuple[Config, dict[str, Any]]:
        """``(config, tensordict keys)`` from ``config=`` or the settings given as keywords."""
        fields = cls.config_class.field_names()
        unknown = sorted(k for k in kwargs if k not in fields and k not in KEY_ARGS)
        if unknown:
            raise TypeError(f"{cls.__name__} got unknown keyword arguments {unknown}; the "
                            f"settings are {list(fields)} and the keys {list(KEY_ARGS)}")
        settings = {k: v for k, v in kwargs.items() if k in fields}
        keys = {k: v for k, v in kwargs.items() if k in KEY_ARGS}
        return cls.config_class.resolve(config, settings), keys

    @property
    def transition_keys(self) -> dict[str, NestedKey]:
        """The keys the transitions are read from, as :meth:`TransitionSignal.split` takes them."""
        return {"observation_key": self.observation_key, "action_key": self.action_key,
                "reward_key": self.reward_key, "next_observation_key": self.next_observation_key}

    # -- evaluation ----------------------------------------------------------------------
    @abc.abstractmethod
    def _log_likelihood_xy(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """x ``[M, input_dim]``, y ``[M, target_dim]`` -> ``[M, n]``."""

    def transition_xy(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor | None = None,
        next_observation: torch.Tensor | None = None,
        *,
        check_one_hot: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The regression pair of a transition: x ``[*B, input_dim]``, y ``[*B, target_dim]``
        (``check_one_hot``: see :meth:`TransitionSignal.inputs`)."""
        x = self.signal.inputs(observation, action, dtype=self._dtype, check_one_hot=check_one_hot)
        y = self.signal.targets_of(observation, reward, next_observation, dtype=self._dtype)
        return x, y

    def log_likelihood_xy(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log P_j(y | x)`` for every task j: ``[*B, n]`` from x ``[*B, input_dim]``, y ``[*B, target_dim]``."""
        batch = x.shape[:-1]
        out = self._log_likelihood_xy(x.reshape(-1, x.shape[-1]), y.reshape(-1, y.shape[-1]))
        return out.reshape(*batch, self.num_tasks)

    def log_likelihood_from(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor | None = None,
        next_observation: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``log P_j(y | x)`` for every task j, from the transition's tensors: ``[*B, n]``."""
        return self.log_likelihood_xy(*self.transition_xy(observation, action, reward, next_observation))

    def log_likelihood(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log P_j(y | x)`` for the transitions in ``tensordict``: ``[*B, n]``."""
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(
                f"{type(self).__name__} needs the keys {missing}, not found in the tensordict "
                f"(it has {sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))})"
            )
        return self.log_likelihood_from(
            tensordict.get(self.observation_key),
            tensordict.get(self.action_key),
            tensordict.get(self.reward_key, None),
            tensordict.get(self.next_observation_key, None),
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.log_likelihood(tensordict))
        return tensordict

    _dtype = torch.float64

    @staticmethod
    def _check_not_empty(states: Sequence) -> None:
        if len(states) == 0:
            raise ValueError(
                "a transition likelihood needs at least one source task; the library is empty"
            )


def standardisation(t: torch.Tensor, *, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and scale of ``t`` ``[N, d]``; a feature (near) constant in the data
    keeps scale 1.

    A task's data can hold features that never vary: the goal, which is in the MuJoCo
    observations, or contact forces of bodies that never touch anything. Dividing by their
    ~0 std would blow up any other value by 1e6 (log-likelihoods of -1e12 on the other tasks'
    data), so, as scikit-learn's StandardScaler, such features are only centred.

    Examples:
        >>> import torch
        >>> standardisation(torch.tensor([[1.0, 5.0], [3.0, 5.0]]))
        (tensor([2., 5.]), tensor([1., 1.]))
    """
    std = t.std(0, unbiased=False)
    return t.mean(0), torch.where(std > eps, std, torch.ones_like(std))


def _split_keys(keys: dict) -> dict:
    """The transition keys among a likelihood's key arguments (``out_key`` is not read)."""
    return {k: v for k, v in keys.items() if k != "out_key"}
