"""The novelty tests on source data only: leave-one-out over the library's sources.

Two checks, every test measured on the same reuse episodes (``recipes/continual.py
--detect-only``'s harness, :func:`torchrl_bpr.experiments.continual_trials.detect_only`):

- **own**: the full library, each source task as the target: a learning phase started there is
  a false alarm (the library holds that task's own policy and model);
- **leave-one-out**: for each source j, the library without entry j, its tests set from the
  other sources alone, and task j as the target: a learning phase there is a detection (the
  task is new to that library).

``combined-both`` is the combined test with ``rule="both"`` (both tests must say novel),
replayed on the same episodes.

Usage::

    PYTHONPATH=$PWD python benchmarks/novelty_sources.py --domain nav2d --trials 3 \\
        --out runs/novelty-sources/nav2d.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from torchrl_bpr import PolicyLibrary
from torchrl_bpr.continual import CombinedNoveltyDetector, ContinualConfig
from torchrl_bpr.experiments import continual_trials
from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark


def without(library: PolicyLibrary, j: int) -> PolicyLibrary:
    """``library`` less entry ``j`` (the others' policies and models as they are)."""
    out = PolicyLibrary(library.signal, likelihood=library.likelihood_kind,
                        likelihood_config=library.likelihood_config, domain=library.domain)
    for i, t in enumerate(library.tasks):
        if i != j:
            out.expand(t.name, t.params, t.policy, t.policy_config, t.transitions,
                       model=t.model, info=t.info)
    return out


def check(domain: str, library: PolicyLibrary, targets: list[dict], settings: ContinualConfig,
          trials: int, work: Path) -> dict:
    """Every test's detections on ``targets`` with ``library`` (saved to ``work``)."""
    library.save(work)
    _, _, threshold = continual_trials.novelty(domain, library, episodes=settings.threshold_episodes,
                                        seed=settings.seed)
    detectors = continual_trials.novelty_detectors(domain, library, settings, threshold=threshold)
    detection = continual_trials.detect_only(domain, work, targets, settings, detectors, trials=trials)
    combined = detectors["combined"]
    both = CombinedNoveltyDetector(combined.performance, combined.likelihood, rule="both")
    detection["detected_after"]["combined-both"] = [
        [continual_trials.first_detection(both, run) for run in per_target]
        for per_target in detection["runs"]]
    return {
        "library": library.names,
        "targets": targets,
        "detected_after": detection["detected_after"],
        "returns": detection["returns"].tolist(),
        "settled_source": detection["sources"],
        "settled_log_likelihood": detection["log_likelihood"],
        "novelty": {name: d.record() for name, d in detectors.items()},
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True)
    p.add_argument("--library", type=Path, default=None, help="default zoo/DOMAIN")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    library = PolicyLibrary.load(args.library or Path("zoo") / args.domain)
    settings = ContinualConfig(episodes=args.episodes)
    own_targets = [dict(t.params) for t in library.tasks]
    with tempfile.TemporaryDirectory(prefix="novelty-sources-") as tmp:
        out = {"domain": args.domain, "settings": settings.to_dict(), "trials": args.trials,
               "own": check(args.domain, library, own_targets, settings, args.trials,
                            Path(tmp) / "own"),
               "leave_one_out": [check(args.domain, without(library, j), [own_targets[j]],
                                       settings, args.trials, Path(tmp) / f"without-{j}")
                                 for j in range(len(library))]}
    tests = list(out["own"]["detected_after"])
    summary = {}
    for name in tests:
        alarms = [d for row in out["own"]["detected_after"][name] for d in row]
        found = [d for c in out["leave_one_out"] for row in c["detected_after"][name] for d in row]
        summary[name] = {"false_alarms": sum(d is not None for d in alarms),
                         "own_runs": len(alarms),
                         "detections": sum(d is not None for d in found),
                         "leave_one_out_runs": len(found)}
    out = benchmark_record("novelty_sources", argv, started=start, threads=args.threads, **out,
                           summary=summary)
    write_benchmark(args.out, out)
    for name, s in summary.items():
        print(f"{args.domain} {name}: false alarms {s['false_alarms']}/{s['own_runs']}, "
              f"leave-one-out detections {s['detections']}/{s['leave_one_out_runs']}")
    print(f"wrote {args.out} in {out['wall_seconds']:.0f}s")
    return out


if __name__ == "__main__":
    main()
