"""The off-policy loop shared by the TD3 and DQN source-policy trainers.

Why a plain loop and not :class:`torchrl.trainers.Trainer` / ``TD3Trainer``: the loop below is
the one of ``pytorch/rl:sota-implementations/td3/td3.py`` (collector batch -> replay buffer ->
``utd_ratio * frames`` gradient steps -> periodic deterministic evaluation). ``TD3Trainer`` works
here (once its ``exploration_module`` argument is given, so its weight-sync hook matches the
collector's policy) and is not faster: on Pendulum-v1 with 256x256 networks, 1 thread, 3000 frames
and 2200 updates each, it took 23.6 s against 23.9 s for this loop (25.8 s against 27.6 s with the
runs in the other order): the same ~11 ms per update, which is the networks' own compute. It is
not used because it is marked experimental (it warns so) and because exact resume needs the
training environment reset and reseeded at each checkpoint (below), which its collector-driven
loop does not offer. Everything inside the loop is torchrl:
:class:`~torchrl.collectors.Collector`, :class:`~torchrl.data.TensorDictReplayBuffer` over
:class:`~torchrl.data.LazyTensorStorage`, :class:`~torchrl.collectors.Evaluator`,
:mod:`torchrl.checkpoint` and :mod:`torchrl.record.loggers`.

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
Changing any other training field is refused (``resume=False`` starts over).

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

import hashlib
import importlib.util
import json
import logging
import math
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tensordict
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.checkpoint import (
    Checkpoint,
    CheckpointAdapter,
    GlobalRNGState,
    RunCheckpointer,
    StateDictCheckpointAdapter,
)
from torchrl.collectors import Collector, Evaluator
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType
from torchrl.envs.transforms import RewardSum
from torchrl.modules import AdditiveGaussianModule
from torchrl.record.loggers import CSVLogger, Logger, generate_exp_name, get_logger

from torchrl_bpr._config import Config
from torchrl_bpr._io import load_torch, verify_checksums, write_checksums

_has_tqdm = importlib.util.find_spec("tqdm") is not None
if _has_tqdm:
    from tqdm.auto import tqdm

log = logging.getLogger(__name__)

#: Keys a source-policy transition carries; the replay buffer stores only these (the losses need
#: ("next", "terminated") to tell termination from time-limit truncation).
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
_EPISODE_REWARD = "episode_reward"
_CHECKPOINT_SUBDIR = "checkpoints"
#: The checksum record :func:`seal_checkpoint` writes into a checkpoint folder.
CHECKPOINT_CHECKSUMS = "checksums.json"
_CHECKPOINT_NAME = re.compile(r"checkpoint-\d+")
# The files a checkpoint of this package holds: JSON (manifest, schemas, tensordict metadata),
# torch.save files and raw memory-mapped tensors. Anything else (a pickle) is refused.
_CHECKPOINT_SUFFIXES = (".json", ".pt", ".memmap")
# Config fields that may change between a run and its resumption without changing what the
# first part of the run did.
_RESUMABLE_FIELDS = {"total_frames", "eval_every", "eval_episodes", "eval_max_steps", "num_threads"}


@dataclass(frozen=True)
class OffPolicyConfig(Config):
    """Hyperparameters shared by the off-policy trainers
    (:class:`~torchrl_bpr.trainers.TD3Config`, :class:`~torchrl_bpr.trainers.DQNConfig`).

    Frozen: a variant is ``dataclasses.replace(config, total_frames=...)``. ``to_dict()`` is what
    a checkpoint records and a resumed run is compared with; ``from_dict`` reads it back.

    Attributes:
        total_frames: environment frames to train for.
        init_random_frames: frames collected with a uniform random policy before learning starts.
        frames_per_batch: frames per collector batch; the gradient steps of a batch run after it.
        batch_size: transitions per gradient step.
        buffer_size: replay-buffer capacity (transitions).
        num_cells: hidden-layer widths of the actor and critic MLPs.
        activation: ``"relu"``, ``"tanh"`` or ``"elu"`` (ReLU is ~20% faster on CPU).
        lr: Adam learning rate.
        gamma: discount factor.
        utd_ratio: gradient updates per environment frame.
        eval_every: frames between deterministic evaluations (one more at the end).
        eval_episodes: episodes per evaluation, from a fixed seed so evaluations are comparable.
        eval_max_steps: step cap of an evaluation episode.
        checkpoint_every: frames per training segment: the training env is reset and reseeded
            at each segment start, and a checkpoint is written at each segment end when
            ``out_dir`` is given. Must be a multiple of ``frames_per_batch``.
        seed: seeds torch, the training environments and the evaluation episodes.
        num_threads: ``torch.set_num_threads`` value (process-wide); ``None`` leaves torch's
            setting alone.
    """

    total_frames: int = 20_000
    init_random_frames: int = 1000
    frames_per_batch: int = 200
    batch_size: int = 256
    buffer_size: int = 1_000_000
    num_cells: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    lr: float = 3e-4
    gamma: float = 0.99
    utd_ratio: float = 1.0
    eval_every: int = 5000
    eval_episodes: int = 5
    eval_max_steps: int = 1000
    checkpoint_every: int = 10_000
    seed: int = 0
    num_threads: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "num_cells", tuple(int(c) for c in self.num_cells))
        for name in ("total_frames", "checkpoint_every"):
            value = getattr(self, name)
            if value <= 0 or value % self.frames_per_batch:
                raise ValueError(
                    f"{name}={value} must be a positive multiple of "
                    f"frames_per_batch={self.frames_per_batch}"
                )
        if self.utd_ratio < 0:
            raise ValueError(f"utd_ratio must be >= 0, got {self.utd_ratio}")
        if self.eval_every <= 0 or self.eval_episodes <= 0:
            raise ValueError("eval_every and eval_episodes must be positive")


@dataclass
class TrainResult:
    """What a trainer returns.

    Attributes:
        policy: the trained actor, a :func:`torchrl_bpr.policies.make_policy` module in eval mode.
        policy_config: the config that rebuilds ``policy`` with ``make_policy``.
        eval_return: mean return of the final deterministic evaluation.
        history: one ``{"frame", "eval_return", "wall"}`` dict per evaluation.
        frames: environment frames trained on.
        wall_seconds: training wall time, summed over resumed parts.
        checkpoint: path of the last checkpoint written, if any.
    """

    policy: TensorDictModule
    policy_config: dict
    eval_return: float
    history: list[dict] = field(default_factory=list)
    frames: int = 0
    wall_seconds: float = 0.0
    checkpoint: Path | None = None


@dataclass
class OffPolicyAgent:
    """What an algorithm hands to :func:`run_off_policy`.

    Attributes:
        algo: short name (``"td3"``, ``"dqn"``), used for log and experiment names.
        policy: the deterministic actor being trained (a ``make_policy`` module).
        policy_config: its config.
        exploration_policy: the actor plus its exploration module, used by the collector.
        update: one gradient step ``(sampled_batch, update_index) -> {name: detached loss}``,
            including the target-network update when due.
        exploration_step: called with the number of new frames after every batch (annealing).
        components: checkpointable state (``state_dict`` objects), e.g. loss module, optimisers.
    """

    algo: str
    policy: TensorDictModule
    policy_config: dict
    exploration_policy: TensorDictModule
    update: Callable[[TensorDictBase, int], Mapping[str, torch.Tensor]]
    exploration_step: Callable[[int], None]
    components: dict[str, Any]


def action_half_range(action_spec: Bounded) -> float | torch.Tensor:
    """Half-width of a ``Bounded`` action box: a float when all dimensions agree, else a tensor.

    Gaussian noise scales in this package are fractions of it, as in TD3 (Fujimoto et al., 2018,
    https://arxiv.org/abs/1802.09477, whose code multiplies every noise std by ``max_action``).
    """
    half = ((action_spec.space.high - action_spec.space.low) / 2).float()
    return float(half.flatten()[0]) if bool((half == half.flatten()[0]).all()) else half


class GaussianExploration(AdditiveGaussianModule):
    """:class:`~torchrl.modules.AdditiveGaussianModule` with a cheaper step for a ``Bounded``
    action spec: the same noise draw, and the noisy action clamped into the bounds (what
    ``spec.project`` does, without its bounds test first). ``step(frames)`` with a constant sigma
    (``sigma_init == sigma_end``) applies its idempotent update once instead of ``frames`` times.
    Same buffers and state dict as the parent, so checkpoints are interchangeable.
    """

    def _add_noise(self, action: torch.Tensor) -> torch.Tensor:
        spec = None if self._spec is None else self._spec[self.action_key]
        if not isinstance(spec, Bounded):
            return super()._add_noise(action)
        mean = self.mean.expand(action.shape)
        std = self.std.expand(action.shape)
        if not mean.dtype.is_floating_point:
            mean = mean.to(torch.get_default_dtype())
        if not std.dtype.is_floating_point:
            std = std.to(torch.get_default_dtype())
        noise = torch.normal(mean=mean, std=std)
        if noise.device != action.device:
            noise = noise.to(action.device)
        action = action + noise * self.sigma
        low, high = spec.space.low, spec.space.high
        if low.device != action.device:
            low, high = low.to(action.device), high.to(action.device)
        return torch.clamp(action, low.expand_as(action), high.expand_as(action))

    def step(self, frames: int = 1) -> None:
        if frames > 1 and bool(self.sigma_init == self.sigma_end):
            # sigma <- max(sigma_end, sigma - 0) is idempotent: once is the same as `frames` times
            frames = 1
        super().step(frames)


def gaussian_exploration(action_spec: Bounded, sigma: float) -> AdditiveGaussianModule:
    """Constant additive Gaussian noise of std ``sigma * half-range``, projected into the bounds."""
    return GaussianExploration(
        spec=action_spec,
        sigma_init=1.0,
        sigma_end=1.0,  # constant noise, as in TD3
        mean=0.0,
        std=torch.as_tensor(action_half_range(action_spec), dtype=torch.float32)
        .mul(sigma)
        .tolist(),
    )


def derive_seed(seed: int, *tags: Any) -> int:
    """A 31-bit seed derived from ``seed`` and ``tags``, stable across runs and processes.

    Examples:
        >>> derive_seed(0, "train", 0) == derive_seed(0, "train", 0) != derive_seed(0, "eval")
        True
    """
    text = "/".join(str(t) for t in (seed, *tags))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def evaluate(evaluator: Evaluator, seed: int) -> float:
    """Mean deterministic return of ``evaluator``'s episodes, seeded so repeats are identical.

    The :class:`~torchrl.collectors.Evaluator` runs under ``ExplorationType.DETERMINISTIC``, so
    exploration modules are inert; the torch RNG is forked so evaluating does not change training.
    """
    with torch.random.fork_rng(devices=[]):
        episodes = evaluator.evaluate_episodes(seed=seed)
    return float(episodes["episode_reward"].float().mean())


def make_evaluator(env: EnvBase, policy: TensorDictModule, config: OffPolicyConfig) -> Evaluator:
    """Deterministic-policy :class:`~torchrl.collectors.Evaluator` on ``env`` (thread backend)."""
    return Evaluator(
        env,
        policy,
        num_trajectories=config.eval_episodes,
        max_steps=config.eval_max_steps,
        exploration_type=ExplorationType.DETERMINISTIC,
    )


def make_logger(logger: Logger | str | None, out_dir: Path | None, algo: str) -> Logger | None:
    """Resolve the ``logger`` argument of the trainers.

    ``None``: a :class:`~torchrl.record.loggers.CSVLogger` writing ``out_dir/logs/scalars/*.csv``
    when ``out_dir`` is given (CSV files are appended to on resume), else no logger. A string:
    :func:`~torchrl.record.loggers.get_logger` of that type (``"csv"``, ``"tensorboard"``,
    ``"wandb"``, ...; ``""`` means none), under a new :func:`generate_exp_name` experiment each
    call (a resumed run therefore logs to a new experiment; pass a logger to continue one). A
    :class:`~torchrl.record.loggers.Logger`: used as is.
    """
    if isinstance(logger, Logger):
        return logger
    if logger is None:
        if out_dir is None:
            return None
        # video_format="pt" keeps the CSV logger free of video dependencies (get_logger's csv
        # default is mp4, which needs torchcodec).
        return CSVLogger(exp_name="logs", log_dir=str(out_dir), video_format="pt")
    if logger == "":
        return None
    return get_logger(
        logger,
        logger_name=str(out_dir if out_dir is not None else "runs"),
        experiment_name=generate_exp_name(algo.upper(), "bpr"),
    )


def build_replay_buffer(config: OffPolicyConfig) -> TensorDictReplayBuffer:
    """Uniform replay over a :class:`~torchrl.data.LazyTensorStorage` of ``config.buffer_size``.

    No batch size is bound: :func:`run_off_policy` samples all the steps of a batch at once.
    """
    return TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size))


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
            component.storage[:n].memmap(path / "data")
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
            component.storage.set(torch.arange(state["len"]), data)
        component.writer.load_state_dict(state["writer"])
        component.sampler.load_state_dict(state["sampler"])
        return None


class NoPickleStateDictAdapter(StateDictCheckpointAdapter):
    """torchrl's state-dict adapter, refusing any payload whose loading would unpickle objects.

    Only the payload this package writes is accepted: the ``state/`` tensordict directory and
    its ``state.json`` schema, read once with ``allow_pickle=False`` before torchrl's loader
    reads it (torchrl calls ``tensordict.load`` without that argument). ``torch.load`` is
    forced to ``weights_only=True``. Saving is torchrl's, unchanged, so checkpoints keep
    torchrl's format and ``adapter_id``.
    """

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
    for old in _checkpoint_dirs(ckpt_dir):
        if old != keep:
            tombstone = old.with_name(f".{old.name}.delete-{uuid.uuid4().hex[:8]}")
            os.replace(old, tombstone)
            shutil.rmtree(tombstone, ignore_errors=True)


def _make_train_env(make_env: Callable[[], EnvBase], seed: int) -> EnvBase:
    env = make_env()
    if _EPISODE_REWARD not in env.observation_spec.keys() and not _sums_own_returns(env):
        # RewardSum only feeds the training-return log; it is not stored in the replay buffer.
        env = env.append_transform(RewardSum())  # a TransformedEnv gets it appended: no nesting
    env.set_seed(seed)
    return env


def _sums_own_returns(env: EnvBase) -> bool:
    """Whether the loop sums the training-episode returns itself (:class:`_EpisodeReturns`)
    instead of a :class:`~torchrl.envs.transforms.RewardSum` on the env: a single unbatched env
    with one scalar reward, the case where the transform is only per-step overhead."""
    return (env.batch_size == torch.Size([]) and list(env.reward_keys) == ["reward"]
            and env.reward_spec.shape == torch.Size([1]) and "done" in env.done_keys)


class _EpisodeReturns:
    """The training-episode returns that :class:`~torchrl.envs.transforms.RewardSum` reports at
    each ``done`` step of an unbatched env, from the rewards of consecutive collector batches:
    the same sequential sum in the reward's dtype, restarted after each ``done``."""

    def __init__(self) -> None:
        self._carry: np.ndarray | None = None  # the open episode's partial sum

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor | None:
        """The returns of the episodes that end in this batch, or ``None`` if none does."""
        r = reward.reshape(-1).cpu().numpy()
        zero = r.dtype.type(0)
        carry = zero if self._carry is None else self._carry
        returns, start = [], 0
        for end in np.flatnonzero(done.reshape(-1).cpu().numpy()):
            returns.append(_sequential_sum(carry, r[start:end + 1]))
            carry, start = zero, end + 1
        self._carry = _sequential_sum(carry, r[start:])
        return torch.from_numpy(np.asarray(returns, dtype=r.dtype)) if returns else None


def _sequential_sum(carry: np.generic, r: np.ndarray) -> np.generic:
    """``carry + r[0] + r[1] + ...`` added one by one in ``r``'s dtype, as ``RewardSum`` adds."""
    return np.add.accumulate(np.concatenate(([carry], r)))[-1]


def _collector(
    make_env: Callable[[], EnvBase],
    policy: TensorDictModule,
    *,
    seed: int,
    frames_per_batch: int,
    total_frames: int,
    init_random_frames: int = 0,
) -> Collector:
    return Collector(
        _make_train_env(make_env, seed),
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
        # No ("collector", "traj_ids"): the buffer keeps only TRANSITION_KEYS, and the per-step
        # bookkeeping was about a fifth of a Pendulum frame's collection time.
        track_traj_ids=False,
    )


def run_off_policy(
    make_env: Callable[[], EnvBase],
    config: OffPolicyConfig,
    agent: OffPolicyAgent,
    *,
    out_dir: str | Path | None = None,
    logger: Logger | str | None = None,
    progress: bool = True,
    resume: bool = True,
) -> TrainResult:
    """Train ``agent`` off-policy on ``make_env``: the loop behind ``train_td3`` and ``train_dqn``.

    See the module docstring for the segment/checkpoint scheme. ``torch.manual_seed(config.seed)``
    must have been called by the algorithm *before* building its networks.

    Returns:
        A :class:`TrainResult` with the trained ``agent.policy``.
    """
    out_dir = None if out_dir is None else Path(out_dir)
    replay_buffer = build_replay_buffer(config)
    run_state: dict[str, Any] = {"frames": 0, "updates": 0, "history": [], "wall_seconds": 0.0}

    checkpoint = Checkpoint(run_state=run_state, config={"algo": agent.algo, **config.to_dict()})
    no_pickle = NoPickleStateDictAdapter()
    for name, component in {**agent.components, "rng": GlobalRNGState()}.items():
        checkpoint.register(
            name, component, adapter=no_pickle if hasattr(component, "load_state_dict") else None
        )
    checkpoint.register("replay_buffer", replay_buffer, adapter=FilledReplayBufferAdapter())
    runner = None
    last_path: Path | None = None
    if out_dir is not None:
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
        if existing:
            _check_resumable(runner.resume_path, agent.algo, config)
            # Restores every component, the RNG state last (RunCheckpointer's contract).
            runner.restore()
            last_path = runner.resume_path
            log.info("%s: resumed from %s at frame %d", agent.algo, last_path, run_state["frames"])
            if run_state["frames"] > config.total_frames:
                log.warning(
                    "%s: the checkpoint in %s is at frame %d, past total_frames=%d: nothing is "
                    "trained and the result is the checkpoint's policy",
                    agent.algo, ckpt_dir, run_state["frames"], config.total_frames)

    eval_env = make_env()
    evaluator = make_evaluator(eval_env, agent.policy, config)
    eval_seed = derive_seed(config.seed, "eval")
    exp_logger = make_logger(logger, out_dir, agent.algo)
    if exp_logger is not None and run_state["frames"] == 0:
        exp_logger.log_hparams({"algo": agent.algo, **config.to_dict()})
    pbar = None
    if progress and _has_tqdm:
        pbar = tqdm(total=config.total_frames, initial=run_state["frames"], desc=agent.algo)
    elif progress:
        log.info("tqdm is not installed: no progress bar")

    def log_scalars(values: Mapping[str, float], step: int) -> None:
        if exp_logger is not None:
            for name, value in values.items():
                exp_logger.log_scalar(name, float(value), step=step)

    wall_at_start = run_state["wall_seconds"]
    t_start = time.perf_counter()
    every = config.checkpoint_every
    try:
        while run_state["frames"] < config.total_frames:
            start = run_state["frames"]
            seg_end = min(config.total_frames, (start // every + 1) * every)
            collector = _collector(
                make_env,
                agent.exploration_policy,
                seed=derive_seed(config.seed, "train", start),
                frames_per_batch=config.frames_per_batch,
                total_frames=seg_end - start,
                init_random_frames=max(0, config.init_random_frames - start),
            )
            episode_returns = _EpisodeReturns()  # a segment starts with a reset
            t_prev = time.perf_counter()
            try:
                for batch in collector:
                    n = batch.numel()
                    replay_buffer.extend(batch.reshape(-1).select(*TRANSITION_KEYS))
                    frames = run_state["frames"] = run_state["frames"] + n
                    losses = _learn(agent, config, replay_buffer, run_state, n)
                    agent.exploration_step(n)
                    scalars = {f"train/{k}": v for k, v in losses.items()}
                    done = batch["next", "done"].squeeze(-1)
                    if _EPISODE_REWARD in batch["next"].keys():
                        if done.any():
                            scalars["train/episode_return"] = float(
                                batch["next", _EPISODE_REWARD][done].mean()
                            )
                    else:
                        ended = episode_returns(batch["next", "reward"], done)
                        if ended is not None:
                            scalars["train/episode_return"] = float(ended.mean())
                    now = time.perf_counter()
                    scalars["train/fps"] = n / max(now - t_prev, 1e-9)  # collection + updates
                    t_prev = now
                    log_scalars(scalars, frames)
                    due = frames // config.eval_every > (frames - n) // config.eval_every
                    if due or frames >= config.total_frames:
                        ret = _record_eval(evaluator, eval_seed, run_state, wall_at_start, t_start)
                        log_scalars({"eval/return": ret}, frames)
                        if pbar is not None:
                            pbar.set_postfix(eval_return=f"{ret:.1f}")
                    if pbar is not None:
                        pbar.update(n)
            finally:
                collector.shutdown()
            run_state["wall_seconds"] = wall_at_start + time.perf_counter() - t_start
            if runner is not None:
                saved = runner.save(run_state["frames"], force=True)
                if saved is not None:
                    seal_checkpoint(saved)
                    _prune_checkpoints(ckpt_dir, keep=saved)
                    last_path = saved
        if not run_state["history"] or run_state["history"][-1]["frame"] != run_state["frames"]:
            # Defensive: the loop above always ends on an evaluation of the final frame.
            _record_eval(evaluator, eval_seed, run_state, wall_at_start, t_start)
    finally:
        if pbar is not None:
            pbar.close()
        evaluator.shutdown()
        if not eval_env.is_closed:
            eval_env.close()

    agent.policy.eval()
    return TrainResult(
        policy=agent.policy,
        policy_config=dict(agent.policy_config),
        eval_return=run_state["history"][-1]["eval_return"],
        history=[dict(h) for h in run_state["history"]],
        frames=run_state["frames"],
        wall_seconds=run_state["wall_seconds"],
        checkpoint=last_path,
    )


def _learn(
    agent: OffPolicyAgent,
    config: OffPolicyConfig,
    replay_buffer: TensorDictReplayBuffer,
    run_state: dict[str, Any],
    new_frames: int,
) -> dict[str, float]:
    """The gradient steps owed for ``new_frames`` new frames; mean losses of the batch."""
    if run_state["frames"] < config.init_random_frames:
        return {}
    num_updates = round(new_frames * config.utd_ratio)
    if num_updates == 0:
        return {}
    # One sample call for all the steps of a batch: the buffer does not change between them, so
    # this is the same i.i.d. uniform sampling as one call per step, with far less overhead.
    samples = replay_buffer.sample(num_updates * config.batch_size).reshape(
        num_updates, config.batch_size
    )
    totals: dict[str, list[torch.Tensor]] = {}
    for step_batch in samples.unbind(0):  # views, and cheaper than indexing step by step
        out = agent.update(step_batch, run_state["updates"])
        run_state["updates"] += 1
        for k, v in out.items():
            totals.setdefault(k, []).append(v)
    return {k: float(torch.stack(v).mean()) for k, v in totals.items()}


def _record_eval(
    evaluator: Evaluator,
    seed: int,
    run_state: dict[str, Any],
    wall_at_start: float,
    t_start: float,
) -> float:
    ret = evaluate(evaluator, seed)
    wall = wall_at_start + time.perf_counter() - t_start
    run_state["history"].append({"frame": run_state["frames"], "eval_return": ret, "wall": wall})
    log.info("frame %d: eval return %.2f (%.0fs)", run_state["frames"], ret, wall)
    return ret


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
