"""The checkpoints of the off-policy trainers: what they hold, how they are sealed and checked,
and how a run resumes from them (:func:`open_checkpoints`, driven by
:func:`~torchrl_bpr.trainers.loop.run_off_policy`).

Checkpoints and exact resume
----------------------------
Training runs in *segments* of ``config.checkpoint_every`` frames. Each segment gets a fresh
collector whose environment is seeded from ``(config.seed, segment start frame)``, and a
checkpoint (:class:`torchrl.checkpoint.Checkpoint`, written atomically by
:class:`torchrl.checkpoint.RunCheckpointer`) is taken at every segment end. Because a segment
never continues an episode of the previous one, nothing about the simulator has to be saved, and a
run resumed from a checkpoint replays bit-for-bit what the uninterrupted run did (same weights,
same history). The price is one forced episode cut every ``checkpoint_every`` frames, stored as a
non-terminal transition (the bootstrap target stays correct). This happens whether or not
``out_dir`` is given, so the result never depends on whether checkpoints were written.

A checkpoint holds: the loss module (actor, critic(s) and target networks), the optimisers, the
target-network updater counter, the exploration module (annealed sigma / epsilon), the replay
buffer contents (only its filled rows, see :class:`FilledReplayBufferAdapter`), the process RNG
state and the run state (frame and update counters, evaluation history, accumulated wall time).
Only the newest checkpoint is kept. Resuming with a larger ``total_frames`` trains on; the result
equals a longer uninterrupted run when the old total was a multiple of ``checkpoint_every``.
Changing any other training field is refused (``resume=False`` starts over), except those of
where the run happens: ``num_threads`` and ``device``. Every tensor of a checkpoint is on the
CPU, whatever device the run trains on, so a run resumes on any machine and device (the
components copy the tensors onto theirs; the RNG state of CUDA devices the machine lacks is
left out, :class:`DeviceRNGState`); a resume is bit-for-bit on the device of the run only.

Checked checkpoints
-------------------
Once torchrl has published a checkpoint, :func:`seal_checkpoint` writes ``checksums.json`` into
it: the sha256 of every file. Before a resume, :func:`verify_checkpoint` checks that record
(a changed, missing or unlisted file is an error naming it), that every JSON file parses, that
every ``.pt`` file loads with ``weights_only=True`` and that every memory-mapped tensor file has
the size its ``meta.json`` declares; only then does torchrl restore. A checkpoint without
``checksums.json`` (one written before checkpoints were sealed) is refused with a message saying
how to go on: ``resume=False`` starts over, and :func:`seal_checkpoint` seals a checkpoint that
the user trusts. The previous checkpoint is removed only after the new one is sealed, so a run
killed in between resumes from the previous one.

Where the restore goes around torchrl: :class:`~torchrl.checkpoint.StateDictCheckpointAdapter`
(the adapter torchrl picks for modules, optimisers and :class:`GlobalRNGState`) reads its
payload with ``tensordict.load(directory)``, whose default ``allow_pickle=None`` unpickles a
non-tensor field's ``other.pickle``, i.e. runs whatever code a crafted checkpoint holds, and the
adapter offers no argument to change that (``tensor_load_kwargs`` reaches only ``torch.load``,
which it already calls with ``weights_only=True``). The components are therefore registered with
:class:`NoPickleStateDictAdapter`, which refuses any payload that would need pickle before handing
over to torchrl's loader, and :class:`FilledReplayBufferAdapter` loads with ``allow_pickle=False``
and ``weights_only=True``. JSON components (run state, config) are read by torchrl's
:class:`~torchrl.checkpoint.JSONCheckpointAdapter`, which uses :mod:`json` only.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tensordict
import torch
from tensordict import TensorDict
from torchrl.checkpoint import (
    Checkpoint,
    CheckpointAdapter,
    GlobalRNGState,
    RunCheckpointer,
    StateDictCheckpointAdapter,
)
from torchrl.data import TensorDictReplayBuffer

from torchrl_bpr._io import load_torch, verify_checksums, write_checksums
from torchrl_bpr.trainers.config import OffPolicyAgent, OffPolicyConfig
from torchrl_bpr.trainers.devices import on_cpu

log = logging.getLogger(__name__)

_CHECKPOINT_SUBDIR = "checkpoints"
#: The checksum record :func:`seal_checkpoint` writes into a checkpoint folder.
CHECKPOINT_CHECKSUMS = "checksums.json"
_CHECKPOINT_NAME = re.compile(r"checkpoint-\d+")
# The files a checkpoint of this package holds: JSON (manifest, schemas, tensordict metadata),
# torch.save files and raw memory-mapped tensors. Anything else (a pickle) is refused.
_CHECKPOINT_SUFFIXES = (".json", ".pt", ".memmap")
# Config fields that may change between a run and its resumption without changing what the
# first part of the run did.
_RESUMABLE_FIELDS = {"total_frames", "eval_every", "eval_episodes", "eval_max_steps", "num_threads",
                     "device"}


@dataclass
class RunCheckpoints:
    """The checkpoints of one training run (:func:`open_checkpoints`): none without an
    ``out_dir``.

    Attributes:
        runner: torchrl's checkpointer of the run, ``None`` when nothing is written.
        directory: the folder of the checkpoints (``out_dir/checkpoints``).
        last_path: the newest checkpoint, the one resumed from until the run writes one.
    """

    runner: RunCheckpointer | None = None
    directory: Path | None = None
    last_path: Path | None = None

    def save(self, frames: int) -> None:
        """Checkpoint the run at the end of the segment that ends at ``frames``, seal it, and
        only then remove the previous one."""
        if self.runner is None:
            return
        saved = self.runner.save(frames, force=True)
        if saved is not None:
            seal_checkpoint(saved)
            _prune_checkpoints(self.directory, keep=saved)
            self.last_path = saved


def open_checkpoints(
    out_dir: Path | None,
    config: OffPolicyConfig,
    agent: OffPolicyAgent,
    replay_buffer: TensorDictReplayBuffer,
    run_state: dict[str, Any],
    *,
    resume: bool,
) -> RunCheckpoints:
    """The checkpoints of a run into ``out_dir``, with the run restored from the newest one
    there (``resume=False``: removed instead).

    ``run_state`` (frame and update counters, evaluation history, wall time), the agent's
    ``components``, the process RNG state and ``replay_buffer`` are what a checkpoint holds;
    restoring fills them in place.
    """
    checkpoint = Checkpoint(run_state=run_state, config={"algo": agent.algo, **config.to_dict()})
    no_pickle = NoPickleStateDictAdapter()
    for name, component in {**agent.components, "rng": DeviceRNGState()}.items():
        checkpoint.register(
            name, component, adapter=no_pickle if hasattr(component, "load_state_dict") else None
        )
    checkpoint.register("replay_buffer", replay_buffer, adapter=FilledReplayBufferAdapter())
    if out_dir is None:
        return RunCheckpoints()
    ckpt_dir = out_dir / _CHECKPOINT_SUBDIR
    existing = bool(_checkpoint_dirs(ckpt_dir))
    if existing and not resume:
        log.warning("resume=False: removing the old checkpoints in %s", ckpt_dir)
        shutil.rmtree(ckpt_dir)
        existing = False
    runner = RunCheckpointer(
        checkpoint,
        directory=ckpt_dir,
        interval=config.checkpoint_every,
        # two, so that the previous checkpoint survives until the new one is sealed
        keep_last=2,
        resume_path=_resumable_checkpoint(ckpt_dir, agent.algo) if existing else None,
    )
    checkpoints = RunCheckpoints(runner, ckpt_dir)
    if existing:
        _check_resumable(runner.resume_path, agent.algo, config)
        # Restores every component, the RNG state last (RunCheckpointer's contract); the
        # components copy the CPU tensors onto their own device.
        runner.restore(map_location="cpu")
        checkpoints.last_path = runner.resume_path
        log.info("%s: resumed from %s at frame %d", agent.algo, checkpoints.last_path,
                 run_state["frames"])
        if run_state["frames"] > config.total_frames:
            log.warning(
                "%s: the checkpoint in %s is at frame %d, past total_frames=%d: nothing is "
                "trained and the result is the checkpoint's policy",
                agent.algo, ckpt_dir, run_state["frames"], config.total_frames)
    return checkpoints


class FilledReplayBufferAdapter(CheckpointAdapter):
    """Checkpoint only the filled rows of a ``LazyTensorStorage`` replay buffer.

    ``ReplayBuffer.dumps`` (torchrl's default adapter) writes the whole preallocated storage, e.g.
    40 MB for 400 Pendulum frames in a 1M buffer; this adapter writes ``len(buffer)`` rows (as a
    memory-mapped TensorDict) plus the writer and sampler states, which is all a uniform
    round-robin buffer needs to continue exactly.
    """

    adapter_id = "torchrl_bpr.filled_replay_buffer"

    def save(self, component, path, *, args, kwargs):
        del args, kwargs
        path.mkdir(parents=True, exist_ok=True)
        n = len(component)
        if n:
            rows = component.storage[:n]
            if rows.device is not None and rows.device.type != "cpu":
                rows = rows.cpu()  # a checkpoint loads on any machine
            rows.memmap(path / "data")
        torch.save(
            {
                "len": n,
                "writer": component.writer.state_dict(),
                "sampler": component.sampler.state_dict(),
            },
            path / "state.pt",
        )

    def load(self, component, path, *, map_location, tensor_load_kwargs, args, kwargs):
        del map_location, tensor_load_kwargs, args, kwargs
        state = load_torch(path / "state.pt", "the replay buffer state")
        component.empty()
        if state["len"]:
            data = TensorDict.load_memmap(path / "data", allow_pickle=False).clone()
            device = torch.device(component.storage.device)
            if data.device != device:
                data = data.to(device)
            component.storage.set(torch.arange(state["len"]), data)
        component.writer.load_state_dict(state["writer"])
        component.sampler.load_state_dict(state["sampler"])
        return None


class NoPickleStateDictAdapter(StateDictCheckpointAdapter):
    """torchrl's state-dict adapter, refusing any payload whose loading would unpickle objects.

    Only the payload this package writes is accepted: the ``state/`` tensordict directory and
    its ``state.json`` schema, read once with ``allow_pickle=False`` before torchrl's loader
    reads it (torchrl calls ``tensordict.load`` without that argument). ``torch.load`` is
    forced to ``weights_only=True``. Saving is torchrl's, of the component's state with its
    tensors on the CPU (a component on a GPU too), so checkpoints keep torchrl's format and
    ``adapter_id`` and load on any machine.
    """

    def save(self, component, path, *, args, kwargs):
        return super().save(_CPUState(component), path, args=args, kwargs=kwargs)

    def load(self, component, path, *, map_location, tensor_load_kwargs, args, kwargs):
        others = [path / name for name in (self.state_torch, self.state_archive,
                                           self.state_consolidated) if (path / name).exists()]
        if others or not (path / self.state_directory).is_dir():
            raise ValueError(f"{path} does not hold the state-dict payload this package writes "
                             f"({self.state_directory}/ and {self.schema_filename}); found "
                             f"{[p.name for p in others] or 'no payload'}")
        try:
            tensordict.load(path / self.state_directory, allow_pickle=False)
        except Exception as err:
            pickled = sorted(str(p) for p in (path / self.state_directory).rglob("*.pickle"))
            raise ValueError(f"cannot read the state-dict payload in {path}"
                             + (f" (pickled data: {pickled})" if pickled else "")
                             + f": {err}") from err
        return super().load(component, path, map_location=map_location,
                            tensor_load_kwargs={**tensor_load_kwargs, "weights_only": True},
                            args=args, kwargs=kwargs)


class _CPUState:
    """``component`` whose ``state_dict`` has its tensors on the CPU (the same object when
    they are already there)."""

    def __init__(self, component) -> None:
        self.component = component

    def state_dict(self, *args, **kwargs):
        return on_cpu(self.component.state_dict(*args, **kwargs))


class DeviceRNGState(GlobalRNGState):
    """torchrl's :class:`~torchrl.checkpoint.GlobalRNGState`, also restored where the CUDA
    generators it saved are not: a checkpoint of a CUDA machine resumes on a CPU-only one (or
    one with fewer GPUs) without their states, which a run there does not draw from."""

    def load_state_dict(self, state_dict) -> None:
        cuda = state_dict.get("torch_cuda")
        if cuda is not None:
            kept = list(cuda)[:torch.cuda.device_count()] if torch.cuda.is_available() else []
            if len(kept) < len(cuda):
                log.info("the checkpoint's RNG state of %d CUDA device(s) is restored for the "
                         "%d this machine has", len(cuda), len(kept))
            state_dict = {k: v for k, v in state_dict.items() if k != "torch_cuda"}
            if kept:
                state_dict["torch_cuda"] = kept
        super().load_state_dict(state_dict)


def seal_checkpoint(path: str | Path) -> Path:
    """Write ``path/checksums.json``: the sha256 of every file of the checkpoint ``path``.

    The trainers call it on each checkpoint they write. Call it yourself only on a checkpoint
    you trust that has no record (one written before checkpoints were sealed), so that it can
    be resumed. Returns the record's path.
    """
    path = Path(path)
    if not Checkpoint.is_checkpoint(path) or not path.is_dir():
        raise ValueError(f"{path} is not a torchrl checkpoint directory")
    return write_checksums(path, CHECKPOINT_CHECKSUMS)


def verify_checkpoint(path: str | Path) -> Path:
    """Check the checkpoint ``path`` before it is restored; returns ``path``.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file when ``checksums.json`` is
    missing or does not match the files (changed, missing or unlisted), when a file is of a
    kind this package does not write (e.g. a pickle), when a JSON file does not parse, when a
    ``.pt`` file does not load with ``weights_only=True``, or when a memory-mapped tensor file
    does not have the size its ``meta.json`` declares.
    """
    path = Path(path)
    record = path / CHECKPOINT_CHECKSUMS
    if not record.is_file():
        raise FileNotFoundError(
            f"{record} is missing: the checkpoint {path} was written before checkpoints carried "
            "checksums (or its save did not finish), so its content cannot be checked. Pass "
            "resume=False to start over, or, if you trust it, run "
            f"torchrl_bpr.trainers.seal_checkpoint({str(path)!r}) and resume again"
        )
    files = verify_checksums(path, CHECKPOINT_CHECKSUMS)
    for rel in sorted(files):
        file = path / rel
        if not file.name.endswith(_CHECKPOINT_SUFFIXES):
            raise ValueError(f"{file} is not a file a checkpoint of this package holds "
                             f"(only {', '.join(_CHECKPOINT_SUFFIXES)}): refusing to load it")
        if file.suffix == ".json":
            try:
                meta = json.loads(file.read_text())
            except (ValueError, UnicodeDecodeError) as err:
                raise ValueError(f"{file} is not valid JSON: {err}") from err
            if file.name == "meta.json":
                _check_memmap_sizes(file, meta)
        elif file.suffix == ".pt":
            load_torch(file)
    return path


def _check_memmap_sizes(meta_file: Path, meta: Any) -> None:
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_file} is not a tensordict metadata file")
    for key, entry in meta.items():
        if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
            continue
        file = meta_file.parent / f"{key}.memmap"
        if not file.is_file():
            continue  # a key stored under an encoded name: tensordict reports it if absent
        try:
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."))
            itemsize = torch.empty((), dtype=dtype).element_size()
            size = math.prod(int(d) for d in entry["shape"]) * itemsize
        except (AttributeError, TypeError, ValueError) as err:
            raise ValueError(f"{meta_file} has an unreadable entry for {key!r}: {err}") from err
        if file.stat().st_size != size:
            raise ValueError(f"{file} holds {file.stat().st_size} bytes, but {meta_file} declares "
                             f"a {entry['dtype']} tensor of shape {entry['shape']} ({size} bytes)")


def checkpoint_frames(out_dir: str | Path | None) -> int | None:
    """The frame count of the newest checkpoint of the run in ``out_dir`` (the one a resumed
    run starts from, by the number in its folder name; not verified here), ``None`` when there
    is none."""
    if out_dir is None:
        return None
    found = _checkpoint_dirs(Path(out_dir) / _CHECKPOINT_SUBDIR)
    sealed = [p for p in found if (p / CHECKPOINT_CHECKSUMS).exists()]
    return int(sealed[-1].name.split("-")[-1]) if sealed else None


def _checkpoint_dirs(ckpt_dir: Path) -> list[Path]:
    if not ckpt_dir.is_dir():
        return []
    return sorted(p for p in ckpt_dir.iterdir() if _CHECKPOINT_NAME.fullmatch(p.name))


def _resumable_checkpoint(ckpt_dir: Path, algo: str) -> Path:
    """The newest sealed checkpoint in ``ckpt_dir``, verified."""
    found = _checkpoint_dirs(ckpt_dir)
    newest = found[-1]
    unsealed = not (newest / CHECKPOINT_CHECKSUMS).exists()
    if unsealed and len(found) > 1 and (found[-2] / CHECKPOINT_CHECKSUMS).exists():
        # The run stopped between torchrl's publish and the seal: the previous one is whole.
        log.warning("%s: %s was not sealed (the run stopped while saving it); resuming from %s",
                    algo, newest, found[-2])
        newest = found[-2]
    return verify_checkpoint(newest)


def _prune_checkpoints(ckpt_dir: Path, keep: Path) -> None:
    # torchrl reports the saved path absolute; ckpt_dir may be relative (``--out runs/x``) or
    # reached through a link, so the paths are compared resolved
    keep = Path(keep).resolve()
    for old in _checkpoint_dirs(ckpt_dir):
        if old.resolve() != keep:
            tombstone = old.with_name(f".{old.name}.delete-{uuid.uuid4().hex[:8]}")
            os.replace(old, tombstone)
            shutil.rmtree(tombstone, ignore_errors=True)


def _check_resumable(path: Path, algo: str, config: OffPolicyConfig) -> None:
    saved = Checkpoint.read_component(path, "config", default=None)
    if saved is None:
        return
    saved = dict(saved)
    if saved.pop("algo", algo) != algo:
        raise ValueError(
            f"checkpoint {path} was written by another algorithm; cannot resume {algo}"
        )
    current = config.to_dict()
    changed = {k for k in current if k in saved and saved[k] != current[k]} - _RESUMABLE_FIELDS
    if changed:
        raise ValueError(
            f"cannot resume from {path}: config fields {sorted(changed)} differ from the saved "
            f"run ({ {k: saved[k] for k in changed} } vs { {k: current[k] for k in changed} }); "
            "pass resume=False to start over"
        )
