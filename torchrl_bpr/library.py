"""The policy library: the ordered source tasks, their policies and their transition models.

Its on-disk format (the manifest, the atomic save, the checked load) is
:mod:`torchrl_bpr._library_io`'s.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ._config import Config
from ._library_io import (
    FORMAT,
    FORMAT_VERSION,
    LIBRARY_EXTRAS,
    MANIFEST,
    SAVE_MARKER,
    _read_manifest,
    _read_task_files,
    _recover_interrupted_save,
    _stored_transitions,
    _write_library,
)
from .likelihoods import LIKELIHOODS, TransitionSignal
from .likelihoods.base import TransitionLikelihood
from .policies import policy_from_state

__all__ = ["FORMAT", "FORMAT_VERSION", "LIBRARY_EXTRAS", "MANIFEST", "SAVE_MARKER",
           "PolicyLibrary", "SourceTask"]


@dataclass
class SourceTask:
    """One entry of the library.

    ``model`` is the likelihood's task state (GP samples and hyperparameters, or MLP weights);
    ``transitions`` the samples it was fitted on (kept so that the library can be refitted
    with other settings; optional).
    """

    name: str
    params: dict
    policy: TensorDictModuleBase
    policy_config: dict
    model: dict
    transitions: TensorDictBase | None = None
    info: dict = field(default_factory=dict)


class PolicyLibrary:
    """An ordered set of source tasks with their policies and one batched observation model.

    Args:
        signal: the observation signal every task's model uses.

    Keyword Args:
        likelihood: ``"gp"`` or ``"mlp"``.
        likelihood_config: settings of the likelihood module, shared by all tasks and used to fit
            the tasks added from data: the likelihood's config
            (:class:`~torchrl_bpr.likelihoods.GPConfig`, :class:`~torchrl_bpr.likelihoods.MLPConfig`)
            or a dict of some of its fields (e.g. ``{"noise": 0.1}``; the others take their
            defaults). Kept as the config object.
        domain: the task family, for the record.
        metadata: free JSON-serialisable information (commands, training budgets, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_bpr import PolicyLibrary
        >>> from torchrl_bpr.likelihoods import TransitionSignal
        >>> from torchrl_bpr.policies import make_policy
        >>> cfg = {"kind": "deterministic", "observation_dim": 1, "action_dim": 1,
        ...        "low": [-1.0], "high": [1.0], "num_cells": [4]}
        >>> def data(slope):
        ...     s, a = torch.randn(30, 1), torch.rand(30, 1) * 2 - 1
        ...     return TensorDict(observation=s, action=a,
        ...                       next=TensorDict(observation=s + slope * a, batch_size=[30]),
        ...                       batch_size=[30])
        >>> lib = PolicyLibrary(TransitionSignal(1, 1, targets=("next_observation",)))
        >>> for i, slope in enumerate((1.0, -1.0)):
        ...     _ = lib.expand(f"slope{slope}", {"slope": slope}, make_policy(cfg), cfg, data(slope))
        >>> len(lib), lib.likelihood().num_tasks
        (2, 2)
    """

    def __init__(
        self,
        signal: TransitionSignal,
        *,
        likelihood: str = "gp",
        likelihood_config: Config | Mapping | None = None,
        domain: str | None = None,
        metadata: dict | None = None,
    ):
        if likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {sorted(LIKELIHOODS)}, got {likelihood!r}")
        config_class = LIKELIHOODS[likelihood].config_class
        if likelihood_config is None or isinstance(likelihood_config, Mapping):
            likelihood_config = config_class.from_dict(likelihood_config or {})
        elif not isinstance(likelihood_config, config_class):
            raise TypeError(
                f"likelihood_config of a {likelihood!r} library must be a {config_class.__name__} "
                f"or a dict, got {type(likelihood_config).__name__}"
            )
        self.signal = signal
        self.likelihood_kind = likelihood
        self.likelihood_config = likelihood_config
        self.domain = domain
        self.metadata = dict(metadata or {})
        self.tasks: list[SourceTask] = []
        self._likelihood: TransitionLikelihood | None = None

    # -- contents ------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.tasks)

    def __getitem__(self, index: int) -> SourceTask:
        return self.tasks[index]

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.tasks]

    @property
    def policies(self) -> list[TensorDictModuleBase]:
        return [t.policy for t in self.tasks]

    def likelihood(self) -> TransitionLikelihood:
        """The batched observation model over all tasks (built once, then kept up to date)."""
        if not self.tasks:
            raise ValueError("the policy library is empty: expand it with a source task first")
        if self._likelihood is None:
            cls = LIKELIHOODS[self.likelihood_kind]
            try:
                self._likelihood = cls.from_task_states(
                    self.signal, [t.model for t in self.tasks], config=self.likelihood_config
                )
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"the library's transition models do not load: {err}") from err
            self._likelihood.family = self.domain
        return self._likelihood

    def fit_model(self, transitions: TensorDictBase) -> dict:
        """The task state the library's likelihood would fit on ``transitions``."""
        if self._likelihood is not None or self.tasks:
            return self.likelihood().fit_task(transitions)
        cls = LIKELIHOODS[self.likelihood_kind]
        return cls.from_datasets(
            self.signal, [transitions], config=self.likelihood_config).task_state(0)

    def fitted_likelihood(self, samples: int, *, likelihood: str | None = None,
                          likelihood_config: Config | Mapping | None = None
                          ) -> TransitionLikelihood:
        """A new observation model of every task, fitted on its first ``samples`` stored
        transitions (``likelihood`` and ``likelihood_config`` default to the library's); the
        library is not changed (:meth:`refit_models` installs it).

        Raises:
            ValueError: a task stores fewer than ``samples`` transitions (or none), or the
                library is empty.

        Examples:
            >>> from torchrl_bpr.experiments import toy_library
            >>> toy_library(samples=40).fitted_likelihood(20).num_tasks
            4
        """
        if not self.tasks:
            raise ValueError("the policy library is empty: there is no model to fit")
        short = [(t.name, None if t.transitions is None else t.transitions.shape[0])
                 for t in self.tasks
                 if t.transitions is None or t.transitions.shape[0] < samples]
        if short:
            raise ValueError(
                f"{samples} samples requested but these source tasks store fewer transitions: "
                + ", ".join(f"{name} ({'none' if n is None else n})" for name, n in short)
                + "; retrain the library with more --samples")
        likelihood = likelihood or self.likelihood_kind
        if likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {sorted(LIKELIHOODS)}, got {likelihood!r}")
        cls = LIKELIHOODS[likelihood]
        if likelihood_config is None:
            if likelihood != self.likelihood_kind:
                raise ValueError(f"give the settings of the {likelihood!r} likelihood")
            likelihood_config = self.likelihood_config
        elif isinstance(likelihood_config, Mapping):
            likelihood_config = cls.config_class.from_dict(likelihood_config)
        return cls.from_datasets(self.signal, [t.transitions[:samples] for t in self.tasks],
                                 config=likelihood_config)

    def refit_models(self, likelihood: str, likelihood_config: Config | Mapping, *,
                     samples: int) -> PolicyLibrary:
        """Refit every task's model on its first ``samples`` stored transitions with the
        likelihood ``likelihood`` and its settings, in place (:meth:`fitted_likelihood`); the
        policies and the stored transitions stay. Returns ``self``.

        Examples:
            >>> from torchrl_bpr.experiments import toy_library
            >>> lib = toy_library(samples=40)
            >>> lib.refit_models("gp", {"standardise": True}, samples=20).likelihood_config.standardise
            True
        """
        return self.use_likelihood(self.fitted_likelihood(
            samples, likelihood=likelihood, likelihood_config=likelihood_config))

    def use_likelihood(self, model: TransitionLikelihood) -> PolicyLibrary:
        """Make ``model`` (one task state per library task, in order) the library's
        observation model, in place: its kind and settings become the library's. Returns
        ``self``."""
        kind = next((k for k, cls in LIKELIHOODS.items() if type(model) is cls), None)
        if kind is None or model.num_tasks != len(self.tasks) or model.signal != self.signal:
            raise ValueError(f"{type(model).__name__} with {model.num_tasks} tasks is not an "
                             f"observation model of this library ({len(self.tasks)} tasks, "
                             f"{self.signal})")
        for j, task in enumerate(self.tasks):
            task.model = model.task_state(j)
        self.likelihood_kind, self.likelihood_config = kind, model.config()
        self._likelihood = model
        return self

    def expand(
        self,
        name: str,
        params: dict,
        policy: TensorDictModuleBase,
        policy_config: dict,
        transitions: TensorDictBase | None = None,
        *,
        model: dict | None = None,
        keep_transitions: bool = True,
        info: dict | None = None,
    ) -> SourceTask:
        """Add a source task (plug-and-play): its model is fitted on ``transitions`` (or given
        as ``model``); nothing about the existing tasks changes."""
        if name in self.names:
            raise ValueError(f"the library already has a task named {name!r}")
        if model is None:
            if transitions is None:
                raise ValueError("expand needs the task's transitions or a fitted model")
            model = self.fit_model(transitions)
        task = SourceTask(
            name=name, params=dict(params), policy=policy, policy_config=dict(policy_config),
            model=model, transitions=transitions if keep_transitions else None,
            info=dict(info or {}),
        )
        if self._likelihood is not None:
            self._likelihood.expand(model)
        self.tasks.append(task)
        return task

    # -- persistence ---------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, transitions: bool = True) -> Path:
        """Write the library to the directory ``path`` atomically.

        ``transitions=False`` leaves the stored transitions out (the policies, models and
        manifest are small enough to commit where the transitions are not):
        ``recipes/train_sources.py`` on such a library samples them again with its policies
        and refits the models, without training.

        The files go into a temporary sibling directory that then replaces ``path``: a crash
        leaves either the old library or the new one, never a mix (a crash between the two
        renames leaves both as hidden siblings, which :meth:`load` and the next save recover
        from). ``path`` must be missing, empty or a library: a directory with any other
        content is refused with ``FileExistsError``, except for the files of
        :data:`~torchrl_bpr._library_io.LIBRARY_EXTRAS` (a recipe's ``results.json``, a regular file: a symlink is
        refused), which are carried over into the new library; a folder the library does not
        use (even an empty one) is refused too. Leftover temporary siblings of interrupted
        saves are removed: only those the save made (they hold :data:`~torchrl_bpr._library_io.SAVE_MARKER`), never a
        user's folder of a similar name. Returns ``path``.

        A task whose policy :meth:`load` could not rebuild (a policy config of a kind other
        than :func:`~torchrl_bpr.make_policy`'s, or weights that do not fit its config) is
        refused with a ``ValueError`` naming it, before anything is written.
        """
        path = Path(path)
        for task in self.tasks:
            _check_policy_loads(task)
        return _write_library(path, self, transitions=transitions)

    @classmethod
    def load(cls, path: str | os.PathLike, *,
             device: torch.device | str | None = None) -> PolicyLibrary:
        """Read a library written by :meth:`save`, checking every file against the manifest.

        Files load with ``torch.load(weights_only=True)``: no code in them runs. A manifest
        that departs from the format (a task entry without ``name`` or ``files``, duplicate
        task names, a file name leaving the library directory, ...) raises a ``ValueError``
        saying it is malformed. When ``path`` is missing because a save to it was
        interrupted between its two renames, the save is finished first (its complete new
        library is put in place, else the old one is put back).

        The policies come back frozen (``requires_grad=False``), as acting needs no gradient;
        ``library.policies[j].requires_grad_(True)`` makes one trainable again.

        The files load onto the CPU (wherever they were saved from); ``device`` then moves
        the policies and the observation model there (as ``module.to(device)``); the stored
        task states and transitions stay on the CPU.
        """
        path = Path(path)
        _recover_interrupted_save(path)
        manifest = _read_manifest(path)
        manifest_path = path / MANIFEST
        try:
            signal = TransitionSignal.from_dict(manifest["signal"])
            lib = cls(
                signal, likelihood=manifest["likelihood"]["kind"],
                likelihood_config=manifest["likelihood"]["config"], domain=manifest.get("domain"),
                metadata=manifest.get("metadata"),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{manifest_path} is malformed: {err!r}") from err
        checksums = manifest["checksums"]
        for entry in manifest["tasks"]:
            lib.tasks.append(_load_task(path, entry, checksums))
        if lib.tasks:
            lib.likelihood()  # validate the models now, with a message naming the problem
        if device is not None:
            for task in lib.tasks:
                task.policy.to(device)
            if lib._likelihood is not None:
                lib._likelihood.to(device)
        return lib

    def __repr__(self) -> str:
        return (f"PolicyLibrary(domain={self.domain!r}, likelihood={self.likelihood_kind!r}, "
                f"tasks={self.names}, signal={self.signal})")


def _check_policy_loads(task: SourceTask) -> None:
    """Raise a ``ValueError`` if :meth:`PolicyLibrary.load` could not rebuild ``task``'s policy
    from its config and weights."""
    try:
        policy_from_state(task.policy_config, task.policy.state_dict(),
                          name=f"task {task.name!r} policy")
    except ValueError as err:
        raise ValueError(
            f"cannot save task {task.name!r}: load would not rebuild its policy ({err}); a "
            "saved policy is one torchrl_bpr.make_policy builds from its config") from err


def _load_task(path: Path, entry: dict, checksums: dict) -> SourceTask:
    """The source task of a manifest entry, its files read and checked."""
    name = entry["name"]
    objs = _read_task_files(path, entry, checksums)
    policy = policy_from_state(entry["policy_config"], objs["policy"], name=f"task {name!r} policy")
    # Acting, not training: frozen weights keep autograd out of every rollout (the
    # belief would otherwise build a graph through the actions).
    policy.requires_grad_(False)
    transitions = None
    if "transitions" in objs:
        transitions = _stored_transitions(path, entry, objs["transitions"])
    return SourceTask(
        name=name, params=entry["params"], policy=policy,
        policy_config=entry["policy_config"], model=objs["model"],
        transitions=transitions, info=entry.get("info", {}),
    )
