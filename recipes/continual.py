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
(``OUT/libraries/trial-<r>``), then goes back to reuse with a fresh belief. A new policy that
evaluates below the window mean that started its learning phase is discarded instead (a failed
training run; ``--admit-worse`` adds it anyway, as the paper's Algorithm 1).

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
learning phases marked), ``OUT/logs/trial-<r>/`` (torchrl CSV logs and ``events.jsonl``),
``OUT/libraries/trial-<r>/`` (each grown library) and trainer checkpoints under ``--work``
(default ``OUT/work``), from which an interrupted run resumes its training.

Cost: each trial trains one policy per unknown target plus one ``scratch`` policy per target,
each with the source policies' budget and "train until solved" rule (nav2d: 8k to 32k TD3
frames, about 75 s per 8k on one free core; cartpole: 40k to 100k DQN frames), so a nav2d trial
over the four far targets takes about 10-20 minutes; ``--trials 3`` is a third of the paper's 10.
``--smoke`` runs the whole pipeline with tiny budgets in seconds (the policies learn nothing).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import time
from pathlib import Path

import torch

from torchrl_bpr import PolicyLibrary, envs
from torchrl_bpr.continual import (
    DEFAULT_WINDOW,
    ContinualAgent,
    ContinualConfig,
    default_margin,
    novelty_threshold,
    own_task_returns,
)
from torchrl_bpr.harness import cli, compare_runs, reuse_experiment, run_info, summarise
from torchrl_bpr.harness.plots import HAS_MATPLOTLIB
from torchrl_bpr.harness.protocol import evaluate_policies
from torchrl_bpr.harness.results import (
    format_method_table,
    format_row_table,
    load_library,
    load_targets,
    target_params,
    target_vectors,
    write_results,
)
from torchrl_bpr.harness.stats import summarise_returns
from torchrl_bpr.presets import SourceTraining, domain_help
from torchrl_bpr.sources import source_learner
from torchrl_bpr.trainers._common import derive_seed

# -- hyperparameters -----------------------------------------------------------------------------
EPISODES = 10  # K, reuse episodes per target task (paper: 10)
TRIALS = 10  # independent runs of the agent over the target sequence (paper: 10)
SEED = 0
GAMMA = 0.99  # discount of the returns BPR learns from (as recipes/reuse.py)
WINDOW = DEFAULT_WINDOW  # k: episodes whose mean return is compared with the threshold
MARGIN = None  # threshold = U_min - margin (return units); None -> the family's novelty_margin
THRESHOLD = None  # an absolute threshold instead (overrides MARGIN)
THRESHOLD_EPISODES = 5  # episodes per source policy on its own task, for U_min
MAX_LEARNING_PHASES = 1  # per target
ADMIT_WORSE = False  # True: add a new policy even when it evaluates below the reuse it replaces
HINDSIGHT_EPISODES = 1  # per library policy, for the correct source of a target reused as is
BPR_MODEL_EPISODES = 100  # BPR's performance model (paper: 100)
ORACLE_EPISODES = 5  # the fixed library's hindsight evaluation
THREADS = 1  # the machine is shared; the envs are tiny
# Training of a new policy (and of scratch): the source policies' settings, the family's
# SourceTraining; "train until solved" as there. --smoke replaces them with these (and trains
# for --frames only, unless --max-frames is given).
SMOKE = dict(frames=600, num_cells=[16], samples=60, model_samples=60,
             eval_episodes=1, init_random_frames=200, batch_size=32, trainer_eval_episodes=1,
             bpr_model_episodes=2, oracle_episodes=1, threshold_episodes=1)


