"""Continual learning on target tasks far from every source: detect the unknown task from the
returns, learn a new policy and its transition model, grow the library, reuse the new entry (the
paper's Section III-C, Algorithm 1, Section V-C and Table 5).

    python recipes/continual.py --domain nav2d --out runs/continual-nav2d

Each trial is one independent run of the continual agent (``torchrl_bpr.continual``) over the
target tasks in order (default: the paper's far targets of the domain), starting from the source
library (default ``zoo/<domain>``) and growing it: on each target it plays ``--episodes`` (K)
reuse episodes; after each one the mean return of the last ``--window`` (k) is compared with
the novelty threshold, and below it a learning phase trains a new policy on the target (the
source policies' trainer and budget, the family's ``SourceTraining``), collects its
transitions under every library policy, fits its model, expands the library and saves it
(``OUT/libraries/trial-<r>``), then goes back to reuse with a fresh belief. A new policy
trains until it beats the library on the target (the best library policy's mean return over
``--beat-episodes`` episodes there, or the window mean if higher) or reaches its frame cap; one
that does not beat it is discarded (a failed training run; ``--admit-worse`` adds it anyway, as
the paper's Algorithm 1).

The comparison, as Table 5 (the *final* received return, episode K):
- ``ours``: the continual agent;
- ``bpr``: plain BPR with the fixed source library (``torchrl_bpr.baselines.BPRSelector``);
- ``scratch``: a policy trained on the target alone with the same trainer and budget (its own
  seed), evaluated for K episodes (``--no-scratch`` skips it: Table 5 has only BPR and ours,
  and scratch doubles the training of a trial);
- extras: ``ours_fixed`` (the method with the fixed library, no learning) and ``oracle_fixed``
  (the best fixed-library policy per target in hindsight): the negative transfer a fixed
  library cannot avoid.

Writes ``OUT/results.json`` (``docs/results_format.md``: the common keys plus
``per_target``, ``runs``, ``events``), ``OUT/returns.png`` (return per episode per target, the
learning phases marked; ``python recipes/replot.py OUT`` redraws it from ``results.json``), ``OUT/logs/trial-<r>/`` (torchrl CSV logs, or with ``--logger tensorboard`` / ``wandb``
that logger's, and ``events.jsonl``),
``OUT/libraries/trial-<r>/`` (each grown library), ``OUT/trials/`` (each finished trial, written
as it ends, and the settings they were made with) and trainer checkpoints under ``--work``
(default ``OUT/work``), from which an interrupted run resumes its training. Runs accumulate: a
rerun into the same ``OUT`` with the same settings loads the finished trials and runs only the
others (``--trials N`` larger than before adds trials); one with other settings is refused.

Cost: each trial trains one policy per unknown target plus one ``scratch`` policy per target,
each with the source policies' budget and "train until solved" rule (nav2d: 8k to 32k TD3
frames, about 75 s per 8k on one free core; cartpole: 40k to 100k DQN frames), so a nav2d trial
over the four far targets takes about 10-20 minutes; ``--trials 3`` is a third of the paper's 10.
``--smoke`` runs the whole pipeline with tiny budgets in seconds (the policies learn nothing).
``--device cuda`` trains the new policies on a GPU (the environments stay on the CPU); like
``--threads``, it is one of the settings the stored trials were made with.
"""

import dataclasses
import time
from pathlib import Path
from typing import ClassVar

import torch

from torchrl_bpr import envs
from torchrl_bpr.continual import DEFAULT_WINDOW, NOVELTY_TESTS, ContinualConfig
from torchrl_bpr.executor import describe
from torchrl_bpr.experiments import cli, continual_trials, reuse_experiment
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.experiments.plots import continual_figures, wrote_line
from torchrl_bpr.experiments.results import load_library, load_targets, write_results
from torchrl_bpr.presets import domain_help
from torchrl_bpr.sources import source_learner

# The --help text of a flag that overrides the family's SourceTraining.
FAMILY = "the family's SourceTraining value, or --smoke's tiny one"
#: --targets near / far: the family's lists (and what a novelty test should say on them).
TARGET_SETS = {"near": "none", "far": "all"}


