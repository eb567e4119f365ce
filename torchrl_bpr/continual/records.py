"""What the agent records of a target: its reuse episodes and its learning phases."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch


@dataclass
class EpisodeRecord:
    """One reuse episode.

    Attributes:
        episode: index within the target (0-based).
        segment: the reuse phase it belongs to (0 before the first learning phase, 1 after...).
        library_size: tasks in the library during the episode.
        ret: undiscounted return.
        discounted: discounted return.
        length: steps.
        policy_index: ``[length]`` library policy acted with at each step.
        belief: ``[length, library_size]`` the belief after each step (``None`` without one).
        window_mean: the novelty detector's window mean after the episode (``None`` before k).
        log_likelihood: ``[length, library_size]`` each step's ``log P_j`` under every source
            model, as the belief's update computed it (``None`` without a belief).
    """

    episode: int
    segment: int
    library_size: int
    ret: float
    discounted: float
    length: int
    policy_index: torch.Tensor
    belief: torch.Tensor | None
    window_mean: float | None = None
    log_likelihood: torch.Tensor | None = None


@dataclass
class TargetRun:
    """Everything :meth:`~torchrl_bpr.continual.ContinualAgent.run_target` did on one target task.

    Attributes:
        target_index: position of the target in the agent's sequence.
        params: the target task's parameters.
        episodes: the reuse episodes, in order.
        learning: one dict per learning phase (new entry, frames, evaluation, seconds).
        detected_after: reuse episodes played when the first learning phase started
            (``None``: the target was reused without learning).
        correct_source: the library entry the last reuse phase should identify: the new entry
            when one was learned, else the hindsight-best library policy on the target.
        identification_steps: steps of the last reuse phase until the belief's argmax is
            ``correct_source`` and stays there (NaN if it never settles there).
        library_size_before / library_size_after: library tasks at the start and at the end.
    """

    target_index: int
    params: dict
    episodes: list[EpisodeRecord] = field(default_factory=list)
    learning: list[dict] = field(default_factory=list)
    detected_after: int | None = None
    correct_source: int | None = None
    identification_steps: float = float("nan")
    library_size_before: int = 0
    library_size_after: int = 0
    seconds: float = 0.0

    @property
    def returns(self) -> torch.Tensor:
        """``[K]`` undiscounted return of each reuse episode."""
        return torch.tensor([e.ret for e in self.episodes], dtype=torch.float64)

    @property
    def learned(self) -> bool:
        """Whether a learning phase added an entry (a rejected one does not count)."""
        return any(x.get("learned", True) for x in self.learning)

    @property
    def rejected(self) -> int:
        """Learning phases whose policy was discarded (``ContinualAgent(admit_worse=False)``)."""
        return sum(bool(x.get("rejected")) for x in self.learning)

    @property
    def new_entry(self) -> int | None:
        """Library index of the last entry learned on this target (``None``: none)."""
        added = [x["index"] for x in self.learning if x.get("learned", True)]
        return added[-1] if added else None

    @property
    def settled_on(self) -> int | None:
        """The library entry the belief put most mass on at the last step (``None``: no
        belief was recorded)."""
        last = next((e for e in reversed(self.episodes) if e.belief is not None), None)
        return None if last is None or last.belief.numel() == 0 else int(last.belief[-1].argmax())

    def segment(self, index: int = -1) -> list[EpisodeRecord]:
        """The episodes of one reuse phase (default: the last)."""
        segments = sorted({e.segment for e in self.episodes})
        if not segments:
            return []
        return [e for e in self.episodes if e.segment == segments[index]]

    def summary(self) -> dict:
        """A JSON-friendly digest (no per-step logs)."""
        ident = self.identification_steps
        return {
            "target_index": self.target_index,
            "params": _jsonable(self.params),
            "returns": [e.ret for e in self.episodes],
            "segments": [e.segment for e in self.episodes],
            "library_sizes": [e.library_size for e in self.episodes],
            "window_means": [e.window_mean for e in self.episodes],
            "learned": self.learned,
            "rejected": self.rejected,
            "detected_after": self.detected_after,
            "learning": [_jsonable(x) for x in self.learning],
            "correct_source": self.correct_source,
            "identification_steps": None if math.isnan(ident) else ident,
            "settled_on": self.settled_on,
            "library_size_before": self.library_size_before,
            "library_size_after": self.library_size_after,
            "seconds": self.seconds,
        }


def _jsonable(obj):
    """Tuples to lists, tensors to numbers or lists, NaN/inf to None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj
