"""The recipes' figures: mean return per episode with a 95% band, and a belief over time.

matplotlib is optional (``pip install torchrl-bpr[plots]``): without it the functions return
``None`` and write nothing. They use the Agg backend, so they run without a display.

Examples:
    >>> from torchrl_bpr.harness.plots import HAS_MATPLOTLIB, plot_returns
    >>> summaries = {"ours": {"per_episode_mean": [-60.0, -50.0], "per_episode_ci_low": [-62.0, -51.0],
    ...                       "per_episode_ci_high": [-58.0, -49.0]}}
    >>> import tempfile, os
    >>> path = plot_returns(summaries, os.path.join(tempfile.mkdtemp(), "r.png"), title="nav2d")
    >>> (path is not None) == HAS_MATPLOTLIB
    True
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Sequence

import torch

from .results import METHOD_NAMES

__all__ = ["HAS_MATPLOTLIB", "plot_belief", "plot_returns"]

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display on CI or a headless box
    import matplotlib.pyplot as plt

    return plt


def plot_returns(
    summaries: dict[str, dict], path: str | os.PathLike, *, title: str = "",
    names: dict[str, str] | None = None,
) -> Path | None:
    """Mean return per episode, one line per entry of ``summaries`` with its 95% bootstrap band.

    Args:
        summaries: ``{label: summary}`` with ``per_episode_mean`` and, for the band,
            ``per_episode_ci_low`` / ``per_episode_ci_high`` (what ``summarise`` writes).
        path: the PNG to write.

    Keyword Args:
        title: the figure title.
        names: display names of the labels (default: the paper's method names).
    """
    if not HAS_MATPLOTLIB:
        return None
    plt = _pyplot()
    names = {**METHOD_NAMES, **(names or {})}
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, s in summaries.items():
        mean = s["per_episode_mean"]
        x = list(range(1, len(mean) + 1))
        (line,) = ax.plot(x, mean, marker="o", ms=3, label=names.get(label, label))
        low, high = s.get("per_episode_ci_low"), s.get("per_episode_ci_high")
        if low is not None and high is not None and None not in low and None not in high:
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel("mean return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_belief(
    belief: torch.Tensor, episode: torch.Tensor, path: str | os.PathLike, *,
    source_names: Sequence[str] | None = None, correct: int | None = None, title: str = "",
) -> Path | None:
    """The belief over the source tasks at each step of one run, episode ends marked.

    Args:
        belief: ``[S, n]`` the belief after each step (NaN rows, past the run's end, are cut).
        episode: ``[S]`` the episode of each step (``-1`` past the end).
        path: the PNG to write.

    Keyword Args:
        source_names: legend labels of the n sources.
        correct: the correct source, drawn thicker.
        title: the figure title.
    """
    if not HAS_MATPLOTLIB:
        return None
    plt = _pyplot()
    keep = episode >= 0
    belief, episode = belief[keep].double(), episode[keep]
    steps = torch.arange(1, belief.shape[0] + 1)
    n = belief.shape[-1]
    source_names = list(source_names) if source_names is not None else [f"source {j}" for j in range(n)]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(n):
        ax.plot(steps, belief[:, j], lw=2.5 if j == correct else 1.2,
                label=source_names[j] + (" (correct)" if j == correct else ""))
    ends = (torch.nonzero(episode[1:] != episode[:-1]).reshape(-1) + 1).tolist()
    for e in ends:
        ax.axvline(e + 0.5, color="grey", lw=0.6, ls="--")
    ax.set_xlabel("step (episodes separated by dashed lines)")
    ax.set_ylabel("belief")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
