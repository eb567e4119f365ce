"""Held-out check of a library's observation models: does each task's model explain its own
task's transitions best?

    python recipes/model_check.py --library zoo/ant --start 50000 --count 2000

For every source task i, the stored transitions ``[start, start + count)`` (past the first
``model_samples``, so no model was fitted on them; ``recipes/train_sources.py`` stores more
samples than it fits on; by default every stored transition past ``start``) are scored under
every task's model. Prints and returns, per task i,
the mean log-likelihood under each model j and the share of transitions whose most likely model
is i itself: the per-step identification the belief update starts from. Then each source task
plays the part of a target (``--identification-trials`` runs of ``--identification-episodes``
episodes of the method, on episode seeds no training or evaluation used): the steps until the
belief settles on the source itself (:func:`~torchrl_bpr.experiments.source_identification`).

``--fresh N`` scores N transitions per task sampled afresh instead, as the source recipe
samples a task (under every library policy with the family's exploration noise) but from env
seeds ``40_000 + i``, which no training, evaluation or sampling used: the check of a library
committed without its transitions.

Writes ``--out`` (JSON) when given.
"""

import dataclasses
import json
import sys
from pathlib import Path

import torch

from torchrl_bpr import PolicyLibrary
from torchrl_bpr._io import atomic_write_text
from torchrl_bpr.experiments import cli, source_identification
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.presets import domain_help
from torchrl_bpr.sources import sample_task, training_settings

#: The first env seed of ``--fresh``'s samples (task i: FRESH_SEED + i); the source recipe
#: samples from 0 + i, evaluates from 10_000 + i and 20_000 + i, the identification from 30_000.
FRESH_SEED = 40_000


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags."""

    library: Path = arg(help="the library directory", type=Path)
    domain: str | None = arg(None, "the library's task family (" + domain_help() + "); needed "
                             "for a library trained on a MODULE:ATTR family, whose recorded "
                             "domain is never imported", type=cli.domain,
                             default_text="the library's, when it is a registered name")
    start: int | None = arg(None, "first held-out transition", type=cli.non_negative_int,
                            default_text="the library's model_samples")
    count: int | None = arg(None, "held-out transitions scored per task",
                            type=cli.positive_int,
                            default_text="every stored transition past --start")
    fresh: int | None = arg(None, "score this many freshly sampled transitions per task instead "
                            "of stored ones (a library without transitions)",
                            type=cli.positive_int, default_text="the stored ones")
    identification_trials: int = arg(
        2, "runs per source task of the method on the task itself (0: none)",
        type=cli.non_negative_int)
    identification_episodes: int = arg(1, "episodes per such run", type=cli.positive_int)
    threads: int = arg(1, "torch threads", type=cli.threads)
    out: Path | None = arg(None, "JSON file to write the result to", type=cli.output_file,
                           default_text="none")

    def validate(self, parser) -> "Args":
        domain, manifest = cli.check_library_domain(parser, self.domain, self.library)
        if self.fresh is not None:
            if self.start is not None or self.count is not None:
                parser.error("--fresh samples its own transitions: --start and --count are "
                             "settings of the stored ones")
            return dataclasses.replace(self, domain=domain)
        start = self.start
        if start is None:  # the first transition no model was fitted on
            config = (manifest.get("metadata") or {}).get("config", {})
            start = int(config.get("model_samples", 0))
        if self.count is None:
            cli.check_stored_transitions(parser, manifest, "--start", start + 1,
                                         f"--start {start}", "pass a smaller --start")
        else:
            end = start + self.count
            cli.check_stored_transitions(parser, manifest, "--start/--count", end,
                                         f"[{start}, {end})", "pass a smaller --start or --count")
        return dataclasses.replace(self, start=start, domain=domain)


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)

    # 1. the library and its observation models
    library = PolicyLibrary.load(args.library)
    likelihood = library.likelihood()

    # 2. each task's held-out transitions under every task's model
    start, rows = args.start, []
    for i, task in enumerate(library.tasks):
        held_out = held_out_transitions(args, library, i)
        with torch.no_grad():
            ll = likelihood.log_likelihood(held_out)  # [M, n]
        rows.append({
            "task": task.name,
            "mean_log_likelihood": ll.mean(0).tolist(),
            "own_model_most_likely": (ll.argmax(-1) == i).double().mean().item(),
            "count": ll.shape[0],
        })
        print(f"{task.name}: mean log-likelihood per model "
              f"{[f'{v:.4g}' for v in rows[-1]['mean_log_likelihood']]}, own model most likely "
              f"for {100 * rows[-1]['own_model_most_likely']:.1f}% of {ll.shape[0]}", flush=True)

    # 3. each source task as a target: the steps until the belief settles on it
    if args.identification_trials:
        found = source_identification(library, domain=args.domain,
                                      episodes=args.identification_episodes,
                                      trials=args.identification_trials)
        for row, ident in zip(rows, found):
            row["identification"] = {k: v for k, v in ident.items() if k != "task"}
            print(f"{row['task']} as a target: identification steps "
                  f"{ident['identification_steps']}, settled on itself in "
                  f"{100 * ident['correct_source_rate']:.0f}% of runs", flush=True)

    # 4. the result (one count when every task scored as many transitions)
    counts = {row["count"] for row in rows}
    result = {
        "library": str(args.library), "models": library.names, "start": start,
        **({"fresh": args.fresh, "fresh_seed": FRESH_SEED} if args.fresh else {}),
        "count": counts.pop() if len(counts) == 1 else None, "tasks": rows,
        "command": "python recipes/model_check.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    if args.out:
        atomic_write_text(args.out, json.dumps(result, indent=1))
    return result


def held_out_transitions(args: Args, library: PolicyLibrary, i: int):
    """Task ``i``'s transitions to score: stored ones from ``--start``, or ``--fresh`` new ones."""
    task = library.tasks[i]
    if args.fresh is None:
        end = None if args.count is None else args.start + args.count
        return task.transitions[args.start:end]
    training = training_settings(args.domain, samples=args.fresh)
    return sample_task(args.domain, dict(task.params), library.policies, training,
                       seed=FRESH_SEED + i)


if __name__ == "__main__":
    main()
