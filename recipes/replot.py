"""Redraw run folders' figures from their committed ``results.json`` (and ``beliefs.pt``),
without rerunning anything.

    python recipes/replot.py docs/results/reuse-nav2d docs/results/size-nav2d

Each folder gets the figures its recipe writes, under the same names: ``returns.png`` and
``belief.png`` (reuse), ``returns.png`` (sample size, continual; none for a continual
``--detect-only`` run). The recipes draw with the same functions
(:func:`torchrl_bpr.experiments.plots.draw_figures`).
"""

from torchrl_bpr.experiments.plots import main

if __name__ == "__main__":
    main()
