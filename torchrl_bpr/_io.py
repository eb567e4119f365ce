"""File helpers shared by everything that writes or reads state on disk: the policy library, the
trainer checkpoints, the best-policy file and the recipes' result files.

Writes are atomic (a temporary sibling that :func:`os.replace` puts in place, after an fsync), so a
crash leaves the old file or the new one. Reads of :func:`torch.save` files go through
:func:`load_torch`, which never unpickles objects (``weights_only=True``): a file saved by this
package holds only plain types (dicts, lists, tuples, str, numbers, ``None``) and tensors.
Checksum files (:func:`write_checksums`, :func:`verify_checksums`) tie a folder's content to a
small JSON written after it is complete. :func:`exclusive_lock` keeps two runs from writing
one folder at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import pickle
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import torch

CHECKSUMS_FORMAT = "torchrl_bpr.checksums"


def sha256_file(file: str | os.PathLike) -> str:
    """The hex sha256 digest of ``file``'s bytes."""
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory entry (the rename of a file into it) to disk, where the OS allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(file: str | os.PathLike, data: bytes) -> str:
    """Write ``data`` to ``file`` atomically; returns its sha256."""
    return _atomic(Path(file), lambda f: f.write(data))


def atomic_write_text(file: str | os.PathLike, text: str) -> str:
    """Write ``text`` (UTF-8) to ``file`` atomically; returns its sha256."""
    return atomic_write_bytes(file, text.encode("utf-8"))


def atomic_torch_save(obj: Any, file: str | os.PathLike) -> str:
    """:func:`torch.save` ``obj`` to ``file`` atomically; returns the file's sha256."""
    return _atomic(Path(file), lambda f: torch.save(obj, f))


def _atomic(file: Path, write) -> str:
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # The digest is of the bytes on disk, read back before they are published.
        digest = sha256_file(tmp)
        os.replace(tmp, file)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(file.parent)
    return digest


def load_torch(file: str | os.PathLike, what: str | None = None) -> Any:
    """:func:`torch.load` ``file`` with ``weights_only=True`` (no code runs on load), its
    tensors on the CPU.

    Raises ``ValueError`` naming the file (and ``what`` it holds) when it does not load, which
    includes a file that holds pickled objects other than plain types and tensors.
    """
    file = Path(file)
    label = f"{what} ({file})" if what else str(file)
    if not file.is_file():
        raise FileNotFoundError(f"the file of {label} is missing")
    try:
        # Onto the CPU whatever device the tensors were saved from: the caller moves them.
        return torch.load(file, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as err:
        # torch's message suggests weights_only=False, which is what must not happen here.
        detail = next((line for line in str(err).splitlines() if "WeightsUnpickler" in line), "")
        raise ValueError(f"cannot read {label}: it holds objects other than tensors and plain "
                         f"types, which are refused because loading them could run code "
                         f"({detail or type(err).__name__})") from err
    except Exception as err:  # torch raises several types for unreadable files
        raise ValueError(f"cannot read {label}: {err}") from err


def write_checksums(folder: str | os.PathLike, name: str,
                    files: Iterable[str] | None = None) -> Path:
    """Record the sha256 of ``files`` (paths relative to ``folder``; default: every file below
    it but the record itself) in ``folder/name``, written atomically. Returns its path."""
    folder = Path(folder)
    if files is None:
        files = (p.relative_to(folder).as_posix() for p in folder.rglob("*")
                 if p.is_file() and p.relative_to(folder).as_posix() != name)
    record = {"format": CHECKSUMS_FORMAT, "sha256": {f: sha256_file(folder / f)
                                                     for f in sorted(files)}}
    atomic_write_text(folder / name, json.dumps(record, indent=1, sort_keys=True))
    return folder / name


def verify_checksums(folder: str | os.PathLike, name: str, *, exact: bool = True) -> dict:
    """Check every file recorded in ``folder/name`` against its sha256.

    Raises ``FileNotFoundError`` when the record or a recorded file is missing, ``ValueError``
    naming the file on a mismatch, an unreadable record, a recorded path that leaves ``folder``
    or (``exact``) a file below ``folder`` that the record does not list. Returns the record's
    ``{file: sha256}``.
    """
    folder = Path(folder)
    record_path = folder / name
    if not record_path.is_file():
        raise FileNotFoundError(f"{record_path} is missing: the content of {folder} cannot be "
                                "checked")
    try:
        record = json.loads(record_path.read_text())
        sums = record["sha256"]
        if record.get("format") != CHECKSUMS_FORMAT or not isinstance(sums, dict):
            raise ValueError("not a checksum record")
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as err:
        raise ValueError(f"{record_path} is not a readable checksum record: {err}") from err
    for rel, digest in sums.items():
        file = inside(folder, rel, what=f"a file of {record_path}")
        if not file.is_file():
            raise FileNotFoundError(f"{file} is missing (listed in {record_path})")
        if sha256_file(file) != digest:
            raise ValueError(f"{file} is corrupt: its sha256 does not match {record_path}")
    if exact:
        for p in folder.rglob("*"):
            rel = p.relative_to(folder).as_posix()
            if (p.is_file() or p.is_symlink()) and rel != name and rel not in sums:
                raise ValueError(f"{p} is not listed in {record_path}: refusing to load a "
                                 "folder with unrecorded files")
    return sums


def inside(folder: Path, rel: Any, *, what: str) -> Path:
    """``folder / rel``, refusing a ``rel`` that is not a relative path staying inside
    ``folder`` (``..`` parts, absolute paths, symlinks that point out of it)."""
    if not isinstance(rel, str) or not rel:
        raise ValueError(f"{what} has the file name {rel!r}, which is not a path")
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts or "\\" in rel:
        raise ValueError(f"{what} names {rel!r}, which is outside {folder}")
    file = folder / rel
    if not file.resolve().is_relative_to(folder.resolve()):
        raise ValueError(f"{what} names {rel!r}, which leads outside {folder} (a symlink)")
    return file


class InUseError(RuntimeError):
    """Another process holds the lock of :func:`exclusive_lock`."""


@contextlib.contextmanager
def exclusive_lock(file: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``file`` (created if missing) for the ``with`` block.

    The lock is the OS's (``flock``): it goes with the process, so a run that exits, raises or
    is killed releases it, and no stale lock is left to clear by hand. The file itself stays
    (removing it would let two runs lock two different files of one name); it holds the pid
    of the last holder, for the message.

    Raises:
        InUseError: another process holds it; the message names ``what``, the file and the
            holder's pid.

    Examples:
        >>> import tempfile, os
        >>> lock = os.path.join(tempfile.mkdtemp(), ".out.lock")
        >>> with exclusive_lock(lock, "the folder out"):
        ...     with exclusive_lock(lock, "the folder out"):
        ...         pass
        Traceback (most recent call last):
            ...
        torchrl_bpr._io.InUseError: the folder out is in use by another run (pid ...
    """
    file = Path(file)
    file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode("ascii", "replace").strip() or "unknown"
            raise InUseError(f"{what} is in use by another run (pid {holder} holds the lock "
                             f"{file}): wait for it to end, or write elsewhere") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield file
    finally:
        os.close(fd)  # closing the descriptor releases the lock
