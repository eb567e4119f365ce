"""What every transition-likelihood module shares: keys, input checks, batching over tasks."""

from __future__ import annotations

import abc
from typing import Any, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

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

    It is a torch module like torchrl's: the task states are its buffers (``tasks.<j>.<name>``
    in ``state_dict()``, an MLP's layer lists as ``tasks.<j>.weights.<i>``), ``load_state_dict``
    takes the states of as many tasks of the same shapes and rebuilds what is computed from
    them, and ``.to(device)`` (or ``.cuda()``, ``.cpu()``) moves every tensor it holds, the
    cached factors and stacked weights too; the outputs are on that device. Its precision is
    the model's (float64 for the GP, float32 for the MLP, whatever the inputs' dtype): a
    ``.to(dtype)`` that would change it raises ``TypeError``.

    Examples:
        >>> from torchrl_bpr.experiments import toy_library
        >>> lik = toy_library(samples=20).likelihood()
        >>> sorted(k for k in lik.state_dict() if k.startswith("tasks.0."))
        ['tasks.0.lengthscale', 'tasks.0.noise', 'tasks.0.outputscale', 'tasks.0.train_x', 'tasks.0.train_y']
        >>> lik.to("meta").tasks[0].train_x.device
        device(type='meta')
    """

    kind: str = ""
    #: The settings that change how an observed y is scored but not the fitted task states
    #: (models that differ only in them share one fit).
    scoring_fields: tuple[str, ...] = ()
    #: The frozen dataclass of the settings shared by all tasks.
    config_class: type[Config] = Config
    #: The task family of the library the module came from (``PolicyLibrary.domain``), named
    #: by the errors of an env of another family.
    family: str | None = None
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
        #: One module per task, whose buffers are its state (:meth:`task_state`).
        self.tasks = nn.ModuleList()
        self._device = torch.device("cpu")
        self.register_load_state_dict_post_hook(_rebuild_after_load)

    # -- torch module ----------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        """The device of the module's tensors (and of its outputs)."""
        return self._device

    def _apply(self, fn, recurse: bool = True):
        # nn.Module.to / cuda / cpu / double ... all come here: check the precision first,
        # then move the buffers (torch) and the tensors computed from them (the subclass).
        moved = fn(torch.zeros((), dtype=self._dtype))
        if moved.dtype != self._dtype:
            raise TypeError(
                f"{type(self).__name__} computes in {self._dtype} (its numbers are defined in "
                f"that precision; inputs of any dtype are converted): it can move between "
                f"devices but not become {moved.dtype}")
        super()._apply(fn, recurse)
        # The cache keeps its dtypes (the GP's float32 factor is float32 by design).
        device = self._device = moved.device
        self._apply_to_cache(lambda t: t.to(device))
        return self

    def _apply_to_cache(self, fn) -> None:
        """Apply ``fn`` (a move to a device) to every tensor the module computed from its task
        states."""

    def _rebuild(self) -> None:
        """Recompute what the module derives from its task states (after ``load_state_dict``)."""

    def _add_task_state(self, state: dict) -> None:
        """Keep a checked task state as the buffers of a new entry of :attr:`tasks`."""
        self.tasks.append(_TaskState(state))

    def _state(self, index: int) -> dict:
        """Task ``index``'s state (its buffers, not copies)."""
        return self.tasks[index].state()

    def _to_device(self, state: dict) -> dict:
        """``state`` with its tensors on the module's device; the first task's state sets that
        device (a module is built where its data is, then moved with ``.to``)."""
        if not len(self.tasks):
            found = []
            map_tensors(found.append, state)
            if found:
                self._device = found[0].device
        return map_tensors(lambda t: t.to(self._device), state)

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
        """``log P_j(y | x)`` for every task j: ``[*B, n]`` from x ``[*B, input_dim]``, y
        ``[*B, target_dim]``, in the module's dtype whatever the inputs' (as
        :meth:`transition_xy` makes them)."""
        batch, xy = self._flat_xy(x, y)
        return self._log_likelihood_xy(*xy).reshape(*batch, self.num_tasks)

    def _flat_xy(self, x: torch.Tensor, y: torch.Tensor):
        """``(batch shape, (x [M, input_dim], y [M, target_dim]))`` in the module's dtype."""
        if x.shape[:-1] != y.shape[:-1]:
            raise ValueError(f"x {tuple(x.shape)} and y {tuple(y.shape)} differ in batch shape")
        batch = x.shape[:-1]
        return batch, (x.to(self._dtype).reshape(-1, x.shape[-1]),
                       y.to(self._dtype).reshape(-1, y.shape[-1]))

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


def map_tensors(fn, obj):
    """``obj`` (nested dicts, lists and tuples) with ``fn`` applied to each tensor in it."""
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if isinstance(obj, dict):
        return {k: map_tensors(fn, v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(map_tensors(fn, v) for v in obj)
    return obj


class _TaskState(nn.Module):
    """One task's state as buffers: a tensor entry is a buffer, a list of tensors (an MLP's
    layers) a child module whose buffers are named ``0``, ``1``, ..."""

    def __init__(self, state: dict):
        super().__init__()
        self._layout: list[tuple[str, int | None]] = []
        for key, value in state.items():
            if isinstance(value, (list, tuple)):
                entries = nn.Module()
                for i, t in enumerate(value):
                    entries.register_buffer(str(i), t)
                self.add_module(key, entries)
                self._layout.append((key, len(value)))
            else:
                self.register_buffer(key, value)
                self._layout.append((key, None))

    def state(self) -> dict:
        return {key: self._buffers[key] if n is None
                else [self._modules[key]._buffers[str(i)] for i in range(n)]
                for key, n in self._layout}


def _rebuild_after_load(module: TransitionLikelihood, incompatible_keys) -> None:
    module._rebuild()


def _split_keys(keys: dict) -> dict:
    """The transition keys among a likelihood's key arguments (``out_key`` is not read)."""
    return {k: v for k, v in keys.items() if k != "out_key"}
