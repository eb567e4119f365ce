"""Warm against cold learning phases, on the source tasks alone: should a new policy start from
the library's best policy on the new task, or from scratch?

    python recipes/warm_start.py --domain cartpole --out docs/results/warm-start-cartpole

Each source task in turn is the new task of a library made of the other sources (leave one
out; no target task is played). Its bar is the best other policy's mean return there over
``--beat-episodes`` episodes; a new policy is trained on it with the continual learner (the
family's ``SourceTraining``, trained on until it beats the bar and solves the task, as a
learning phase of ``recipes/continual.py``), once from scratch and once from the best other
policy's weights (DQN: the whole Q-network; TD3: the actor), with the same seed, in each of
``--trials`` trials. The record of every run (frames trained, the first in-run evaluation above
the bar, the evaluation, the wall time) and a summary per start go to ``OUT/results.json``.

Runs accumulate: each finished trial is written to ``OUT/trials`` as it ends, and a rerun with
the same settings goes on from them (``--trials N`` larger than before adds trials). Cost: two
learning phases per source task per trial (CartPole: 40k-100k DQN frames each, one to a few
minutes on one core). ``--smoke`` runs it with tiny budgets in seconds.
"""

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import ClassVar

import torch

from torchrl_bpr._io import atomic_write_text
from torchrl_bpr.experiments import cli, continual_trials
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.experiments.results import load_library
from torchrl_bpr.experiments.trial_store import TrialStore, describe_settings
from torchrl_bpr.experiments.warm_start import leave_one_out_bars, summarize, warm_start_trial
from torchrl_bpr.presets import domain_help
from torchrl_bpr.sources import source_learner


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags."""

    domain: str = arg(help=domain_help(), type=cli.domain)
    out: Path = arg(help="output directory", type=cli.results_dir)
    library: Path | None = arg(None, "source library", type=Path, default_text="zoo/DOMAIN")
    trials: int = arg(3, "trials (each trains every source task cold and warm)",
                      type=cli.positive_int)
    beat_episodes: int = arg(5, "episodes per other policy on the task, for the bar (the "
                             "continual agent's default)", type=cli.positive_int)
    gamma: float = arg(0.99, "discount of the bar's evaluation (the continual agent's)",
                       type=cli.discount)
    seed: int = arg(0, "base seed of the bars and the learning phases",
                    type=cli.non_negative_int)
    smoke: bool = arg(False, "tiny budgets (tests, a first look)")
    threads: int = arg(1, "torch threads", type=cli.threads)

    #: --smoke's training budget (SourceTraining fields), as recipes/continual.py's but with
    #: the sources' network sizes: a warm start needs the library's architecture.
    SMOKE: ClassVar[dict] = dict(frames=600, samples=60, model_samples=60,
                                 eval_episodes=1, init_random_frames=200, batch_size=32,
                                 trainer_eval_episodes=1)

    def validate(self, parser) -> "Args":
        cli.check_library(parser, self.domain, self.library)
        return dataclasses.replace(self, library=self.library or Path("zoo") / self.domain)


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)

    # 1. the library, the learner (the sources' trainer), each source's leave-one-out bar
    library = load_library(args.domain, args.library)
    training = continual_trials.training_settings(args.domain,
                                                  smoke=Args.SMOKE if args.smoke else None)
    learner = source_learner(args.domain, training, args.threads)
    bars = leave_one_out_bars(args.domain, library, episodes=args.beat_episodes,
                              gamma=args.gamma, seed=args.seed)
    for bar in bars:
        print(f"{bar['task']}: bar {bar['bar']:.1f} (policy {bar['policy']}; own policy "
              f"{bar['own_return']:.1f})", flush=True)

    # 2. the trials, each stored as it ends
    store = TrialStore(args.out / "trials", describe_settings({
        "domain": args.domain, "library": library.names, "learner": learner, "bars": bars,
        "seed": args.seed}))
    runs, finished = [], set(store.finished(args.trials))
    for r in range(args.trials):
        if r in finished:
            runs += store.load(r)
            continue
        trial = warm_start_trial(learner, args.domain, library, bars, trial=r, seed=args.seed)
        store.save(r, trial)
        runs += trial
        for run in trial:
            print(f"trial {r} {run['task']} {run['start']}: {run['trained_frames']} frames, "
                  f"first above the bar at {run['first_frame_above_bar']}, eval "
                  f"{run['eval_return']:.1f}", flush=True)

    # 3. the result
    result = {
        "domain": args.domain, "library": str(args.library), "trials": args.trials,
        "bars": bars, "summary": summarize(runs), "runs": runs,
        "config": {"trainer": learner.config.to_dict(), "max_frames": learner.max_frames,
                   "extend_frames": learner.extend_frames, "beat_episodes": args.beat_episodes,
                   "smoke": args.smoke, "threads": args.threads, "seed": args.seed},
        "command": "python recipes/warm_start.py " + " ".join(
            sys.argv[1:] if argv is None else argv),
        "wall_seconds": round(time.perf_counter() - start, 1),
    }
    atomic_write_text(args.out / "results.json", json.dumps(result, indent=1))
    print(json.dumps(result["summary"], indent=1))
    return result


if __name__ == "__main__":
    main()
