"""Policy reuse on the target tasks of a domain: the method against BPR, PR-DRL, OPS-DRL and the
oracle (the paper's Section V-A / V-B, Table 1 and Fig. 3).

    python recipes/reuse.py --domain nav2d --out runs/reuse-nav2d

For each target task (default: the paper's near targets of the domain), every method plays
``--episodes`` episodes (K, paper 10) with fresh state, over ``--trials`` trials (paper 10) with
different env seeds; all (target, trial) runs of a method go through torchrl's ``Collector`` in
one batched env. Before that, the harness evaluates every source policy on every target (the
oracle's hindsight choice, also the *correct source* of the target) and, for BPR, every source
policy on every source task (its episodic-return observation model).

Writes ``OUT/results.json`` (``docs/results_format.md``), ``OUT/returns.png`` (mean return
per episode, 95% bootstrap band), ``OUT/belief.png`` (the method's belief over time on one
target), ``OUT/beliefs.pt`` (every run's belief trajectory; written before ``results.json``,
which records its sha256: read it with ``torchrl_bpr.harness.results.read_results_file``)
and prints a table like Table 1.
The library defaults to ``zoo/<domain>``, written by ``recipes/train_sources.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from torchrl_bpr.belief import DEFAULT_EVIDENCE_CAP
from torchrl_bpr.harness import METHODS, cli, reuse_experiment, run_info, summarise
from torchrl_bpr.harness.plots import HAS_MATPLOTLIB, plot_belief, plot_returns
from torchrl_bpr.harness.results import (
    format_method_table,
    format_row_table,
    load_library,
    load_targets,
    target_params,
    target_vectors,
    write_results,
)
from torchrl_bpr.presets import domain_help

# -- hyperparameters: the paper's protocol (Sections V-A, V-B and the appendix) ------------------
EPISODES = 10  # K, episodes per target task
TRIALS = 10  # trials per target task, each with its own env seed
SEED = 0
GAMMA = 0.99  # discount of the returns the episodic baselines learn from (the sources' TD3/DQN)
BPR_MODEL_EPISODES = 100  # episodes per (source task, source policy) for BPR's mu_U (paper: 100)
BPR_SELECTION = "expected_return"  # BPR's policy choice: argmax_pi sum_tau beta(tau) mu_U[tau, pi]
EPS_U = None  # BPR's eps_U: None -> the family's eps_u (auto where it has none); or a number
ORACLE_EPISODES = 5  # episodes per (target, source policy) for the oracle's hindsight choice
CORRECT_SOURCE = "oracle"  # the correct source of a target: the oracle's choice (or "nearest")
THREADS = 1  # torch threads: the batched env is the bottleneck, and the machine is shared
BELIEF_PLOT_TARGET = 2  # which target's belief (trial 0) to plot (nav2d: (-8.5, 9), off its source)
EVIDENCE_CAP = DEFAULT_EVIDENCE_CAP  # ours: the most nats one step moves the belief ("none": paper)
BELIEF_FLOOR = 0.0  # ours: prior mass mixed into the belief after each step (0: the paper)
BELIEF_PLOT_EPISODES = 2  # episodes shown in the belief plot (identification happens early)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True, type=cli.domain, help=domain_help())
    p.add_argument("--out", required=True, type=cli.output_dir, help="output directory")
    p.add_argument("--library", type=Path, default=None, help="library directory (default zoo/DOMAIN)")
    p.add_argument("--targets", type=Path, default=None,
                   help="JSON list of target tasks (dicts or flat vectors); default: the paper's")
    p.add_argument("--episodes", type=cli.positive_int, default=EPISODES)
    p.add_argument("--trials", type=cli.positive_int, default=TRIALS)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--seed", type=cli.non_negative_int, default=SEED)
    p.add_argument("--gamma", type=cli.discount, default=GAMMA)
    p.add_argument("--bpr-model-episodes", type=cli.positive_int, default=BPR_MODEL_EPISODES)
    p.add_argument("--bpr-selection", default=BPR_SELECTION,
                   choices=["expected_return", "probability_of_improvement", "argmax"])
    p.add_argument("--eps-u", type=cli.positive_float_or_auto, default=EPS_U,
                   help="BPR's eps_U: a number or 'auto'")
    p.add_argument("--oracle-episodes", type=cli.positive_int, default=ORACLE_EPISODES)
    p.add_argument("--correct-source", default=CORRECT_SOURCE, choices=["oracle", "nearest"])
    p.add_argument("--belief-target", type=cli.non_negative_int, default=None,
                   help=f"index of the target whose belief is plotted (default "
                        f"{BELIEF_PLOT_TARGET}, or the last target of a shorter list)")
    p.add_argument("--evidence-cap", type=cli.positive_float_or_none, default=EVIDENCE_CAP,
                   help="ours: BeliefTransform's evidence_cap in nats, or 'none' (the paper's rule)")
    p.add_argument("--belief-floor", type=cli.fraction, default=BELIEF_FLOOR,
                   help="ours: BeliefTransform's floor, in [0, 1) (0 is the paper's rule)")
    p.add_argument("--threads", type=cli.positive_int, default=THREADS)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    cli.check_library(p, args.domain, args.library)
    targets = cli.check_targets(p, args.domain, args.targets)
    if args.belief_target is None:
        args.belief_target = min(BELIEF_PLOT_TARGET, len(targets) - 1)
    cli.check_indices(p, "--belief-target", args.belief_target, len(targets), "targets")
    return args


def detail_table(methods: dict) -> str:
    rows = []
    for name, s in methods.items():
        ident = s.get("identification_steps_median")
        rate = s.get("correct_source_rate")
        rows.append([
            name, f"{s['mean_return']:.2f}", f"{s['stderr']:.2f}",
            f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]", f"{s['std']:.2f}",
            f"{s['correct_policy_step_rate']:.2f}", "-" if ident is None else f"{ident:g}",
            "-" if rate is None else f"{rate:.2f}", f"{s['seconds']:.1f}",
        ])
    return format_row_table(["method", "mean", "stderr", "95% CI", "std", "correct-policy steps",
                             "ident. steps (median)", "correct source", "seconds"], rows)


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print

    # 1. the source library and the target tasks
    library = load_library(args.domain, args.library)
    targets = load_targets(args.domain, args.targets)
    say(f"library {args.library or Path('zoo') / args.domain}: {library.names}; "
        f"{len(targets)} target tasks")

    # 2. every method on every target, K episodes x T trials (the harness)
    run = reuse_experiment(
        args.domain, library, targets, episodes=args.episodes, trials=args.trials,
        methods=args.methods, seed=args.seed, gamma=args.gamma,
        bpr_model_episodes=args.bpr_model_episodes, eps_u=args.eps_u,
        bpr_selection=args.bpr_selection, oracle_episodes=args.oracle_episodes,
        correct_source=args.correct_source, belief_kwargs={"evidence_cap": args.evidence_cap, "floor": args.belief_floor},
        progress=say,
    )
    methods = summarise(run)

    # 3. results.json, the belief trajectories, the plots
    args.out.mkdir(parents=True, exist_ok=True)
    results = {
        "domain": args.domain,
        "recipe": "reuse",
        "episodes": args.episodes,
        "trials": args.trials,
        "targets": target_vectors(args.domain, targets),
        "target_params": target_params(args.domain, targets),
        "methods": methods,
        "config": {**run.config, "library": str(args.library or Path("zoo") / args.domain),
                   "library_tasks": library.names, "threads": args.threads,
                   "command": " ".join(["python", "recipes/reuse.py", *(argv or sys.argv[1:])])},
        **run_info(run),
    }
    figures, files = {}, {}
    if "ours" in run.logs:
        log = run.logs["ours"]
        r = args.belief_target * run.trials
        keep = log.episode[r] >= 0
        results["belief_example"] = {
            "target": results["targets"][r // run.trials], "trial": 0,
            "source_names": library.names, "correct_source": int(run.run_correct[r]),
            "belief": log.belief[r][keep].tolist(), "episode": log.episode[r][keep].tolist(),
        }
        files["beliefs.pt"] = {
            "belief": log.belief.float(), "episode": log.episode,
            "policy_index": log.policy_index, "correct_source": run.run_correct,
            "targets": results["targets"], "trials": run.trials,
        }
        if not args.no_plots:
            shown = torch.where(log.episode[r] < BELIEF_PLOT_EPISODES, log.episode[r], -1)
            figures["belief"] = plot_belief(
                log.belief[r], shown, args.out / "belief.png",
                source_names=library.names, correct=int(run.run_correct[r]),
                title=f"{args.domain}: belief on target {results['targets'][r // run.trials]}")
    if not args.no_plots:
        figures["returns"] = plot_returns(
            methods, args.out / "returns.png",
            title=f"{args.domain}: {len(targets)} targets x {args.trials} trials")
    results["figures"] = {k: str(v.name) for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out, files=files, required_methods=args.methods)

    # 4. the paper's table
    say("")
    say(format_method_table({args.domain: methods}))
    say("")
    say(detail_table(methods))
    say(f"\nwrote {path}" + ("" if HAS_MATPLOTLIB or args.no_plots else " (no plots: matplotlib "
                             "is not installed)") + f" in {results['wall_seconds']:.1f}s")
    return results


if __name__ == "__main__":
    main()
