"""The figures: drawn from results.json, the identification marker, the redraw command."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch

from torchrl_bpr.experiments import plots
from torchrl_bpr.rollout import identification_steps

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
PNG = b"\x89PNG\r\n\x1a\n"

pytestmark = pytest.mark.skipif(not plots.HAS_MATPLOTLIB, reason="matplotlib is not installed")


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}",
                                                  ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG and path.stat().st_size > 1000


def synthetic_belief():
    """Three sources, correct 2; the argmax is wrong at steps 1-3 and 5, right from step 6 on
    (episode 1: steps 1-4, episode 2: steps 5-8, episode 3: steps 9-10)."""
    rows = [[0.5, 0.3, 0.2], [0.2, 0.5, 0.3], [0.4, 0.2, 0.4 - 1e-3], [0.2, 0.2, 0.6],
            [0.6, 0.1, 0.3], [0.2, 0.1, 0.7], [0.1, 0.1, 0.8], [0.05, 0.05, 0.9],
            [1e-9, 1e-6, 1.0 - 1e-6 - 1e-9], [1e-20, 1e-15, 1.0]]
    belief = torch.tensor(rows, dtype=torch.float64)
    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    return belief, episode


def marker_positions(fig) -> list[float]:
    return [float(line.get_xdata()[0]) for ax in fig.axes for line in ax.get_lines()
            if line.get_gid() == "identification"]


def test_identification_marker_is_where_the_argmax_settles():
    belief, episode = synthetic_belief()
    expected = float(identification_steps(belief[None], torch.ones(1, 10, dtype=torch.bool),
                                          torch.tensor([2]))[0])
    assert expected == 6.0
    fig = plots.belief_figure(belief, episode, correct=2, source_names=["a", "b", "c"],
                              title="synthetic")
    try:
        assert marker_positions(fig) == [6.0, 6.0]  # both panels
        ax, zax = fig.axes
        # Step 0 is the prior (uniform), then the belief after each step.
        first = ax.get_lines()[0]
        assert list(first.get_xdata())[:2] == [0, 1]
        assert float(first.get_ydata()[0]) == pytest.approx(1 / 3)
        assert float(first.get_ydata()[1]) == pytest.approx(0.5)
        assert zax.get_yscale() == "log"
        # The episode boundaries: between steps 4 and 5, 8 and 9.
        bounds = sorted(float(line.get_xdata()[0]) for line in ax.get_lines()
                        if line.get_linestyle() == "--")
        assert bounds == [4.5, 8.5]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "c (correct source)" in labels
        assert any(t.startswith("identified at step 6") for t in labels)
    finally:
        plots._pyplot().close(fig)


def test_identification_marker_past_the_shown_episodes_or_never():
    belief, episode = synthetic_belief()
    fig = plots.belief_figure(belief, episode, correct=2, episodes=1, prior=[0.2, 0.2, 0.6])
    try:
        assert marker_positions(fig) == []  # step 6 is in episode 2, not shown
        labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert any("after the shown episodes" in t for t in labels)
        assert float(fig.axes[0].get_lines()[2].get_ydata()[0]) == pytest.approx(0.6)  # prior
        assert len(fig.axes[0].get_lines()[0].get_xdata()) == 5  # the prior and 4 steps
    finally:
        plots._pyplot().close(fig)
    fig = plots.belief_figure(belief, episode, correct=1)  # the last argmax is 2: never
    try:
        assert marker_positions(fig) == []
        labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert any(t.startswith("not identified") for t in labels)
    finally:
        plots._pyplot().close(fig)


def copy_runs(tmp_path: Path, *names: str) -> list[Path]:
    out = []
    for name in names:
        dest = tmp_path / name
        dest.mkdir(parents=True)
        shutil.copy(RESULTS / name / "results.json", dest / "results.json")
        out.append(dest)
    return out


def test_replot_redraws_committed_run_folders(tmp_path, capsys):
    dirs = copy_runs(tmp_path, "reuse-nav2d", "size-nav2d", "continual-nav2d",
                     "novelty-nav2d/near")
    before = {d: (d / "results.json").read_bytes() for d in dirs}
    written = load_recipe("replot").main([str(d) for d in dirs])
    reuse, size, cont, detect = dirs
    assert sorted(written[str(reuse)]) == ["belief", "returns"]
    for name in ("returns.png", "belief.png"):
        assert is_png(reuse / name)
    assert is_png(size / "returns.png") and is_png(cont / "returns.png")
    assert written[str(detect)] == {} and list(detect.iterdir()) == [detect / "results.json"]
    # The figure names the recipes record.
    for d in (reuse, size, cont):
        recorded = json.loads(before[d])["figures"]
        assert sorted(recorded.values()) == sorted(p.name for p in written[str(d)].values())
    assert all((d / "results.json").read_bytes() == before[d] for d in dirs)  # untouched
    assert "belief.png, returns.png" in capsys.readouterr().out


def test_replot_reads_beliefs_pt_when_the_example_is_missing(tmp_path):
    from torchrl_bpr.experiments.results import write_results

    (reuse,) = copy_runs(tmp_path, "reuse-nav2d")
    results = json.loads((reuse / "results.json").read_text())
    example = results.pop("belief_example")
    belief = torch.tensor(example["belief"], dtype=torch.float32)[None]
    episode = torch.tensor(example["episode"])[None]
    payload = {"belief": belief, "episode": episode, "policy_index": torch.zeros_like(episode),
               "correct_source": torch.tensor([example["correct_source"]]),
               "targets": [example["target"]], "trials": 1}
    write_results(results, reuse, files={"beliefs.pt": payload})
    figures = plots.redraw(reuse)
    assert is_png(figures["belief"])
    # A beliefs.pt of another run is refused (read_results_file checks its sha256).
    torch.save({**payload, "trials": 2}, reuse / "beliefs.pt")
    with pytest.raises(ValueError, match="sha256"):
        plots.redraw(reuse)


def test_replot_command_refuses_a_folder_without_results(tmp_path):
    with pytest.raises(SystemExit):
        load_recipe("replot").main([str(tmp_path)])


def test_return_plot_says_what_the_band_is(tmp_path):
    results = json.loads((RESULTS / "size-nav2d" / "results.json").read_text())
    assert plots.band_text(results["methods"]).startswith("band: 95% bootstrap interval")
    path = plots.sample_size_figures(results, tmp_path)["returns"]
    assert is_png(path)
    assert plots.RETURN_LABEL == "return (higher is better)"