_PROTOCOL_KEYS = ("bpr_model_episodes", "oracle_episodes", "threshold_episodes")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True, type=cli.domain, help=domain_help())
    p.add_argument("--out", required=True, type=cli.output_dir, help="output directory")
    p.add_argument("--library", type=Path, default=None, help="source library (default zoo/DOMAIN)")
    p.add_argument("--targets", type=Path, default=None,
                   help="JSON list of target tasks, in order; default: the paper's far targets")
    p.add_argument("--episodes", type=cli.positive_int, default=EPISODES, help="K")
    p.add_argument("--trials", type=cli.positive_int, default=TRIALS)
    p.add_argument("--seed", type=cli.non_negative_int, default=SEED)
    p.add_argument("--gamma", type=cli.discount, default=GAMMA)
    p.add_argument("--window", type=cli.positive_int, default=WINDOW, help="k")
    p.add_argument("--margin", type=cli.finite_float, default=MARGIN)
    p.add_argument("--threshold", type=cli.finite_float, default=THRESHOLD)
    p.add_argument("--threshold-episodes", type=cli.positive_int, default=None)
    p.add_argument("--max-learning-phases", type=cli.non_negative_int,
                   default=MAX_LEARNING_PHASES)
    p.add_argument("--admit-worse", action="store_true", default=ADMIT_WORSE,
                   help="expand the library with every new policy, as Algorithm 1, even one "
                        "that evaluates below the reuse episodes that started its learning phase")
    p.add_argument("--hindsight-episodes", type=cli.non_negative_int,
                   default=HINDSIGHT_EPISODES)
    p.add_argument("--bpr-model-episodes", type=cli.positive_int, default=None)
    p.add_argument("--oracle-episodes", type=cli.positive_int, default=None)
    p.add_argument("--frames", type=cli.positive_int, default=None,
                   help="training frames of a new policy")
    p.add_argument("--max-frames", type=cli.positive_int, default=None,
                   help="train on (in steps of frames/2) until solved (the source policies' "
                        "criterion, or for ant and humanoid the novelty threshold), up to this")
    p.add_argument("--num-cells", type=cli.positive_int, nargs="+", default=None)
    p.add_argument("--samples", type=cli.positive_int, default=None,
                   help="N, transitions of a new task")
    p.add_argument("--model-samples", type=cli.positive_int, default=None,
                   help="how many of them its model is fitted on")
    p.add_argument("--eval-episodes", type=cli.positive_int, default=None)
    p.add_argument("--work", type=cli.output_dir, default=None,
                   help="trainer checkpoints (default OUT/work)")
    p.add_argument("--no-scratch", action="store_true",
                   help="skip the scratch policies (not in Table 5; half a trial's training)")
    p.add_argument("--smoke", action="store_true", help="tiny budgets (tests, a first look)")
    p.add_argument("--threads", type=cli.positive_int, default=THREADS)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.window > args.episodes and args.max_learning_phases > 0:
        p.error(f"--window {args.window}: no decision before k episodes, and a target gets only "
                f"--episodes {args.episodes}, so no learning phase could start")
    cli.check_library(p, args.domain, args.library)
    cli.check_targets(p, args.domain, args.targets,
                      default=envs.get_domain(args.domain).far_targets)
    return args


