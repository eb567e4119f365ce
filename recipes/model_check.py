"""Held-out check of a library's observation models: does each task's model explain its own
task's transitions best?

    python recipes/model_check.py --library zoo/ant --start 50000 --count 2000

For every source task i, the stored transitions ``[start, start + count)`` (past the first
``model_samples``, so no model was fitted on them; ``recipes/train_sources.py`` stores more
samples than it fits on) are scored under every task's model. Prints and returns, per task i,
the mean log-likelihood under each model j and the share of transitions whose most likely model
is i itself: the per-step identification the belief update starts from.

Writes ``--out`` (JSON) when given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from torchrl_bpr import PolicyLibrary
from torchrl_bpr.harness import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--library", required=True, type=Path)
    p.add_argument("--start", type=cli.non_negative_int, default=None,
                   help="first held-out transition (default: the library's model_samples)")
    p.add_argument("--count", type=cli.positive_int, default=2000)
    p.add_argument("--threads", type=cli.positive_int, default=1)
    p.add_argument("--out", type=cli.output_file, default=None)
    args = p.parse_args(argv)
    manifest = cli.check_library(p, None, args.library)
    if args.start is None:  # the first transition no model was fitted on
        config = (manifest.get("metadata") or {}).get("config", {})
        args.start = int(config.get("model_samples", 0))
    end = args.start + args.count
    cli.check_stored_transitions(p, manifest, "--start/--count", end,
                                 f"[{args.start}, {end})", "pass a smaller --start or --count")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    library = PolicyLibrary.load(args.library)
    start = args.start
    likelihood = library.likelihood()
    rows = []
    for i, task in enumerate(library.tasks):
        with torch.no_grad():
            ll = likelihood.log_likelihood(task.transitions[start:start + args.count])  # [M, n]
        rows.append({
            "task": task.name,
            "mean_log_likelihood": ll.mean(0).tolist(),
            "own_model_most_likely": (ll.argmax(-1) == i).double().mean().item(),
        })
        print(f"{task.name}: mean log-likelihood per model "
              f"{[f'{v:.4g}' for v in rows[-1]['mean_log_likelihood']]}, own model most likely "
              f"for {100 * rows[-1]['own_model_most_likely']:.1f}%", flush=True)
    result = {
        "library": str(args.library), "models": library.names, "start": start,
        "count": args.count, "tasks": rows,
        "command": "python recipes/model_check.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
