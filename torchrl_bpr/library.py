"""The policy library: the ordered source tasks, their policies and their transition models."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .likelihoods import GPTransitionLikelihood, MLPTransitionLikelihood, TransitionSignal
from .likelihoods.base import TransitionLikelihood
from .policies import policy_from_state

LIKELIHOODS: dict[str, type[TransitionLikelihood]] = {
    "gp": GPTransitionLikelihood,
    "mlp": MLPTransitionLikelihood,
}
FORMAT = "torchrl_bpr.PolicyLibrary"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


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
        likelihood_config: settings of the likelihood module (e.g. ``{"noise": 0.1}``), shared by
            all tasks and used to fit the tasks added from data.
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
        likelihood_config: dict | None = None,
        domain: str | None = None,
        metadata: dict | None = None,
    ):
        if likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {sorted(LIKELIHOODS)}, got {likelihood!r}")
        self.signal = signal
        self.likelihood_kind = likelihood
        self.likelihood_config = dict(likelihood_config or {})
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
                    self.signal, [t.model for t in self.tasks], **self.likelihood_config
                )
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"the library's transition models do not load: {err}") from err
        return self._likelihood

    def fit_model(self, transitions: TensorDictBase) -> dict:
        """The task state the library's likelihood would fit on ``transitions``."""
        if self._likelihood is not None or self.tasks:
            return self.likelihood().fit_task(transitions)
        cls = LIKELIHOODS[self.likelihood_kind]
        return cls.from_datasets(self.signal, [transitions], **self.likelihood_config).task_state(0)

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
    def save(self, path: str | os.PathLike) -> Path:
        """Write the library to the directory ``path`` atomically.

        The files go into a temporary sibling directory that then replaces ``path``: a crash
        leaves either the old library or the new one, never a mix. The directory is replaced
        as a whole: files of others in it do not survive a save. Returns ``path``.
        """
        path = Path(path)
        if path.exists() and not (path / MANIFEST).exists() and any(path.iterdir()):
            raise FileExistsError(f"{path} exists and is not a policy library: not overwriting it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            entries, checksums = [], {}
            for i, task in enumerate(self.tasks):
                files = {"policy": task.policy.state_dict(), "model": task.model}
                if task.transitions is not None:
                    files["transitions"] = task.transitions.flatten_keys(".").to_dict()
                rel = {}
                for kind, obj in files.items():
                    rel[kind] = f"tasks/{i:03d}/{kind}.pt"
                    checksums[rel[kind]] = _write(tmp / rel[kind], obj)
                entries.append({
                    "name": task.name, "params": task.params, "policy_config": task.policy_config,
                    "num_transitions": None if task.transitions is None else task.transitions.shape[0],
                    "files": rel, "info": task.info,
                })
            manifest = {
                "format": FORMAT, "format_version": FORMAT_VERSION, "domain": self.domain,
                "signal": self.signal.to_dict(),
                "likelihood": {"kind": self.likelihood_kind, "config": self.likelihood_config},
                "tasks": entries, "checksums": checksums, "metadata": self.metadata,
            }
            _write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
            _fsync_dir(tmp)
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            if path.exists():
                os.replace(path, old)
            os.replace(tmp, path)
            _fsync_dir(path.parent)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> PolicyLibrary:
        """Read a library written by :meth:`save`, checking every file against the manifest."""
        path = Path(path)
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():
            raise FileNotFoundError(
                f"{path} is not a policy library: {MANIFEST} is missing"
                + ("" if path.exists() else " (the directory does not exist)")
            )
        try:
            manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{manifest_path} is corrupt: {err}") from err
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ValueError(f"{manifest_path} is not a {FORMAT} manifest")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{path} has library format version {manifest.get('format_version')}; this "
                f"torchrl_bpr reads version {FORMAT_VERSION}"
            )
        try:
            signal = TransitionSignal.from_dict(manifest["signal"])
            lib = cls(
                signal, likelihood=manifest["likelihood"]["kind"],
                likelihood_config=manifest["likelihood"]["config"], domain=manifest.get("domain"),
                metadata=manifest.get("metadata"),
            )
            entries, checksums = manifest["tasks"], manifest["checksums"]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{manifest_path} is malformed: {err!r}") from err
        for entry in entries:
            name = entry["name"]
            objs = {
                kind: _read(path / rel, checksums.get(rel), f"task {name!r} {kind}")
                for kind, rel in entry["files"].items()
            }
            policy = policy_from_state(entry["policy_config"], objs["policy"], name=f"task {name!r} policy")
            transitions = None
            if "transitions" in objs:
                data = objs["transitions"]
                n = entry["num_transitions"]
                transitions = TensorDict(data, batch_size=[n]).unflatten_keys(".")
            lib.tasks.append(SourceTask(
                name=name, params=entry["params"], policy=policy,
                policy_config=entry["policy_config"], model=objs["model"],
                transitions=transitions, info=entry.get("info", {}),
            ))
        if lib.tasks:
            lib.likelihood()  # validate the models now, with a message naming the problem
        return lib

    def __repr__(self) -> str:
        return (f"PolicyLibrary(domain={self.domain!r}, likelihood={self.likelihood_kind!r}, "
                f"tasks={self.names}, signal={self.signal})")


def _write(file: Path, obj: Any) -> str:
    file.parent.mkdir(parents=True, exist_ok=True)
    with open(file, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    return _sha256(file)


def _write_text(file: Path, text: str) -> None:
    with open(file, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _read(file: Path, checksum: str | None, what: str) -> Any:
    if not file.is_file():
        raise FileNotFoundError(f"the library file for {what} is missing: {file}")
    if checksum is None:
        raise ValueError(f"the manifest has no checksum for {file}")
    if _sha256(file) != checksum:
        raise ValueError(f"the library file for {what} is corrupt (checksum mismatch): {file}")
    try:
        return torch.load(file, weights_only=True)
    except Exception as err:  # torch raises several types for unreadable files
        raise ValueError(f"cannot read the library file for {what} ({file}): {err}") from err


def _sha256(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
