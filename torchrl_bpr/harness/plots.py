"""The recipes' figures: mean return per episode with a 95% band, and a belief over time.

matplotlib comes with ``pip install -e .``; where it is missing anyway, the functions return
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
import math
import os
from pathlib import Path
from typing import Sequence

import torch

from .results import METHOD_NAMES, target_vectors

__all__ = ["HAS_MATPLOTLIB", "plot_belief", "plot_continual", "plot_returns",
           "plot_reuse"]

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
    return _save(fig, path)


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
    return _save(fig, path)


def plot_continual(path: str | os.PathLike, domain: str, targets: Sequence, ours: torch.Tensor,
                   bpr: torch.Tensor, scratch: torch.Tensor | None,
                   detected: Sequence[Sequence[int | None]], *, episodes: int) -> Path | None:
    """Return per episode on each target (``[n_targets, trials, K]`` returns): the continual
    agent, BPR and, when given, scratch; the learning phases (``detected[i][r]``: reuse
    episodes before trial r's first one on target i) marked."""
    if not HAS_MATPLOTLIB:
        return None
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    n = len(targets)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.6 * rows), squeeze=False)
    x = list(range(1, episodes + 1))
    for i, target in enumerate(targets):
        ax = axes[i // cols][i % cols]
        ax.plot(x, ours[i].mean(0).tolist(), marker="o", ms=3, label="Our method (continual)")
        ax.plot(x, bpr[i].mean(0).tolist(), marker="s", ms=3, label="BPR (fixed library)")
        if scratch is not None:
            ax.axhline(float(scratch[i].mean()), color="grey", ls="--", lw=1,
                       label="scratch (trained on the target)")
        marked = False
        for d in detected[i]:
            if d is not None:
                ax.axvline(d + 0.5, color="tab:red", alpha=0.35, lw=1.5,
                           label=None if marked else "learning phase")
                marked = True
        ax.set_title(f"target {target}")
        ax.set_xlabel("reuse episode")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("return")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle(f"{domain}: continual learning, {ours.shape[1]} trials")
    return _save(fig, path)


def plot_reuse(run, methods: dict[str, dict], out_dir: str | os.PathLike, *, belief_target: int,
               belief_episodes: int, source_names: Sequence[str]) -> dict[str, Path | None]:
    """The reuse recipe's figures in ``out_dir``: ``belief.png`` (where the method ran: its
    belief over the first ``belief_episodes`` episodes of trial 0 on target ``belief_target``
    of the :class:`~torchrl_bpr.harness.ReuseRun` ``run``) and ``returns.png`` (every method
    of ``methods``), by name; ``None`` where matplotlib is missing."""
    out_dir = Path(out_dir)
    figures = {}
    if "ours" in run.logs:
        log = run.logs["ours"]
        r = belief_target * run.trials
        target = target_vectors(run.domain, run.targets)[r // run.trials]
        shown = torch.where(log.episode[r] < belief_episodes, log.episode[r], -1)
        figures["belief"] = plot_belief(
            log.belief[r], shown, out_dir / "belief.png", source_names=source_names,
            correct=int(run.run_correct[r]), title=f"{run.domain}: belief on target {target}")
    figures["returns"] = plot_returns(
        methods, out_dir / "returns.png",
        title=f"{run.domain}: {len(run.targets)} targets x {run.trials} trials")
    return figures


def _save(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` to ``path`` (its folder made if needed) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
    return path
