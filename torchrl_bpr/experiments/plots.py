"""The recipes' figures, drawn from their ``results.json``, and the command that redraws them.

Every figure is drawn from what the run's ``results.json`` stores (``docs/results_format.md``),
so a committed run folder can be redrawn without rerunning anything:

- ``returns.png`` (reuse and sample size, :func:`plot_returns`): the mean return per episode of
  each method (or sample size N) with its band, the 95% bootstrap interval of that mean over the
  distinct (target, trial) runs (``per_episode_ci_low`` / ``per_episode_ci_high``,
  :func:`~torchrl_bpr.experiments.stats.summarise_returns`: 2000 resamples, percentile interval).
  Every domain's return is a sum of rewards: higher is better.
- ``belief.png`` (reuse, :func:`plot_belief`): the method's belief over the source tasks on one
  run (``belief_example``: trial 0 on one target), from the prior at step 0 through the first
  episodes, with a log-scale panel over the first steps, where identification happens; the step
  where the belief's argmax settles on the correct source
  (:func:`~torchrl_bpr.rollout.identification_steps`, over the whole run) is marked.
- ``returns.png`` (continual, :func:`plot_continual`): the continual agent and BPR per target,
  scratch's level, the learning phases.

:func:`draw_figures` draws the figures of a results dict (what the recipes call),
:func:`redraw` those of a run folder, and the command redraws folders in place::

    python recipes/replot.py runs/reuse-nav2d runs/size-nav2d

matplotlib comes with ``pip install -e .``; where it is missing anyway, the functions return
``None`` and write nothing. They use the Agg backend, so they run without a display.

Examples:
    >>> from torchrl_bpr.experiments.plots import HAS_MATPLOTLIB, plot_returns
    >>> summaries = {"ours": {"per_episode_mean": [-60.0, -50.0], "per_episode_ci_low": [-62.0, -51.0],
    ...                       "per_episode_ci_high": [-58.0, -49.0], "distinct_runs": 4}}
    >>> import tempfile, os
    >>> path = plot_returns(summaries, os.path.join(tempfile.mkdtemp(), "r.png"), title="nav2d")
    >>> (path is not None) == HAS_MATPLOTLIB
    True
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import math
import os
from pathlib import Path
from typing import Sequence

import torch

from .._io import atomic_write_bytes
from ..rollout import identification_steps
from .results import (
    METHOD_NAMES,
    TABLE_ORDER,
    display_name,
    read_results_file,
    recorded_belief,
)
from .stats import summarise_returns

__all__ = ["BELIEF_EPISODES", "HAS_MATPLOTLIB", "belief_figure", "continual_figures",
           "draw_figures", "main", "plot_belief", "plot_continual", "plot_returns", "redraw",
           "reuse_figures", "sample_size_figures", "wrote_line"]

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None

#: How many episodes of the example run ``belief.png`` shows (identification happens early).
BELIEF_EPISODES = 2
#: How many first steps the belief's log-scale panel shows.
BELIEF_ZOOM_STEPS = 20
#: The floor of the log-scale panel (smaller beliefs are drawn on it).
BELIEF_LOG_FLOOR = 1e-12
#: The y label of every return plot.
RETURN_LABEL = "return (higher is better)"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display on CI or a headless box
    import matplotlib.pyplot as plt

    return plt


def band_text(summaries: dict[str, dict]) -> str:
    """What the band of :func:`plot_returns` is, with the number of runs it is over.

    Examples:
        >>> band_text({"ours": {"distinct_runs": 12}})
        'band: 95% bootstrap interval of the mean over the 12 distinct runs'
    """
    counts = {s.get("distinct_runs") for s in summaries.values()}
    over = (f"the {counts.pop()} distinct runs" if len(counts) == 1 and None not in counts
            else "its distinct (target, trial) runs")
    return f"band: 95% bootstrap interval of the mean over {over}"


def plot_returns(
    summaries: dict[str, dict], path: str | os.PathLike, *, title: str = "",
    names: dict[str, str] | None = None, caption: str = "",
) -> Path | None:
    """Mean return per episode, one line per entry of ``summaries`` with its 95% bootstrap band.

    Args:
        summaries: ``{label: summary}`` with ``per_episode_mean`` and, for the band,
            ``per_episode_ci_low`` / ``per_episode_ci_high`` (what ``summarise`` writes; the
            legend says how many runs the band is over from ``distinct_runs``).
        path: the PNG to write.

    Keyword Args:
        title: the figure title.
        names: display names of the labels (default: the paper's method names).
        caption: a line under the axes (what the lines are).
    """
    if not HAS_MATPLOTLIB:
        return None
    plt = _pyplot()
    from matplotlib.patches import Patch

    names = {**METHOD_NAMES, **(names or {})}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    banded = False
    counts = {s.get("distinct_runs") for s in summaries.values()}
    for label, s in summaries.items():
        mean = s["per_episode_mean"]
        x = list(range(1, len(mean) + 1))
        shown = names.get(label, label)
        if len(counts) > 1 and s.get("distinct_runs") is not None:  # say each one's count
            shown += f" ({s['distinct_runs']} distinct runs)"
        (line,) = ax.plot(x, [math.nan if v is None else v for v in mean], marker="o", ms=3,
                          label=shown)
        low, high = s.get("per_episode_ci_low"), s.get("per_episode_ci_high")
        if low is not None and high is not None and None not in low and None not in high:
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, lw=0)
            banded = True
    handles, _ = ax.get_legend_handles_labels()
    if banded:
        handles.append(Patch(color="grey", alpha=0.3, label=band_text(summaries)))
    ax.set_xlabel("episode")
    ax.set_ylabel(RETURN_LABEL)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, fontsize=7)
    if caption:
        fig.text(0.01, 0.01, caption, fontsize=7, ha="left", va="bottom", wrap=True)
    return _save(fig, path, bottom=0.14 if caption else None)


def belief_figure(
    belief: torch.Tensor, episode: torch.Tensor, *, source_names: Sequence[str] | None = None,
    correct: int | None = None, title: str = "", prior: Sequence[float] | None = None,
    episodes: int | None = None, zoom: int = BELIEF_ZOOM_STEPS,
):
    """The figure of :func:`plot_belief` (not saved): the matplotlib ``Figure``.

    The identification marker is the line whose ``get_gid()`` is ``"identification"`` in each
    panel, at the step :func:`~torchrl_bpr.rollout.identification_steps` gives over the whole
    run (also past the shown episodes: then the legend says so and no line is drawn).
    """
    plt = _pyplot()
    keep = episode >= 0
    belief, episode = belief[keep].double(), episode[keep]
    n = belief.shape[-1]
    prior = (torch.full((n,), 1.0 / n, dtype=torch.float64) if prior is None
             else torch.as_tensor(prior, dtype=torch.float64))
    ident = math.nan
    if correct is not None and belief.shape[0] > 0:
        ident = float(identification_steps(belief[None], torch.ones(1, belief.shape[0],
                                                                    dtype=torch.bool),
                                           torch.tensor([int(correct)]))[0])
    shown = int((episode < episodes).sum()) if episodes is not None else belief.shape[0]
    trajectory = torch.cat([prior[None], belief[:shown]])  # step 0: the prior
    steps = torch.arange(trajectory.shape[0])
    names = (list(source_names) if source_names is not None
             else [f"source {j}" for j in range(n)])
    starts = (torch.nonzero(episode[1:shown] != episode[:shown - 1]).reshape(-1) + 1).tolist()

    fig, (ax, zax) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
    last = min(zoom, shown)
    for j in range(n):
        kw = {"lw": 2.5 if j == correct else 1.2,
              "label": names[j] + (" (correct source)" if j == correct else "")}
        (line,) = ax.plot(steps, trajectory[:, j], **kw)
        zax.plot(steps[:last + 1], trajectory[:last + 1, j].clamp_min(BELIEF_LOG_FLOOR),
                 marker="o", ms=2.5, lw=kw["lw"], color=line.get_color())
    for k, e in enumerate(starts):  # step e + 1 is the first of the next episode
        for a in (ax, zax):
            if a is ax or e <= last:
                a.axvline(e + 0.5, color="grey", lw=0.8, ls="--",
                          label="episode boundary" if (k == 0 and a is ax) else None)
    if math.isnan(ident):
        note = "not identified: the last belief's argmax is not the correct source"
    elif ident <= shown:
        note = f"identified at step {ident:g} (argmax on the correct source from then on)"
    else:
        note = f"identified at step {ident:g}, after the shown episodes"
    if correct is not None and not math.isnan(ident) and ident <= shown:
        ax.axvline(ident, color="tab:red", lw=1.5, gid="identification", label=note)
        if ident <= last:
            zax.axvline(ident, color="tab:red", lw=1.5, gid="identification")
    elif correct is not None:
        ax.plot([], [], " ", label=note)
    shown_episodes = int(episode[:shown].max()) + 1 if shown else 0
    ax.set_xlabel(f"step (0: the prior; episode 1{f' to {shown_episodes}' if shown_episodes > 1 else ''}"
                  f" of {int(episode.max()) + 1 if episode.numel() else 0})")
    ax.set_ylabel("belief")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center right")
    zax.set_yscale("log")
    zax.set_ylim(BELIEF_LOG_FLOOR / 3, 3)
    zax.set_xlabel(f"step (the first {last})")
    zax.set_ylabel(f"belief (log scale; below {BELIEF_LOG_FLOOR:g}: drawn at it)")
    zax.set_title("the first steps", fontsize=9)
    zax.grid(alpha=0.3, which="major")
    fig.suptitle(title, fontsize=10)
    return fig


def plot_belief(
    belief: torch.Tensor, episode: torch.Tensor, path: str | os.PathLike, *,
    source_names: Sequence[str] | None = None, correct: int | None = None, title: str = "",
    prior: Sequence[float] | None = None, episodes: int | None = None,
    zoom: int = BELIEF_ZOOM_STEPS,
) -> Path | None:
    """The belief over the source tasks on one run: from the prior (step 0) over its first
    ``episodes`` episodes (linear scale), its first ``zoom`` steps on a log scale, the episode
    boundaries and the identification step marked.

    Args:
        belief: ``[S, n]`` the belief after each step of the whole run (rows whose ``episode``
            is ``-1``, past the run's end, are cut).
        episode: ``[S]`` the episode of each step (``-1`` past the end).
        path: the PNG to write.

    Keyword Args:
        source_names: legend labels of the n sources.
        correct: the correct source, drawn thicker; the step from which the belief's argmax
            stays on it (over the whole run) is marked.
        title: the figure title.
        prior: the belief at step 0 (default uniform, as the method's).
        episodes: how many episodes to show (default all).
        zoom: how many first steps the log-scale panel shows.
    """
    if not HAS_MATPLOTLIB:
        return None
    return _save(belief_figure(belief, episode, source_names=source_names, correct=correct,
                               title=title, prior=prior, episodes=episodes, zoom=zoom), path)


def plot_continual(results: dict, path: str | os.PathLike) -> Path | None:
    """The continual recipe's ``returns.png`` from its ``results`` (``results.json``): per
    target, the continual agent's return per reuse episode (``runs[*].returns``) and BPR's with
    the fixed library (``per_target[*].bpr_returns``; files without it: BPR's mean there, a
    flat line), their means over the trials with the 95% bootstrap interval over the trials
    when there are several, scratch's mean return (trained on the target), and the learning
    phases (``per_target[*].detected_after``)."""
    if not HAS_MATPLOTLIB:
        return None
    plt = _pyplot()
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    targets, K, T = results["targets"], results["episodes"], results["trials"]
    methods = results["methods"]
    seed = results.get("config", {}).get("seed", 0)
    ours = [[None] * T for _ in targets]
    for run in results["runs"]:
        ours[run["target_index"]][run["trial"]] = run["returns"]
    n = len(targets)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.6 * rows + 0.6), squeeze=False)
    x = list(range(1, K + 1))

    def draw(ax, returns, label, marker):
        returns = torch.tensor(returns, dtype=torch.float64)[None]  # [1, T, K]
        (line,) = ax.plot(x, returns[0].mean(0).tolist(), marker=marker, ms=3, label=label)
        if T > 1:
            s = summarise_returns(returns, seed=seed)
            ax.fill_between(x, s["per_episode_ci_low"], s["per_episode_ci_high"],
                            color=line.get_color(), alpha=0.2, lw=0)

    for i, target in enumerate(targets):
        ax = axes[i // cols][i % cols]
        row = results["per_target"][i]
        draw(ax, ours[i], "Our method (continual)", "o")
        if row.get("bpr_returns") is not None:
            draw(ax, row["bpr_returns"], "BPR (fixed library)", "s")
        else:
            ax.axhline(methods["bpr"]["per_target_mean"][i], color="tab:orange", lw=1.2,
                       label="BPR (fixed library), mean over its episodes")
        if "scratch" in methods:
            ax.axhline(methods["scratch"]["per_target_mean"][i], color="grey", ls="--", lw=1,
                       label="scratch (trained on the target), mean")
        marked = False
        for d in row["detected_after"]:
            if d is not None:
                ax.axvline(d + 0.5, color="tab:red", alpha=0.35, lw=1.5,
                           label=None if marked else "learning phase starts")
                marked = True
        ax.set_title(f"target {target}", fontsize=9)
        ax.set_xlabel("reuse episode")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(RETURN_LABEL)
        ax.grid(alpha=0.3)
        if i == 0:
            handles, _ = ax.get_legend_handles_labels()
            if T > 1:
                handles.append(Patch(color="grey", alpha=0.3,
                                     label=f"band: 95% bootstrap interval over the {T} trials"))
            ax.legend(handles=handles, fontsize=7)
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    compared = "the continual agent against BPR with the fixed library" + (
        " and scratch" if "scratch" in methods else "")
    fig.suptitle(f"{display_name(results['domain'])}: {compared}\n"
                 f"mean over {T} trial{'s' if T > 1 else ''} per target"
                 + ("" if T > 1 else " (one trial: no band)"), fontsize=10)
    return _save(fig, path)


def reuse_figures(results: dict, out_dir: str | os.PathLike, *,
                  belief_episodes: int = BELIEF_EPISODES) -> dict[str, Path | None]:
    """The reuse recipe's figures from its ``results`` in ``out_dir``, by name: ``returns.png``
    (every method of ``methods``, the paper's order) and, when the method ran,
    ``belief.png`` (its ``belief_example`` over the first ``belief_episodes`` episodes)."""
    out_dir = Path(out_dir)
    methods = results["methods"]
    order = [m for m in TABLE_ORDER if m in methods] + [m for m in methods if m not in TABLE_ORDER]
    domain = display_name(results["domain"])
    n, T = len(results["targets"]), results["trials"]
    figures = {}
    example = results.get("belief_example")
    if example is not None:
        prior = recorded_belief(results.get("config", {}))["prior"]
        figures["belief"] = plot_belief(
            torch.tensor(example["belief"], dtype=torch.float64),
            torch.tensor(example["episode"]), out_dir / "belief.png",
            source_names=example["source_names"], correct=example["correct_source"],
            prior=prior, episodes=belief_episodes,
            title=f"{domain}: {METHOD_NAMES['ours']}'s belief over the source tasks on target "
                  f"{example['target']}, trial {example['trial']} (the prior at step 0"
                  f"{'' if prior is not None else ', uniform'})")
    figures["returns"] = plot_returns(
        {m: methods[m] for m in order}, out_dir / "returns.png",
        title=f"{domain}: the methods compared, mean return per episode\n"
              f"over {n} target{'s' if n > 1 else ''} x {T} trial{'s' if T > 1 else ''}",
        caption="line: the mean return of episode k over every (target, trial) run; "
                "each run starts with fresh state")
    return figures


def sample_size_figures(results: dict, out_dir: str | os.PathLike) -> dict[str, Path | None]:
    """The sample-size recipe's ``returns.png`` from its ``results``: the method's mean return
    per episode for each sample size N (``ours_n<N>``) and the oracle, by name."""
    methods = results["methods"]
    sizes = results.get("sample_sizes") or results.get("config", {}).get("sizes", [])
    n, T = len(results["targets"]), results["trials"]
    order = [f"ours_n{s}" for s in sizes if f"ours_n{s}" in methods]
    order += [m for m in methods if m not in order]
    return {"returns": plot_returns(
        {m: methods[m] for m in order}, Path(out_dir) / "returns.png",
        names={f"ours_n{s}": f"Our method, N = {s}" for s in sizes},
        title=f"{display_name(results['domain'])}: our method by sample size N "
              f"(transitions per source task)\nover {n} target{'s' if n > 1 else ''} x "
              f"{T} trial{'s' if T > 1 else ''}",
        caption="N: the transitions per source task the observation model is fitted on; "
                "line: the mean return of episode k over every (target, trial) run")}


def continual_figures(results: dict, out_dir: str | os.PathLike) -> dict[str, Path | None]:
    """The continual recipe's figures from its ``results``, by name: ``returns.png``
    (:func:`plot_continual`); none for ``--detect-only`` runs."""
    if results.get("mode") == "detect_only":
        return {}
    return {"returns": plot_continual(results, Path(out_dir) / "returns.png")}


_DRAWERS = {"reuse": reuse_figures, "sample_size": sample_size_figures,
            "continual": continual_figures}


def draw_figures(results: dict, out_dir: str | os.PathLike) -> dict[str, Path | None]:
    """The figures of a ``results.json`` dict in ``out_dir``, by name, as its recipe
    (``results["recipe"]``) draws them; ``{}`` for a recipe that draws none."""
    drawer = _DRAWERS.get(results.get("recipe"))
    return {} if drawer is None else drawer(results, out_dir)


def redraw(run_dir: str | os.PathLike) -> dict[str, Path | None]:
    """Redraw a run folder's figures from its ``results.json``, in place, without rerunning.

    The belief plot comes from ``belief_example``; a file without it takes trial 0 of the
    first target from ``beliefs.pt`` (read with
    :func:`~torchrl_bpr.experiments.results.read_results_file`, which checks its sha256).
    """
    run_dir = Path(run_dir)
    results = json.loads((run_dir / "results.json").read_text())
    if (results.get("recipe") == "reuse" and "belief_example" not in results
            and "beliefs.pt" in (results.get("files") or {})):
        payload = read_results_file(run_dir, "beliefs.pt")
        keep = payload["episode"][0] >= 0
        results["belief_example"] = {
            "target": payload["targets"][0], "trial": 0,
            "source_names": (results.get("config", {}).get("library_tasks")
                             or [f"source {j}" for j in range(payload["belief"].shape[-1])]),
            "correct_source": int(payload["correct_source"][0]),
            "belief": payload["belief"][0][keep].tolist(),
            "episode": payload["episode"][0][keep].tolist(),
        }
    return draw_figures(results, run_dir)


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, Path | None]]:
    """``python recipes/replot.py DIR [DIR ...]``: redraw each run folder's figures."""
    parser = argparse.ArgumentParser(
        prog="replot.py", description="Redraw run folders' figures from their results.json "
        "(and beliefs.pt), without rerunning anything. Writes the file names the recipes write.")
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                        help="a run folder holding results.json")
    args = parser.parse_args(argv)
    if not HAS_MATPLOTLIB:
        parser.error("matplotlib is not installed: pip install matplotlib")
    for d in args.dirs:
        if not (d / "results.json").is_file():
            parser.error(f"{d} holds no results.json")
    out = {}
    for d in args.dirs:
        out[str(d)] = figures = redraw(d)
        written = ", ".join(str(p.name) for p in figures.values() if p is not None)
        print(f"{d}: {written or 'no figures (this recipe draws none)'}")
    return out


def _save(fig, path: str | os.PathLike, *, bottom: float | None = None) -> Path:
    """Write ``fig`` to ``path`` atomically (its folder made if needed) and close it: a run
    killed while it draws leaves the previous figure, never a truncated one."""
    fig.tight_layout()
    if bottom is not None:
        fig.subplots_adjust(bottom=bottom)
    path = Path(path)
    image = io.BytesIO()
    try:
        fig.savefig(image, dpi=120, format=path.suffix.lstrip(".") or "png")
    finally:
        _pyplot().close(fig)
    atomic_write_bytes(path, image.getvalue())
    return path


def wrote_line(path: Path, seconds: float, *, plots: bool = True) -> str:
    """The recipes' last line: the results file, whether plots were left out for want of
    matplotlib (when ``plots`` were asked for) and the wall time."""
    missing = plots and not HAS_MATPLOTLIB
    return (f"\nwrote {path}" + (" (no plots: matplotlib is not installed)" if missing else "")
            + f" in {seconds:.1f}s")
