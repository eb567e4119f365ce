"""The reuse harness's episode loop: the full-batch loop (every env steps until the slowest has
finished, a torchrl ``Collector``) against the compacted one (finished envs leave the batch),
on the main reuse job's settings, in one run.

    python benchmarks/reuse_compaction.py --out benchmarks/results/reuse_compaction.json

For each domain (default nav2d and cartpole, the committed ``zoo/`` libraries and the family's
near targets, ``recipes/reuse.py``'s defaults: K = 10, 10 trials, BPR's model on 100
episodes, the oracle on 5), :func:`~torchrl_bpr.experiments.reuse_experiment` runs with
``compact=False`` and with ``compact=True``, ``--repeats`` times each, interleaved. Every row has
the median seconds of each stage (oracle evaluation, BPR's model, each method) and of the
whole experiment, their ratios full / compacted (the speed-up, measured in this run), each
method's ``executed_steps`` and ``recorded_steps``, and ``same_results``: whether the
``methods`` block of results.json (less timings and executed steps) is the same in both.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
import torchrl

from torchrl_bpr.experiments import reuse_experiment, summarise
from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.experiments.results import load_library, load_targets

ROOT = Path(__file__).resolve().parents[1]
FULL = dict(episodes=10, trials=10, bpr_model_episodes=100, oracle_episodes=5, targets=None)
QUICK = dict(episodes=2, trials=2, bpr_model_episodes=2, oracle_episodes=1, targets=2)


def one_run(domain, library, targets, cfg, compact):
    t0 = time.perf_counter()
    run = reuse_experiment(domain, library, targets, episodes=cfg["episodes"],
                           trials=cfg["trials"], bpr_model_episodes=cfg["bpr_model_episodes"],
                           oracle_episodes=cfg["oracle_episodes"], seed=0, compact=compact)
    total = time.perf_counter() - t0
    methods = summarise(run)
    steps = {m: {"executed_steps": s.pop("executed_steps"), "recorded_steps": s["recorded_steps"]}
             for m, s in methods.items()}
    for s in methods.values():
        s.pop("seconds", None)
    return dict(run.seconds, total=total), steps, json.dumps(methods, sort_keys=True)


def bench_domain(domain, cfg, repeats):
    library = load_library(domain, ROOT / "zoo" / domain)
    targets = load_targets(domain)
    if cfg["targets"]:
        targets = targets[: cfg["targets"]]
    seconds = {False: [], True: []}
    steps, results = {}, {}
    for r in range(repeats):
        for compact in ((False, True) if r % 2 == 0 else (True, False)):
            s, st, res = one_run(domain, library, targets, cfg, compact)
            seconds[compact].append(s)
            steps[compact], results[compact] = st, res
    stages = list(seconds[False][0])
    median = {c: {k: statistics.median(x[k] for x in seconds[c]) for k in stages}
              for c in seconds}
    row = dict(domain=domain, n_targets=len(targets), B=len(targets) * cfg["trials"],
               repeats=repeats,
               seconds_full={k: round(v, 3) for k, v in median[False].items()},
               seconds_compact={k: round(v, 3) for k, v in median[True].items()},
               speedup={k: round(median[False][k] / median[True][k], 2) for k in stages},
               steps_full=steps[False], steps_compact=steps[True],
               same_results=results[False] == results[True])
    print(f"{domain}: total {row['seconds_full']['total']:.1f}s -> "
          f"{row['seconds_compact']['total']:.1f}s (x{row['speedup']['total']:.2f}); "
          + ", ".join(f"{k} x{v:.2f}" for k, v in row["speedup"].items() if k != "total")
          + f"; same results: {row['same_results']}", flush=True)
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--domains", nargs="+", default=["nav2d", "cartpole"])
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(QUICK if args.quick else FULL)
    t0 = time.perf_counter()
    rows = [bench_domain(d, cfg, args.repeats) for d in args.domains]
    result = benchmark_record(
        "reuse_compaction", argv, started=t0, quick=args.quick, threads=args.threads,
        config=cfg, torchrl=torchrl.__version__, rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