def family_targets(domain: str, targets: str | None) -> tuple[list[dict], str]:
    """The target tasks of ``--targets`` and their name: ``near`` / ``far`` (the family's
    lists), a JSON file or inline JSON, or the far targets without it."""
    family = envs.get_domain(domain)
    if targets in TARGET_SETS:
        return [dict(t) for t in getattr(family, f"{targets}_targets")], targets
    return load_targets(domain, targets, family.far_targets), "far" if targets is None else "given"


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags: the paper's protocol (Section V-C) and the new policies' training (the source
    policies' settings, the family's ``SourceTraining``; "train until solved" as there)."""

    domain: str = arg(help=domain_help(), type=cli.domain)
    out: Path = arg(help="output directory", type=cli.results_dir)
    library: Path | None = arg(None, "source library", type=Path, default_text="zoo/DOMAIN")
    targets: str | None = arg(None, "target tasks, in order: a JSON file or inline JSON, a list "
                              "of task dicts or flat vectors, or 'near' / 'far' (the family's "
                              "lists)", default_text="far: the family's far targets")
    episodes: int = arg(10, "K, reuse episodes per target task (paper: 10)",
                        type=cli.positive_int)
    trials: int = arg(10, "independent runs of the agent over the target sequence (paper: 10)",
                      type=cli.trials)
    seed: int = arg(0, "base seed of the trials and the baselines", type=cli.non_negative_int)
    gamma: float = arg(0.99, "discount of the returns BPR learns from (as recipes/reuse.py)",
                       type=cli.discount)
    novelty: str | None = arg(
        None, "the novelty test: 'performance' (the reused source's own-task performance "
        "model, bounds from source data), 'threshold' (U_min - margin), 'likelihood' (the "
        "settled source's model on the target's transitions, bounds from source data) or "
        "'combined' (performance or likelihood)",
        choices=NOVELTY_TESTS,
        default_text="threshold with --margin or --threshold, else performance")
    window: int = arg(DEFAULT_WINDOW, "k, episodes whose mean return is compared with the "
                      "threshold", type=cli.positive_int)
    burn_in: int = arg(1, "--novelty performance, likelihood, combined: first episodes of a "
                       "reuse phase not tested",
                       type=cli.non_negative_int)
    novelty_quantile: float = arg(0.05, "--novelty performance, likelihood, combined: q, the "
                                  "share of the sources' own-task episodes below the bound", type=cli.finite_float)
    novelty_episodes: int = arg(20, "--novelty performance, likelihood, combined: episodes "
                                "per (source task, policy) of the performance model, per "
                                "source of the likelihood test", type=cli.positive_int)
    beat_episodes: int = arg(3, "episodes per library policy on the target that measure the "
                             "return a new policy must beat (0: the window mean alone)",
                             type=cli.non_negative_int)
    margin: float | None = arg(None, "--novelty threshold: threshold = U_min - margin (return "
                               "units)", type=cli.finite_float,
                               default_text="the family's novelty_margin")
    threshold: float | None = arg(None, "--novelty threshold: an absolute novelty threshold "
                                  "(overrides --margin)", type=cli.finite_float,
                                  default_text="U_min - margin")
    detect_only: bool = arg(False, "play only the reuse episodes (no learning, no baselines) "
                            "and report at which episode each novelty test would start a "
                            "learning phase")
    threshold_episodes: int | None = arg(
        None, "episodes per source policy on its own task, for U_min", type=cli.positive_int,
        default_text="5; 1 with --smoke")
    max_learning_phases: int = arg(1, "learning phases per target", type=cli.non_negative_int)
    warm_start: bool = arg(False, "start each new policy from the library policy that does best "
                           "on the target (its weights; DQN: the whole Q-network, TD3: the "
                           "actor) instead of from scratch")
    admit_worse: bool = arg(False, "expand the library with every new policy, as Algorithm 1, "
                            "even one that evaluates below the reuse episodes that started its "
                            "learning phase")
    hindsight_episodes: int = arg(
        1, "episodes per library policy, for the correct source of a target reused as is",
        type=cli.non_negative_int)
    bpr_model_episodes: int | None = arg(
        None, "episodes per (source task, policy) of BPR's performance model",
        type=cli.positive_int, default_text="100 (paper); 2 with --smoke")
    oracle_episodes: int | None = arg(
        None, "episodes per (target, policy) of the fixed library's hindsight evaluation",
        type=cli.positive_int, default_text="5; 1 with --smoke")
    frames: int | None = arg(None, "training frames of a new policy", type=cli.positive_int,
                             default_text=FAMILY)
    max_frames: int | None = arg(
        None, "train on (in steps of frames/2) until solved (the source policies' criterion, or "
        "for ant and humanoid the novelty threshold), up to this", type=cli.positive_int,
        default_text=FAMILY + "; --frames with --smoke")
    num_cells: list[int] | None = arg(None, "hidden layer sizes of a new policy's networks",
                                      type=cli.positive_int, nargs="+", default_text=FAMILY)
    samples: int | None = arg(None, "N, transitions of a new task", type=cli.samples,
                              default_text=FAMILY)
    model_samples: int | None = arg(None, "how many of them its model is fitted on",
                                    type=cli.samples, default_text=FAMILY)
    eval_episodes: int | None = arg(None, "episodes of the evaluation that decides 'solved'",
                                    type=cli.positive_int, default_text=FAMILY)
    work: Path | None = arg(None, "trainer checkpoints", type=cli.output_dir,
                            default_text="OUT/work")
    no_scratch: bool = arg(False, "skip the scratch policies (not in Table 5; half a trial's "
                           "training)")
    smoke: bool = arg(False, "tiny budgets (tests, a first look)")
    threads: int = arg(1, "torch threads per process (the machine is shared; the envs are "
                       "tiny)", type=cli.threads)
    device: str = cli.device_flag("each new policy's training (config.trainer.device in "
                                  "results.json)")
    workers: int = cli.workers_flag("trials (and the fixed library's units)")
    ray: str | None = cli.ray_flag()
    no_plots: bool = arg(False, "write no figures")
    quiet: bool = arg(False, "print nothing but warnings")
    logger: str = cli.logger_flag("the agent (OUT/logs/trial-<r>) and of each new policy's "
                                  "training (under --work)")

    #: --smoke's training budget (SourceTraining fields) and protocol.
    SMOKE: ClassVar[dict] = dict(frames=600, num_cells=[16], samples=60, model_samples=60,
                                 eval_episodes=1, init_random_frames=200, batch_size=32,
                                 trainer_eval_episodes=1)
    SMOKE_PROTOCOL: ClassVar[dict] = dict(bpr_model_episodes=2, oracle_episodes=1,
                                          threshold_episodes=1)
    PROTOCOL: ClassVar[dict] = dict(bpr_model_episodes=100, oracle_episodes=5,
                                    threshold_episodes=5)
    TRAINING: ClassVar[tuple[str, ...]] = ("frames", "max_frames", "num_cells", "samples",
                                           "model_samples", "eval_episodes")

    def validate(self, parser) -> "Args":
        cli.check_executor(parser, self.workers, self.ray)
        cli.check_device(parser, self.device, self.ray)
        cli.check_logger(parser, self.logger)
        if self.window > self.episodes and self.max_learning_phases > 0:
            parser.error(f"--window {self.window}: no decision before k episodes, and a target "
                         f"gets only --episodes {self.episodes}, so no learning phase could "
                         "start")
        novelty = self.novelty
        if novelty is None:
            given = self.margin is not None or self.threshold is not None
            novelty = "threshold" if given else "performance"
        if novelty != "threshold" and (self.margin is not None or self.threshold is not None):
            parser.error("--margin and --threshold are settings of --novelty threshold")
        burn = self.burn_in if novelty != "threshold" else 0
        if self.window + burn > self.episodes and self.max_learning_phases > 0:
            parser.error(f"--window {self.window} after --burn-in {burn}: a target gets only "
                         f"--episodes {self.episodes}, so no learning phase could start")
        if not 0.0 < self.novelty_quantile < 0.5:
            parser.error(f"--novelty-quantile must be in (0, 0.5), got {self.novelty_quantile}")
        if self.novelty_episodes < 2:
            parser.error("--novelty-episodes must be at least 2 (a spread)")
        cli.check_library(parser, self.domain, self.library)
        if self.targets not in TARGET_SETS:
            cli.check_targets(parser, self.domain, self.targets,
                              default=envs.get_domain(self.domain).far_targets)
        protocol = self.SMOKE_PROTOCOL if self.smoke else self.PROTOCOL
        return dataclasses.replace(self, library=self.library or Path("zoo") / self.domain,
                                   novelty=novelty,
                                   work=self.work or self.out / "work",
                                   **{k: getattr(self, k) or v for k, v in protocol.items()})


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print

    # 1. the source library, the targets, the learner of new policies (the sources' trainer)
    library = load_library(args.domain, args.library)
    targets, target_set = family_targets(args.domain, args.targets)
    training = continual_trials.training_settings(args.domain, smoke=Args.SMOKE if args.smoke else None,
                                           **{k: getattr(args, k) for k in Args.TRAINING})
    learner = dataclasses.replace(source_learner(args.domain, training, args.threads,
                                                 device=args.device),
                                  logger=cli.logger_type(args.logger),
                                  warm_start=args.warm_start)
    say(f"library {args.library}: {library.names}; {len(targets)} targets; new policies: "
        f"{training.algo} {learner.config.total_frames}-{learner.max_frames} frames")
    cli.warn_frame_extension(learner.config.total_frames, learner.max_frames,
                             learner.extend_frames, "each new policy")

    # 2. the novelty tests, from the sources alone: U_min - margin, and the performance test
    own, margin, threshold = continual_trials.novelty(
        args.domain, library, episodes=args.threshold_episodes, seed=args.seed,
        margin=args.margin, threshold=args.threshold)
    settings = ContinualConfig(
        novelty=args.novelty, window=args.window, episodes=args.episodes,
        samples=training.samples, model_samples=training.model_samples,
        exploration_sigma=training.exploration, max_learning_phases=args.max_learning_phases,
        admit_worse=args.admit_worse, gamma=args.gamma, seed=args.seed,
        threshold_episodes=args.threshold_episodes, hindsight_episodes=args.hindsight_episodes,
        burn_in=args.burn_in, novelty_quantile=args.novelty_quantile,
        novelty_episodes=args.novelty_episodes, beat_episodes=args.beat_episodes,
        **({"threshold": threshold, "margin": margin} if args.novelty == "threshold" else {}))
    detectors = continual_trials.novelty_detectors(args.domain, library, settings, threshold=threshold)
    detector = detectors[args.novelty]
    perf = detectors["performance"]
    say(f"own-task returns {[round(v, 2) for v in own.tolist()]}: threshold {threshold:.2f} "
        f"(margin {margin:g}); performance bounds {[round(v, 2) for v in perf.bounds.tolist()]} "
        f"(z {perf.z:.2f}, spread {perf.spread:.2f}, burn-in {perf.burn_in}); window k = "
        f"{args.window}; novelty test: {args.novelty}")
    if args.detect_only:
        return detect_only(args, settings, library, targets, target_set, detectors, say, start,
                           argv)
    # the stopping rule is in return units: the performance test's lowest source bound where
    # the test is not the threshold test
    threshold = (detector if args.novelty == "threshold" else perf).threshold
    continual_trials.stop_at_threshold(learner, threshold)
    # the trials of an earlier run into OUT with these settings (refused with others)
    store = continual_trials.trial_store(args.out, args.domain, args.library, targets, learner,
                                  settings, scratch=not args.no_scratch, detector=detector)

    # 3. the fixed library: BPR (Table 5), our method without learning, the hindsight oracle
    #    (--workers, --ray: its units at once, as the trials below)
    executor = cli.make_executor(args.workers, args.threads, args.ray)
    fixed_run = reuse_experiment(
        args.domain, library, targets, episodes=args.episodes, trials=args.trials,
        methods=("ours", "bpr", "oracle"), seed=args.seed, gamma=args.gamma,
        bpr_model_episodes=args.bpr_model_episodes, oracle_episodes=args.oracle_episodes,
        progress=say, executor=executor, library_dir=args.library)

    # 4. the continual agent: T independent runs over the targets, their replays, scratch
    #    (--workers, --ray: trials at once; each depends on its index alone)
    trials = continual_trials.run_trials(args.domain, args.library, targets, learner, settings,
                                  trials=args.trials, out=args.out, work=args.work,
                                  scratch=not args.no_scratch,
                                  progress=None if args.quiet else print, detector=detector,
                                  executor=executor, store=store,
                                  logger=cli.logger_type(args.logger))

    # 5. results.json (with every setting the run depended on) and the plot
    results = continual_trials.continual_results(
        args.domain, targets, trials, fixed_run, settings, threshold=threshold, own_returns=own,
        training=training, learner=learner, library=library, library_path=args.library,
        threshold_given=args.threshold is not None, bpr_model_episodes=args.bpr_model_episodes,
        oracle_episodes=args.oracle_episodes, scratch=not args.no_scratch, smoke=args.smoke,
        threads=args.threads, command=cli.command_line("recipes/continual.py", argv),
        detector=detector)
    results["config"]["workers"] = args.workers
    results["config"]["executor"] = describe(executor)
    figures = {} if args.no_plots else continual_figures(results, args.out)
    results["figures"] = {k: v.name for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out,
                         required_methods=list(continual_trials.table_methods(not args.no_scratch)))

    # 6. Table 5 and the per-target detail
    say(continual_trials.format_tables(results))
    say(wrote_line(path, results["wall_seconds"], plots=not args.no_plots))
    return results


def detect_only(args: Args, settings: ContinualConfig, library, targets: list[dict],
                target_set: str, detectors: dict, say, start: float, argv) -> dict:
    """``--detect-only``: the reuse episodes of every target and trial, no learning and no
    baselines; at which episode each novelty test would start a learning phase."""
    detection = continual_trials.detect_only(args.domain, args.library, targets, settings, detectors,
                                      trials=args.trials, progress=say)
    results = continual_trials.detection_results(
        args.domain, targets, detection, detectors, settings, target_set=target_set,
        expected=TARGET_SETS.get(target_set), library=library, library_path=args.library,
        threads=args.threads, command=cli.command_line("recipes/continual.py", argv))
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out, required_methods=["reuse"])
    say(continual_trials.format_detection(results))
    say(wrote_line(path, results["wall_seconds"], plots=False))
    return results


if __name__ == "__main__":
    main()
