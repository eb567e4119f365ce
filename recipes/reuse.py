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
per episode, 95% bootstrap band), ``OUT/belief.png`` (the method's belief on trial 0 of one
target, from the prior, with the identification step), both drawn from ``results.json``
(``python recipes/replot.py OUT`` redraws them), ``OUT/beliefs.pt`` (every run's belief trajectory; written before ``results.json``,
which records its sha256: read it with ``torchrl_bpr.experiments.results.read_results_file``)
and prints a table like Table 1.
The library defaults to ``zoo/<domain>``, written by ``recipes/train_sources.py``; with
``--library DIR``, ``--domain`` defaults to the family its manifest records (a registered name:
a library of a ``MODULE:ATTR`` family needs its ``--domain``).

The oracle's evaluation (with its runs), BPR's performance model (with BPR's runs) and each
other method's runs are independent units, each seeded on its own: ``--workers N`` runs N at
once in processes of this machine, ``--ray`` as tasks of a local Ray and ``--ray HOST:6379`` on
a Ray cluster (``docs/scale_out.md``); ``results.json`` is the same but for the timings.
"""

import dataclasses
import time
from pathlib import Path
from typing import ClassVar

import torch

from torchrl_bpr import BeliefConfig
from torchrl_bpr.belief import DEFAULT_EVIDENCE_CAP
from torchrl_bpr.executor import describe
from torchrl_bpr.experiments import (
    METHODS,
    RUN_MODELS,
    ReuseProtocol,
    cli,
    reuse_experiment,
    run_observation_model,
    summarise,
)
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.experiments.plots import BELIEF_EPISODES, reuse_figures, wrote_line
from torchrl_bpr.experiments.results import (
    belief_record,
    format_reuse_tables,
    load_library,
    load_targets,
    reuse_results,
    write_results,
)
from torchrl_bpr.presets import domain_help, get_family


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """The flags, with the paper's protocol as defaults (Sections V-A, V-B and the appendix)."""

    domain: str | None = arg(None, domain_help() + "; needed without --library, or for a "
                             "library trained on a MODULE:ATTR family, whose recorded domain is "
                             "never imported", type=cli.domain,
                             default_text="the --library's, when it is a registered name")
    out: Path = arg(help="output directory", type=cli.results_dir)
    library: Path | None = arg(None, "library directory", type=Path, default_text="zoo/DOMAIN")
    targets: str | None = arg(None, "target tasks: a JSON file or inline JSON, a list of task "
                              "dicts or flat vectors", default_text="the family's near targets")
    episodes: int = arg(10, "K, episodes per target task", type=cli.positive_int)
    trials: int = arg(10, "trials per target task, each with its own env seed",
                      type=cli.trials)
    methods: list[str] = arg(list(METHODS), "the methods to run", nargs="+",
                             choices=list(METHODS))
    seed: int = arg(0, "seed of the envs and the methods' draws", type=cli.non_negative_int)
    gamma: float = arg(0.99, "discount of the returns the episodic baselines learn from (the "
                       "sources' TD3/DQN)", type=cli.discount)
    bpr_model_episodes: int = arg(100, "episodes per (source task, source policy) for BPR's "
                                  "mu_U (paper: 100)", type=cli.positive_int)
    bpr_selection: str = arg("expected_return", "BPR's policy choice (expected_return: argmax_pi "
                             "sum_tau beta(tau) mu_U[tau, pi])",
                             choices=["expected_return", "probability_of_improvement", "argmax"])
    eps_u: float | str | None = arg(None, "BPR's eps_U: a number or 'auto'",
                                    type=cli.positive_float_or_auto,
                                    default_text="the family's eps_u, or auto")
    oracle_episodes: int = arg(5, "episodes per (target, source policy) for the oracle's "
                               "hindsight choice", type=cli.positive_int)
    correct_source: str = arg("oracle", "the correct source of a target: the oracle's choice or "
                              "the nearest source task", choices=["oracle", "nearest"])
    belief_target: int | None = arg(None, "index of the target whose belief is plotted",
                                    type=cli.non_negative_int,
                                    default_text="2, or the last target of a shorter list")
    evidence_cap: float | None = arg(DEFAULT_EVIDENCE_CAP, "ours: BeliefTransform's "
                                     "evidence_cap in nats, or 'none' (the paper's rule)",
                                     type=cli.positive_float_or_none)
    belief_floor: float = arg(0.0, "ours: BeliefTransform's floor, in [0, 1) (0 is the paper's "
                              "rule)", type=cli.fraction)
    observation_model: str = arg("library", "ours: the library's observation model (as "
                                 "train_sources chose it), or the paper's setting refitted "
                                 "from the library's stored transitions",
                                 choices=list(RUN_MODELS))
    gp_mode: str = arg("exact", "a GP's evaluation: exact, or the fast mode certified to 0.01 "
                       "nat per step (for N in the thousands)", choices=["exact", "fast"])
    threads: int = arg(1, "torch threads (the batched env is the bottleneck, and the machine is "
                       "shared); of each unit with --workers or --ray", type=cli.threads)
    workers: int = cli.workers_flag("units (the oracle, each method)")
    ray: str | None = cli.ray_flag()
    no_plots: bool = arg(False, "write no figures")
    quiet: bool = arg(False, "print nothing")

    #: The belief plot: which target's (trial 0; nav2d's (-8.5, 9) is off its source) and how
    #: many episodes (identification happens early).
    BELIEF_PLOT_TARGET: ClassVar[int] = 2
    BELIEF_PLOT_EPISODES: ClassVar[int] = BELIEF_EPISODES

    def validate(self, parser) -> "Args":
        cli.check_executor(parser, self.workers, self.ray)
        domain, manifest = cli.check_library_domain(parser, self.domain, self.library)
        if self.observation_model == "paper":
            paper = get_family(domain).paper_model
            if paper is None:
                parser.error(f"--observation-model paper: {domain} has no paper_model")
            if paper.samples is not None:
                cli.check_stored_transitions(
                    parser, manifest, "--observation-model paper",
                    paper.samples, "the paper's model", "retrain the library with more --samples")
        targets = cli.check_targets(parser, domain, self.targets)
        belief_target = self.belief_target
        if belief_target is None:
            belief_target = min(self.BELIEF_PLOT_TARGET, len(targets) - 1)
        cli.check_indices(parser, "--belief-target", belief_target, len(targets), "targets")
        return dataclasses.replace(self, domain=domain,
                                   library=self.library or Path("zoo") / domain,
                                   belief_target=belief_target)


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print

    # 1. the source library and the target tasks
    library = load_library(args.domain, args.library)
    targets = load_targets(args.domain, args.targets)
    say(f"library {args.library}: {library.names}; {len(targets)} target tasks")
    likelihood, model_record = run_observation_model(args.domain, library,
                                                     args.observation_model,
                                                     gp_mode=args.gp_mode)
    say(f"observation model: {model_record['setting']} ({model_record['likelihood']}, "
        f"{model_record['samples']} samples per task, {model_record['config']})")

    # 2. every method on every target, K episodes x T trials (the harness; --workers, --ray:
    # the methods' units at once)
    executor = cli.make_executor(args.workers, args.threads, args.ray)
    protocol = ReuseProtocol(
        episodes=args.episodes, trials=args.trials, seed=args.seed, gamma=args.gamma,
        bpr_model_episodes=args.bpr_model_episodes, eps_u=args.eps_u,
        bpr_selection=args.bpr_selection, oracle_episodes=args.oracle_episodes,
        correct_source=args.correct_source)
    run = reuse_experiment(
        args.domain, library, targets, protocol=protocol,
        belief=BeliefConfig(evidence_cap=args.evidence_cap, floor=args.belief_floor),
        methods=args.methods, likelihood=likelihood, progress=say, executor=executor,
        library_dir=args.library)
    methods = summarise(run)

    # 3. results.json, the belief trajectories, the plots
    results = reuse_results(
        run, methods, library, library_path=args.library, threads=args.threads,
        command=cli.command_line("recipes/reuse.py", argv), observation_model=model_record)
    results["config"]["executor"] = describe(executor)
    files = {}
    if "ours" in run.logs:
        results["belief_example"], files["beliefs.pt"] = belief_record(run, library,
                                                                       args.belief_target)
    figures = {} if args.no_plots else reuse_figures(
        results, args.out, belief_episodes=Args.BELIEF_PLOT_EPISODES)
    results["figures"] = {k: v.name for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out, files=files, required_methods=args.methods)

    # 4. the paper's table
    say(format_reuse_tables(args.domain, methods))
    say(wrote_line(path, results["wall_seconds"], plots=not args.no_plots))
    return results


if __name__ == "__main__":
    main()
