"""The policy library's on-disk format: a directory with one folder of ``torch.save`` files per
source task (its policy's weights, its model's task state and optionally its transitions) and a
JSON manifest, written last, that records the tasks and a checksum of every file.

A save is atomic: the files go into a temporary sibling folder that then replaces the library,
and a save killed between its two renames is finished by the next load or save
(:meth:`~torchrl_bpr.library.PolicyLibrary.save` tells how). A load checks every file against
the manifest and never unpickles objects (``weights_only=True``).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from . import _io
from ._io import (
    atomic_torch_save,
    atomic_write_bytes,
    atomic_write_text,
    fsync_dir,
    load_torch,
    sha256_file,
)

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

# The library's own logger: what a save or a load reports is the library's.
log = logging.getLogger("torchrl_bpr.library")


def _write_library(path: Path, library, *, transitions: bool) -> Path:
    """Write ``library`` (a :class:`~torchrl_bpr.library.PolicyLibrary`, its policies already
    checked) to the directory ``path`` atomically, with its stored transitions if
    ``transitions``. Returns ``path``."""
    _recover_interrupted_save(path)
    extras = _replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in _save_siblings(path):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        _mark(tmp)
        entries, checksums = _write_tasks(tmp, library.tasks, transitions)
        for name in extras:
            atomic_write_bytes(tmp / name, (path / name).read_bytes())
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "domain": library.domain,
            "signal": library.signal.to_dict(),
            # Every setting, defaults included: the library keeps its settings if a default
            # changes. Version-1 manifests that hold only the given ones read the same.
            "likelihood": {"kind": library.likelihood_kind,
                           "config": library.likelihood_config.to_dict()},
            "tasks": entries, "checksums": checksums, "metadata": library.metadata,
        }
        # The manifest is written last: a temporary directory with a readable manifest is
        # complete, which is what recovering from an interrupted save relies on.
        atomic_write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        fsync_dir(tmp)
        _put_in_place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _write_tasks(folder: Path, tasks, transitions: bool) -> tuple[list[dict], dict]:
    """Write each task's files into ``folder``: the tasks' manifest entries and the files'
    checksums."""
    entries, checksums = [], {}
    for i, task in enumerate(tasks):
        files = {"policy": task.policy.state_dict(), "model": task.model}
        if transitions and task.transitions is not None:
            files["transitions"] = task.transitions.flatten_keys(".").to_dict()
        rel = {}
        for kind, obj in files.items():
            rel[kind] = f"tasks/{i:03d}/{kind}.pt"
            checksums[rel[kind]] = _write(folder / rel[kind], obj)
        entries.append({
            "name": task.name, "params": task.params, "policy_config": task.policy_config,
            "num_transitions": (task.transitions.shape[0] if "transitions" in files
                                else None),
            "files": rel, "info": task.info,
        })
    return entries, checksums


def _put_in_place(tmp: Path, path: Path) -> None:
    """Replace ``path`` (if any) by the complete library ``tmp``: the old one is moved aside,
    the new one put in its place, the old one removed."""
    old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
    if path.exists():
        _mark(path)  # the old copy is the save's to remove
        os.replace(path, old)
    # The library itself holds only its own files (the marker names a save's folders).
    (tmp / SAVE_MARKER).unlink()
    os.replace(tmp, path)
    fsync_dir(path.parent)
    shutil.rmtree(old, ignore_errors=True)


def _read_task_files(path: Path, entry: dict, checksums: dict) -> dict:
    """The objects of a task's files (``policy``, ``model``, optionally ``transitions``), each
    checked against its checksum."""
    name = entry["name"]
    return {
        kind: _read(_io.inside(path, rel, what=f"task {name!r} {kind}"),
                    checksums.get(rel), f"task {name!r} {kind}")
        for kind, rel in entry["files"].items()
    }


def _stored_transitions(path: Path, entry: dict, data: Any) -> TensorDict:
    """A task's stored transitions from its file's flattened dict, checked against the
    ``num_transitions`` the manifest records."""
    name = entry["name"]
    n = entry["num_transitions"]
    lengths = {k: (v.shape[0] if isinstance(v, torch.Tensor) and v.ndim else None)
               for k, v in data.items()} if isinstance(data, dict) else None
    if not lengths or set(lengths.values()) != {n}:
        raise ValueError(
            f"the library file for task {name!r} transitions "
            f"({path / entry['files']['transitions']}) does not hold the "
            f"{n} transitions the manifest records (num_transitions): "
            f"{lengths if lengths is not None else type(data).__name__}")
    return TensorDict(data, batch_size=[n]).unflatten_keys(".")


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
