"""How many transition samples the observation model needs (the paper's Table 2 and Fig. 2 for
the GP, Table 4 for the NN).

    python recipes/sample_size.py --domain nav2d --sizes 100 200 500 1000 2000 --out runs/size-nav2d

For each sample size N, the library's observation model is refitted on the first N stored
transitions of every source task (same likelihood kind and settings as the library's) and the
method runs the reuse protocol of ``recipes/reuse.py`` on the target tasks: ``--episodes``
episodes per target, ``--trials`` trials. The oracle runs once, as the reference and to define
each target's correct source.

Writes ``OUT/results.json`` (``docs/results_format.md``; methods ``ours_n<N>`` and
``oracle``, plus ``sample_sizes``), ``OUT/returns.png`` (mean return per episode per N, 95%
band) and prints a table like Table 2. The library (default ``zoo/<domain>``) must store at
least max(N) transitions per task (``recipes/train_sources.py --samples``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from torchrl_bpr.harness import cli, refit_likelihood, reuse_experiment, run_info, summarise
from torchrl_bpr.harness.plots import HAS_MATPLOTLIB, plot_returns
from torchrl_bpr.harness.results import (
    display_name,
    format_row_table,
    load_library,
    load_targets,
    target_params,
    target_vectors,
    write_results,
)
from torchrl_bpr.presets import domain_help

# -- hyperparameters: the paper's protocol -------------------------------------------------------
SIZES = (100, 200, 500, 1000, 2000)  # GP sample sizes of Table 2 (NN, Table 4: 1k to 100k)
EPISODES = 10  # K, episodes per target task
TRIALS = 10  # trials per target task
SEED = 0
GAMMA = 0.99
ORACLE_EPISODES = 5  # episodes per (target, source policy) for the oracle's choice
CORRECT_SOURCE = "oracle"  # the correct source of a target: the oracle's choice (or "nearest")
THREADS = 1


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True, type=cli.domain, help=domain_help())
    p.add_argument("--sizes", type=cli.positive_int, nargs="+", default=list(SIZES))
    p.add_argument("--out", required=True, type=cli.output_dir, help="output directory")
    p.add_argument("--library", type=Path, default=None, help="library directory (default zoo/DOMAIN)")
    p.add_argument("--targets", type=Path, default=None,
                   help="JSON list of target tasks (dicts or flat vectors); default: the paper's")
    p.add_argument("--episodes", type=cli.positive_int, default=EPISODES)
    p.add_argument("--trials", type=cli.positive_int, default=TRIALS)
    p.add_argument("--seed", type=cli.non_negative_int, default=SEED)
    p.add_argument("--gamma", type=cli.discount, default=GAMMA)
    p.add_argument("--oracle-episodes", type=cli.positive_int, default=ORACLE_EPISODES)
    p.add_argument("--correct-source", default=CORRECT_SOURCE, choices=["oracle", "nearest"])
    p.add_argument("--threads", type=cli.positive_int, default=THREADS)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    manifest = cli.check_library(p, args.domain, args.library)
    # Fail now, not after the smaller sizes have run.
    cli.check_stored_transitions(p, manifest, "--sizes", max(args.sizes), f"N = {max(args.sizes)}",
                                 "retrain the library with more --samples or pass smaller --sizes")
    cli.check_targets(p, args.domain, args.targets)
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print
    sizes = sorted(set(args.sizes))

    # 1. the library (with its stored transitions) and the target tasks
    library = load_library(args.domain, args.library)
    targets = load_targets(args.domain, args.targets)
    say(f"library {args.library or Path('zoo') / args.domain}: {library.names}; "
        f"{len(targets)} target tasks; sizes {sizes}")

    # 2. per sample size: refit the observation model, run the method (the oracle once)
    methods, info, oracle_returns = {}, None, None
    for i, n in enumerate(sizes):
        t0 = time.perf_counter()
        likelihood = refit_likelihood(library, n)
        fit_seconds = time.perf_counter() - t0
        run = reuse_experiment(
            args.domain, library, targets, episodes=args.episodes, trials=args.trials,
            methods=("ours", "oracle") if i == 0 else ("ours",), seed=args.seed,
            gamma=args.gamma, oracle_episodes=args.oracle_episodes,
            correct_source=args.correct_source, likelihood=likelihood,
            oracle_returns=oracle_returns, progress=say,
        )
        oracle_returns = run.oracle_returns
        summary = summarise(run)
        summary["ours"]["fit_seconds"] = fit_seconds
        summary["ours"]["num_samples"] = n
        methods[f"ours_n{n}"] = summary["ours"]
        if "oracle" in summary:
            methods["oracle"] = summary["oracle"]
            info = run_info(run)
        say(f"N = {n}: fit {fit_seconds:.1f}s, mean return {summary['ours']['mean_return']:.2f}")

    # 3. results.json and the plot
    results = {
        "domain": args.domain,
        "recipe": "sample_size",
        "episodes": args.episodes,
        "trials": args.trials,
        "targets": target_vectors(args.domain, targets),
        "target_params": target_params(args.domain, targets),
        "sample_sizes": sizes,
        "methods": methods,
        "config": {**run.config, "methods": list(methods), "sizes": sizes,
                   "library": str(args.library or Path("zoo") / args.domain),
                   "library_tasks": library.names, "likelihood": library.likelihood_kind,
                   "likelihood_config": library.likelihood_config.to_dict(),
                   "threads": args.threads,
                   "command": " ".join(["python", "recipes/sample_size.py",
                                        *(argv or sys.argv[1:])])},
        **(info or {}),
    }
    figures = {}
    if not args.no_plots:
        figures["returns"] = plot_returns(
            methods, args.out / "returns.png", title=f"{args.domain}: sample size",
            names={f"ours_n{n}": f"N = {n}" for n in sizes})
    results["figures"] = {k: str(v.name) for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out, required_methods=[f"ours_n{n}" for n in sizes])

    # 4. the paper's table
    cells = [f"{methods[f'ours_n{n}']['mean_return']:.2f} ± {methods[f'ours_n{n}']['stderr']:.2f}"
             for n in sizes]
    say("")
    say(format_row_table(["Sample size", *map(str, sizes)],
                         [[display_name(args.domain), *cells]]))
    say("")
    say(format_row_table(
        ["N", "mean", "stderr", "ident. steps (median)", "correct source", "fit s", "run s"],
        [[n, f"{m['mean_return']:.2f}", f"{m['stderr']:.2f}",
          "-" if m["identification_steps_median"] is None else f"{m['identification_steps_median']:g}",
          f"{m['correct_source_rate']:.2f}", f"{m['fit_seconds']:.1f}", f"{m['seconds']:.1f}"]
         for n, m in ((n, methods[f"ours_n{n}"]) for n in sizes)]))
    say(f"\nwrote {path}" + ("" if HAS_MATPLOTLIB or args.no_plots else " (no plots: matplotlib "
                             "is not installed)") + f" in {results['wall_seconds']:.1f}s")
    return results


if __name__ == "__main__":
    main()