def training_settings(args) -> SourceTraining:
    """The family's SourceTraining, with the smoke values and the command-line overrides."""
    changes = {k: v for k, v in SMOKE.items() if k not in _PROTOCOL_KEYS} if args.smoke else {}
    for key in ("frames", "max_frames", "num_cells", "samples", "model_samples", "eval_episodes"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    if args.smoke and args.max_frames is None:
        changes["max_frames"] = changes["frames"]  # no training on until solved
    return dataclasses.replace(envs.get_domain(args.domain).training, **changes)


def clears_threshold(threshold: float, evaluation: dict) -> bool:
    """A learning phase's stopping rule where the domain has no ``SOLVED`` criterion."""
    return evaluation["mean_return"] >= threshold


def final_stats(returns: torch.Tensor) -> dict:
    """Table 5's number: the return of the last (K-th) episode, over targets and trials."""
    last = returns[..., -1].to(torch.float64)  # [n_targets, trials]
    n = last.numel()
    return {
        "final_return": float(last.mean()),
        "final_stderr": float(last.std(unbiased=True) / math.sqrt(n)) if n > 1 else 0.0,
        "final_std": float(last.std(unbiased=True)) if n > 1 else 0.0,
        "per_target_final": last.mean(-1).tolist(),
    }


def _median(values):
    found = torch.tensor([v for v in values if v is not None and not math.isnan(v)],
                         dtype=torch.float64)
    return float(found.quantile(0.5)) if found.numel() else None


def plot_continual(path: Path, domain: str, targets, ours, bpr, scratch, detected, *,
                   episodes: int) -> Path | None:
    """Return per episode on each target: ours, BPR and scratch (if run), learning phases
    marked."""
    if not HAS_MATPLOTLIB:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print
    domain, K, T = args.domain, args.episodes, args.trials
    smoke = SMOKE if args.smoke else {}
    bpr_model_episodes = args.bpr_model_episodes or smoke.get("bpr_model_episodes",
                                                              BPR_MODEL_EPISODES)
    oracle_episodes = args.oracle_episodes or smoke.get("oracle_episodes", ORACLE_EPISODES)
    threshold_episodes = args.threshold_episodes or smoke.get("threshold_episodes",
                                                              THRESHOLD_EPISODES)

    # 1. the source library, the targets, the learner
    lib_path = args.library or Path("zoo") / domain
    library = load_library(domain, lib_path)
    info = envs.get_domain(domain)
    targets = ([dict(t) for t in info.far_targets] if args.targets is None
               else load_targets(domain, args.targets))
    training = training_settings(args)
    learner = source_learner(domain, training, args.threads)
    work = args.work or args.out / "work"
    say(f"library {lib_path}: {library.names}; {len(targets)} targets; new policies: "
        f"{training.algo} {learner.config.total_frames}-{learner.max_frames} frames")

    # 2. the novelty threshold, from the source policies' own returns
    own = own_task_returns(domain, library, episodes=threshold_episodes, seed=args.seed)
    margin = default_margin(domain, own, args.margin)
    threshold = args.threshold if args.threshold is not None else novelty_threshold(own, margin)
    say(f"own-task returns {[round(v, 2) for v in own.tolist()]}: threshold {threshold:.2f} "
        f"(margin {margin:g}), window k = {args.window}")
    if learner.solved is None:
        # Ant and Humanoid have no "solved" of their own: with --max-frames above --frames, a
        # new policy trains on until it clears the threshold, the least a new entry should do.
        learner.solved = functools.partial(clears_threshold, threshold)

    # 3. the fixed library: BPR (Table 5), our method without learning, the hindsight oracle
    fixed_run = reuse_experiment(
        domain, library, targets, episodes=K, trials=T, methods=("ours", "bpr", "oracle"),
        seed=args.seed, gamma=args.gamma, bpr_model_episodes=bpr_model_episodes,
        oracle_episodes=oracle_episodes, progress=say)
    fixed = summarise(fixed_run)

    # 4. the continual agent: T independent runs over the target sequence, and scratch
    ours = torch.zeros(len(targets), T, K, dtype=torch.float64)
    scratch = torch.zeros(len(targets), T, K, dtype=torch.float64)
    runs, replay = [[None] * T for _ in targets], [[None] * T for _ in targets]
    scratch_info, events = [[None] * T for _ in targets], []
    agent_seconds = scratch_seconds = 0.0
    scratch_targets = [] if args.no_scratch else targets
    # The agent's settings; each trial's agent runs them with its own seed.
    settings = ContinualConfig(
        threshold=threshold, margin=margin, window=args.window, episodes=K,
        samples=training.samples, model_samples=training.model_samples,
        exploration_sigma=training.exploration, max_learning_phases=args.max_learning_phases,
        admit_worse=args.admit_worse, gamma=args.gamma, seed=args.seed,
        threshold_episodes=threshold_episodes, hindsight_episodes=args.hindsight_episodes)
    for r in range(T):
        seed_r = derive_seed(args.seed, "trial", r)
        t0 = time.perf_counter()
        agent = ContinualAgent(
            domain, PolicyLibrary.load(lib_path), learner,
            config=dataclasses.replace(settings, seed=seed_r),
            library_dir=args.out / "libraries" / f"trial-{r}",
            work_dir=work / f"seed-{args.seed}" / f"trial-{r}",
            log_dir=args.out / "logs" / f"trial-{r}",
            progress=lambda msg, r=r: say(f"trial {r} {msg}"))
        for i, run in enumerate(agent.run(targets)):
            ours[i, r] = run.returns
            runs[i][r] = run
        events += [{"trial": r, **e} for e in agent.events]
        # Replay: the grown library on every target again, fresh belief, no learning: each
        # entry is still found once the later ones are in (plug-and-play).
        replayer = ContinualAgent(domain, agent.library, learner, config=dataclasses.replace(
            settings, max_learning_phases=0, seed=derive_seed(seed_r, "replay"),
            hindsight_episodes=max(1, args.hindsight_episodes)))
        for i, run in enumerate(replayer.run(targets)):
            replay[i][r] = run
        agent_seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        for i, task in enumerate(scratch_targets):
            make_env = functools.partial(envs.make, domain, **task)
            learned = learner(make_env, seed=derive_seed(seed_r, "scratch", i),
                              out_dir=work / f"seed-{args.seed}" / f"trial-{r}" / f"scratch-{i}")
            scratch[i, r] = evaluate_policies(domain, [task], [learned.policy], episodes=K,
                                              gamma=args.gamma,
                                              seed=derive_seed(seed_r, "scratch-eval", i)
                                              )["returns"][0, 0]
            scratch_info[i][r] = {"frames": learned.frames, "eval_return": learned.eval_return,
                                  "solved": learned.solved,
                                  "train_seconds": round(learned.wall_seconds, 2)}
            say(f"trial {r} [target {i}] scratch: {learned.frames} frames, mean return "
                f"{float(scratch[i, r].mean()):.2f}")
        scratch_seconds += time.perf_counter() - t0

    # 5. results.json
    flat = [runs[i][r] for i in range(len(targets)) for r in range(T)]  # target-major
    ident = [x.identification_steps for x in flat]
    ours_summary = summarise_returns(ours, seed=args.seed)
    ours_summary.update(final_stats(ours))
    ours_summary.update({
        "identification_steps_median": _median(ident),
        "identification_steps": [None if math.isnan(v) else v for v in ident],
        "correct_source_rate": float(sum(not math.isnan(v) for v in ident) / len(ident)),
        "identification_definition": "steps of the last reuse phase until the belief's argmax "
                                     "is the new entry (or, without learning, the hindsight-best "
                                     "library policy) and stays there",
        "learned_rate": float(sum(x.learned for x in flat) / len(flat)),
        "rejected_rate": float(sum(x.rejected > 0 for x in flat) / len(flat)),
        "detected_after": [x.detected_after for x in flat],
        "learning_frames": [x.learning[0]["frames"] if x.learning else None for x in flat],
        "seconds": agent_seconds,
    })
    methods = {"ours": ours_summary, "bpr": dict(fixed["bpr"])}
    if not args.no_scratch:
        methods["scratch"] = summarise_returns(scratch, seed=args.seed)
        methods["scratch"].update(final_stats(scratch))
        methods["scratch"].update({
            "training": [scratch_info[i][r] for i in range(len(targets)) for r in range(T)],
            "seconds": scratch_seconds})
    methods.update({"ours_fixed": dict(fixed["ours"]), "oracle_fixed": dict(fixed["oracle"])})
    for name, source in (("bpr", "bpr"), ("ours_fixed", "ours"), ("oracle_fixed", "oracle")):
        methods[name].update(final_stats(fixed_run.returns(source)))
        if "vs_ours" in methods[name]:
            methods[name]["vs_ours_fixed"] = methods[name].pop("vs_ours")
    method_returns = {"bpr": fixed_run.returns("bpr"), "ours_fixed": fixed_run.returns("ours"),
                      "oracle_fixed": fixed_run.returns("oracle")}
    if not args.no_scratch:
        method_returns["scratch"] = scratch
    for name, returns in method_returns.items():
        methods[name]["vs_ours"] = compare_runs(ours, returns, seed=args.seed)
        methods[name]["final_vs_ours"] = compare_runs(ours[..., -1:], returns[..., -1:],
                                                      seed=args.seed)
    vectors = target_vectors(domain, targets)
    detected = [[runs[i][r].detected_after for r in range(T)] for i in range(len(targets))]
    per_target = []
    for i, vec in enumerate(vectors):
        per_target.append({
            "target": vec,
            **{f"{m}_final": methods[m]["per_target_final"][i] for m in methods},
            "learned_rate": sum(runs[i][r].learned for r in range(T)) / T,
            "rejected": [runs[i][r].rejected for r in range(T)],
            "detected_after": detected[i],
            "identification_steps": [runs[i][r].summary()["identification_steps"]
                                     for r in range(T)],
            "new_policy_eval_return": [runs[i][r].learning[0]["eval_return"]
                                       if runs[i][r].learning else None for r in range(T)],
            "library_size_after": [runs[i][r].library_size_after for r in range(T)],
        })
    results = {
        "domain": domain,
        "recipe": "continual",
        "episodes": K,
        "trials": T,
        "targets": vectors,
        "target_params": target_params(domain, targets),
        "methods": methods,
        "config": {
            **settings.to_dict(), "threshold_given": args.threshold is not None,
            "bpr_model_episodes": bpr_model_episodes, "oracle_episodes": oracle_episodes,
            "training": {**training.to_dict(), "likelihood": library.likelihood_kind,
                         "likelihood_config": library.likelihood_config.to_dict()},
            "trainer": learner.config.to_dict(), "max_frames": learner.max_frames,
            "smoke": args.smoke, "library": str(lib_path), "library_tasks": library.names,
            "threads": args.threads, "scratch": not args.no_scratch,
            "command": " ".join(["python", "recipes/continual.py", *(argv or sys.argv[1:])]),
        },
        "threshold": threshold,
        "own_task_returns": own.tolist(),
        "per_target": per_target,
        "runs": [{"trial": r, **runs[i][r].summary()} for i in range(len(targets))
                 for r in range(T)],
        "replay": {
            "description": "after each trial, the grown library reused on every target again "
                           "(fresh belief, no learning); correct source: the hindsight-best "
                           "entry of the grown library",
            "final_return": float(torch.tensor([[replay[i][r].returns[-1].item() for r in range(T)]
                                                for i in range(len(targets))]).mean()),
            "per_target": [{
                "target": vec,
                "final_return": [replay[i][r].returns[-1].item() for r in range(T)],
                "correct_source": [replay[i][r].correct_source for r in range(T)],
                "learned_entry": [runs[i][r].new_entry for r in range(T)],
                "identification_steps": [replay[i][r].summary()["identification_steps"]
                                         for r in range(T)],
            } for i, vec in enumerate(vectors)],
        },
        "fixed_library": run_info(fixed_run),
        "events": events,
    }
    figures = {}
    if not args.no_plots:
        figures["returns"] = plot_continual(
            args.out / "returns.png", domain, vectors, ours, fixed_run.returns("bpr"),
            None if args.no_scratch else scratch, detected, episodes=K)
    results["figures"] = {k: str(v.name) for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    table_methods = ("bpr", "ours") if args.no_scratch else ("bpr", "ours", "scratch")
    path = write_results(results, args.out, required_methods=list(table_methods))

    # 6. Table 5 and the per-target detail
    table = {m: {"mean_return": methods[m]["final_return"], "stderr": methods[m]["final_stderr"]}
             for m in table_methods}
    say("\nfinal received return (episode K), mean ± stderr over targets and trials:")
    say(format_method_table({domain: table}, order=table_methods))
    rows = []
    for t, rp in zip(per_target, results["replay"]["per_target"]):
        idents = [v for v in t["identification_steps"] if v is not None]
        rows.append([
            t["target"], f"{t['ours_final']:.2f}", f"{t['bpr_final']:.2f}",
            f"{t.get('scratch_final', math.nan):.2f}", f"{t['learned_rate']:.2f}",
            ",".join("-" if d is None else str(d) for d in t["detected_after"]),
            "-" if not idents else f"{_median(idents):g}",
            f"{sum(rp['final_return']) / len(rp['final_return']):.2f}",
        ])
    say("")
    say(format_row_table(["target", "ours final", "BPR final", "scratch", "learned",
                          "learning after episode", "ident. steps (median)",
                          "replay final"], rows))
    say(f"\nwrote {path}" + ("" if HAS_MATPLOTLIB or args.no_plots else " (no plots: matplotlib "
                             "is not installed)") + f" in {results['wall_seconds']:.1f}s")
    return results


if __name__ == "__main__":
    main()
