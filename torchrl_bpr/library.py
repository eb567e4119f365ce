"""The policy library: the ordered source tasks, their policies and their transition models."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from . import _io
from ._config import Config
from ._io import (
    atomic_torch_save,
    atomic_write_bytes,
    atomic_write_text,
    fsync_dir,
    load_torch,
    sha256_file,
)
from .likelihoods import LIKELIHOODS, TransitionSignal
from .likelihoods.base import TransitionLikelihood
from .policies import policy_from_state

FORMAT = "torchrl_bpr.PolicyLibrary"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: Files other than the library's own that a library directory may hold; a save keeps them.
#: ``recipes/train_sources.py`` writes its ``results.json`` there.
LIBRARY_EXTRAS = ("results.json",)
_TASK_FILES = ("policy", "model", "transitions")
#: The file a save writes first into its temporary folder, and into the old library before it
#: moves it aside (and removes before the new library is put in place): only a
#: ``.NAME.tmp-*`` / ``.NAME.old-*`` sibling holding it was made by a save, and only those are
#: ever moved or removed; a user's own ``.NAME.old-backup`` is left alone.
SAVE_MARKER = ".torchrl_bpr-library"
_SAVE_SIBLING = re.compile(r"\.(?P<name>.+)\.(?:tmp|old)-[0-9a-f]{8}")

log = logging.getLogger(__name__)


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
        :data:`LIBRARY_EXTRAS` (a recipe's ``results.json``, a regular file: a symlink is
        refused), which are carried over into the new library; a folder the library does not
        use (even an empty one) is refused too. Leftover temporary siblings of interrupted
        saves are removed: only those the save made (they hold :data:`SAVE_MARKER`), never a
        user's folder of a similar name. Returns ``path``.

        A task whose policy :meth:`load` could not rebuild (a policy config of a kind other
        than :func:`~torchrl_bpr.make_policy`'s, or weights that do not fit its config) is
        refused with a ``ValueError`` naming it, before anything is written.
        """
        path = Path(path)
        for task in self.tasks:
            _check_policy_loads(task)
        _recover_interrupted_save(path)
        extras = _replaceable(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in _save_siblings(path):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            _mark(tmp)
            entries, checksums = [], {}
            for i, task in enumerate(self.tasks):
                files = {"policy": task.policy.state_dict(), "model": task.model}
                if transitions and task.transitions is not None:
                    files["transitions"] = task.transitions.flatten_keys(".").to_dict()
                rel = {}
                for kind, obj in files.items():
                    rel[kind] = f"tasks/{i:03d}/{kind}.pt"
                    checksums[rel[kind]] = _write(tmp / rel[kind], obj)
                entries.append({
                    "name": task.name, "params": task.params, "policy_config": task.policy_config,
                    "num_transitions": (task.transitions.shape[0] if "transitions" in files
                                        else None),
                    "files": rel, "info": task.info,
                })
            for name in extras:
                atomic_write_bytes(tmp / name, (path / name).read_bytes())
            manifest = {
                "format": FORMAT, "format_version": FORMAT_VERSION, "domain": self.domain,
                "signal": self.signal.to_dict(),
                # Every setting, defaults included: the library keeps its settings if a default
                # changes. Version-1 manifests that hold only the given ones read the same.
                "likelihood": {"kind": self.likelihood_kind,
                               "config": self.likelihood_config.to_dict()},
                "tasks": entries, "checksums": checksums, "metadata": self.metadata,
            }
            # The manifest is written last: a temporary directory with a readable manifest is
            # complete, which is what recovering from an interrupted save relies on.
            atomic_write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
            fsync_dir(tmp)
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            if path.exists():
                _mark(path)  # the old copy is the save's to remove
                os.replace(path, old)
            # The library itself holds only its own files (the marker names a save's folders).
            (tmp / SAVE_MARKER).unlink()
            os.replace(tmp, path)
            fsync_dir(path.parent)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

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
            name = entry["name"]
            objs = {
                kind: _read(_io.inside(path, rel, what=f"task {name!r} {kind}"),
                            checksums.get(rel), f"task {name!r} {kind}")
                for kind, rel in entry["files"].items()
            }
            policy = policy_from_state(entry["policy_config"], objs["policy"], name=f"task {name!r} policy")
            # Acting, not training: frozen weights keep autograd out of every rollout (the
            # belief would otherwise build a graph through the actions).
            policy.requires_grad_(False)
            transitions = None
            if "transitions" in objs:
                data = objs["transitions"]
                n = entry["num_transitions"]
                lengths = {k: (v.shape[0] if isinstance(v, torch.Tensor) and v.ndim else None)
                           for k, v in data.items()} if isinstance(data, dict) else None
                if not lengths or set(lengths.values()) != {n}:
                    raise ValueError(
                        f"the library file for task {name!r} transitions "
                        f"({path / entry['files']['transitions']}) does not hold the "
                        f"{n} transitions the manifest records (num_transitions): "
                        f"{lengths if lengths is not None else type(data).__name__}")
                transitions = TensorDict(data, batch_size=[n]).unflatten_keys(".")
            lib.tasks.append(SourceTask(
                name=name, params=entry["params"], policy=policy,
                policy_config=entry["policy_config"], model=objs["model"],
                transitions=transitions, info=entry.get("info", {}),
            ))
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


def _write(file: Path, obj: Any) -> str:
    return atomic_torch_save(obj, file)


def _read(file: Path, checksum: str | None, what: str) -> Any:
    if not file.is_file():
        raise FileNotFoundError(f"the library file for {what} is missing: {file}")
    if checksum is None:
        raise ValueError(f"the manifest has no checksum for {file}")
    if sha256_file(file) != checksum:
        raise ValueError(f"the library file for {what} is corrupt (checksum mismatch): {file}")
    return load_torch(file, f"the library file for {what}")


def _read_manifest(path: Path) -> dict:
    """The manifest of the library at ``path``, its structure checked (not the files)."""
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

    def malformed(problem: str) -> ValueError:
        return ValueError(f"malformed manifest {manifest_path}: {problem}")

    entries, checksums = manifest.get("tasks"), manifest.get("checksums")
    if not isinstance(entries, list):
        raise malformed(f"'tasks' must be a list, got {type(entries).__name__}")
    if not isinstance(checksums, dict):
        raise malformed(f"'checksums' must be a dict, got {type(checksums).__name__}")
    seen = set()
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise malformed(f"task entry {i} is a {type(entry).__name__}, not a dict")
        missing = [k for k in ("name", "params", "policy_config", "files") if k not in entry]
        if missing:
            raise malformed(f"task entry {i} lacks {missing}")
        name, files = entry["name"], entry["files"]
        if not isinstance(name, str) or not name:
            raise malformed(f"task entry {i} has the name {name!r}, not a non-empty string")
        if name in seen:
            raise malformed(f"two task entries are named {name!r}")
        seen.add(name)
        for key in ("params", "policy_config", "files"):
            if not isinstance(entry[key], dict):
                raise malformed(f"task {name!r}: {key!r} must be a dict")
        if "info" in entry and not isinstance(entry["info"], dict):
            raise malformed(f"task {name!r}: 'info' must be a dict")
        if not {"policy", "model"} <= set(files) or not set(files) <= set(_TASK_FILES):
            raise malformed(f"task {name!r}: 'files' must name policy, model and optionally "
                            f"transitions, got {sorted(files)}")
        for kind, rel in files.items():
            try:
                _io.inside(path, rel, what=f"task {name!r} {kind}")
            except ValueError as err:
                raise malformed(str(err)) from None
        n = entry.get("num_transitions")
        if "transitions" in files and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
            raise malformed(f"task {name!r}: 'num_transitions' must be a count, got {n!r}")
    return manifest


def _replaceable(path: Path) -> list[str]:
    """The extra files to carry over when ``path`` is replaced by a save; raises
    ``FileExistsError`` when ``path`` holds anything that is not a library's."""
    if not path.exists() and not path.is_symlink():
        return []
    if not path.is_dir() or path.is_symlink():
        raise FileExistsError(f"{path} exists and is not a directory: not overwriting it")
    if not any(path.iterdir()):
        return []
    if not (path / MANIFEST).is_file():
        raise FileExistsError(f"{path} exists and is not a policy library: not overwriting it")
    try:
        manifest = _read_manifest(path)
    except ValueError as err:
        raise FileExistsError(f"{path} holds a {MANIFEST} that is not a readable "
                              f"{FORMAT} manifest ({err}): not overwriting it") from err
    known = {MANIFEST, SAVE_MARKER, *LIBRARY_EXTRAS, *manifest["checksums"]}
    for entry in manifest["tasks"]:
        known.update(entry["files"].values())
    folders = {parent.as_posix() for rel in known for parent in Path(rel).parents} - {"."}
    foreign = []
    for p in path.rglob("*"):
        rel = p.relative_to(path).as_posix()
        if p.is_symlink() and rel in LIBRARY_EXTRAS:
            foreign.append(f"{rel} (a symlink)")  # its target is not the library's to copy
        elif p.is_dir() and not p.is_symlink():
            if rel not in folders:
                foreign.append(f"{rel}/")
        elif rel not in known:
            foreign.append(rel)
    foreign.sort()
    if foreign:
        raise FileExistsError(
            f"{path} holds files that are not the library's: {foreign[:5]}"
            + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            + ": not overwriting it (move them out first)"
        )
    return [name for name in LIBRARY_EXTRAS if (path / name).is_file()]


def _mark(folder: Path) -> None:
    """Record in ``folder`` that a save made it (:data:`SAVE_MARKER`)."""
    if not (folder / SAVE_MARKER).is_file():
        atomic_write_text(folder / SAVE_MARKER, FORMAT + "\n")


def _save_siblings(path: Path) -> list[Path]:
    """The temporary directories that saves to ``path`` left when they were interrupted: named
    ``.NAME.tmp-XXXXXXXX`` / ``.NAME.old-XXXXXXXX`` and holding :data:`SAVE_MARKER` (or, a
    save killed before it wrote the marker, empty)."""
    if not path.parent.is_dir():
        return []
    found = []
    for pattern in (f".{path.name}.tmp-*", f".{path.name}.old-*"):
        for p in path.parent.glob(pattern):
            match = _SAVE_SIBLING.fullmatch(p.name)
            if (match is None or match["name"] != path.name or p.is_symlink()
                    or not p.is_dir()):
                continue
            marker = p / SAVE_MARKER
            ours = (marker.is_file() and not marker.is_symlink()
                    and marker.read_text(errors="replace").strip() == FORMAT)
            if ours or not any(p.iterdir()):
                found.append(p)
    return sorted(found)


def _complete(folder: Path) -> bool:
    """Whether ``folder`` holds a whole library: its manifest reads and every file matches."""
    try:
        manifest = _read_manifest(folder)
        files = {rel for e in manifest["tasks"] for rel in e["files"].values()}
        return files <= set(manifest["checksums"]) and all(
            sha256_file(_io.inside(folder, rel, what="a library file")) == digest
            for rel, digest in manifest["checksums"].items())
    except (OSError, ValueError):
        return False


def _recover_interrupted_save(path: Path) -> None:
    """Finish a save to ``path`` killed between its two renames (``path`` missing, its new
    library and its old one left as ``.NAME.tmp-*`` / ``.NAME.old-*`` siblings)."""
    if path.exists() or path.is_symlink():
        return
    siblings = _save_siblings(path)
    if not siblings:
        return
    new = [p for p in siblings if ".tmp-" in p.name and _complete(p)]
    old = [p for p in siblings if ".old-" in p.name and _complete(p)]
    if not new and not old:
        return  # only partial writes: there was no library yet, the next save removes them
    chosen = new[0] if len(new) == 1 else old[0] if not new and len(old) == 1 else None
    if chosen is None:
        raise FileNotFoundError(
            f"{path} is missing and interrupted saves to it left {[p.name for p in siblings]} "
            f"({len(new)} complete new, {len(old)} complete old): move the library to keep "
            f"to {path} and delete the others"
        )
    os.replace(chosen, path)
    (path / SAVE_MARKER).unlink(missing_ok=True)
    fsync_dir(path.parent)
    log.warning("%s: finished an interrupted save (restored %s)", path,
                "its new library" if chosen in new else "the library it was replacing")
    for stale in siblings:
        if stale != chosen:
            shutil.rmtree(stale, ignore_errors=True)
