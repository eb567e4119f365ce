"""The threshold test: novel when the mean return of the last k episodes is below one threshold.

Choice of the threshold test's threshold (``novelty="threshold"``, :class:`NoveltyDetector`,
:func:`novelty_threshold`, ``TaskFamily.novelty_margin``), kept for comparison. The
reference is ``U_min``, the worst own-task return of the source policies (each policy evaluated
on the task it was trained for, :func:`own_task_returns`): a reused policy on a target close to
one of the sources should do about as well as that source's policy does at home, and the least
good of them bounds what "about as well" can mean. The threshold is ``U_min - margin``, the
margin in the domain's return units (as BPR's ``eps_U``): what a near target may cost beyond
``U_min`` is an absolute amount (steps off the goal, steps not balanced), not a fraction of
``U_min``. The built-in families' margins (:mod:`torchrl_bpr.presets`) sit in the gap between
what near and far targets cost their libraries' policies (``docs/settings.md``: how they were
measured).

Choice of ``window`` (k = :data:`DEFAULT_WINDOW` = 2), the window of every novelty test: one
episode can be poor on a near target (the belief settles during it), and a learning phase is
expensive, so one episode alone should not trigger it; two episodes of K = 10 still leave eight
for reusing the new entry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .. import envs
from ..library import PolicyLibrary
from ..rollout import evaluate_policies
from ..trainers._common import derive_seed

#: k, the number of episodes whose mean return is compared with the threshold.
DEFAULT_WINDOW = 2


def novelty_threshold(own_returns: Sequence[float] | torch.Tensor, margin: float) -> float:
    """``U_min - margin``, ``U_min`` the worst of the source policies' own-task returns.

    Args:
        own_returns: the mean return of each source policy on its own source task.
        margin: how far below ``U_min`` the threshold lies, in return units
            (``TaskFamily.novelty_margin``).

    Examples:
        >>> novelty_threshold([95.5, 100.0], margin=25.0)
        70.5
    """
    own = torch.as_tensor(own_returns, dtype=torch.float64).reshape(-1)
    if own.numel() == 0 or not torch.isfinite(own).all():
        raise ValueError(f"own_returns must be finite numbers, got {own_returns}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    worst = float(own.min())
    return worst - float(margin)


def default_margin(domain, own_returns=None, margin: float | None = None) -> float:
    """``margin`` if given, else the family's ``novelty_margin`` (``domain``: a name,
    ``"module:ATTR"`` or a :class:`~torchrl_bpr.presets.TaskFamily`), else a quarter of the
    largest own-task return's size (at least 1), for a family without a measured margin.

    Examples:
        >>> default_margin("nav2d"), default_margin(None, [40.0, 80.0])
        (250.0, 20.0)
    """
    if margin is not None:
        return float(margin)
    family_margin = None if domain is None else envs.get_domain(domain).novelty_margin
    if family_margin is not None:
        return float(family_margin)
    if own_returns is None:
        raise ValueError(f"no novelty margin for domain {domain!r}: pass margin or own returns")
    own = torch.as_tensor(own_returns, dtype=torch.float64)
    return max(0.25 * float(own.abs().max()), 1.0)


def own_task_returns(
    domain: str, library: PolicyLibrary, *, episodes: int = 5, seed: int = 0
) -> torch.Tensor:
    """``[n]`` mean undiscounted return of each library policy on its own task (the harness's
    episodes: torchrl ``Collector``, deterministic policy)."""
    out = []
    for j, task in enumerate(library.tasks):
        r = evaluate_policies(domain, [dict(task.params)], [task.policy], episodes=episodes,
                              seed=derive_seed(seed, "own", j))["returns"]
        out.append(r.mean())
    return torch.stack(out).to(torch.float64)


class NoveltyDetector:
    """Flags a task as new when the mean return of the last ``window`` episodes is below ``threshold``.

    Args:
        threshold: the return below which the task counts as unknown (:func:`novelty_threshold`).
        window: k, the number of episodes averaged; no decision before k episodes.

    Examples:
        >>> d = NoveltyDetector(threshold=50.0, window=3)
        >>> [d.update(r) for r in (90.0, 10.0, 60.0, 30.0)], d.window_mean
        ([False, False, False, True], 33.333333333333336)
    """

    kind = "threshold"

    def __init__(self, threshold: float, window: int = DEFAULT_WINDOW):
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        self.threshold = float(threshold)
        self.window = int(window)
        self.returns: list[float] = []

    def reset(self) -> None:
        """Forget the returns (a new reuse phase)."""
        self.returns = []

    @property
    def window_mean(self) -> float | None:
        """Mean of the last ``window`` returns (``None`` before ``window`` episodes)."""
        if len(self.returns) < self.window:
            return None
        return sum(self.returns[-self.window:]) / self.window

    #: None, since the threshold is one for all sources
    num_sources = None

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode's return; ``True`` when the window mean is below the threshold
        (``source``, the settled source, and ``log_likelihood`` are not used)."""
        self.returns.append(float(episode_return))
        mean = self.window_mean
        return mean is not None and mean < self.threshold

    def reason(self) -> str:
        """Why the last decision was novel, in words."""
        return f"mean return {self.window_mean:.2f} of the last episodes < threshold " \
               f"{self.threshold:.2f}"

    def record(self) -> dict:
        """The threshold and its window (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": 0,
                "threshold": self.threshold}

