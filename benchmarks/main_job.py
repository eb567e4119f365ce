"""The main job (``recipes/reuse.py``) end to end: this tree's harness against the harness of a
baseline commit, in one run, with the same results.

    python benchmarks/main_job.py --out benchmarks/results/main_job.json

For each domain (default nav2d and cartpole: the committed ``zoo/`` libraries, the family's
targets, the recipe's defaults of 10 trials of K = 10 episodes), ``recipes/reuse.py --domain D
--no-plots --quiet --threads 1`` runs as a subprocess from this tree and from the baseline
commit's tree (``git archive`` into a temporary folder, imported through ``PYTHONPATH``),
``--repeats`` times each, the two interleaved and their order alternated. Each row has the
medians of:

- ``harness_s``: the sum of results.json's ``stage_seconds`` (the oracle's evaluation, BPR's
  performance model and each method's episodes): the harness's work;
- ``wall_s``: the recipe's own ``wall_seconds`` (loading the library and targets too);
- ``process_s``: the subprocess's wall time (Python start and imports too);

their ratios baseline / this tree (the speed-up), ``stage_s_tree`` / ``stage_s_baseline`` (each
stage of ``stage_seconds`` apart: where the time goes), and ``same_results``: whether each method's
numbers in results.json (every key both trees record, less timings and step counts) are the
same. The default baseline is the last commit before the harness's compacted loop, whose
results ``tests/test_compaction.py`` checks bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torchrl

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.experiments.results import without_timings

ROOT = Path(__file__).resolve().parents[1]
#: The harness before finished runs left the batch: full-batch ``Collector`` episodes.
BASELINE = "0a092e7"
STEP_COUNTS = ("executed_steps", "recorded_steps")


def tree_of(commit: str, into: Path) -> Path:
    """The files of ``commit`` (``git archive``) under ``into``."""
    into.mkdir(parents=True, exist_ok=True)
    archive = into / "tree.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), commit],
                   check=True)
    tree = into / "tree"
    tree.mkdir()
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    archive.unlink()
    return tree


def run_recipe(tree: Path, domain: str, out: Path, extra: list[str]) -> dict:
    """One ``recipes/reuse.py`` run from ``tree``: its results.json and the process's seconds."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    command = [sys.executable, str(tree / "recipes" / "reuse.py"), "--domain", domain,
               "--out", str(out), "--no-plots", "--quiet", "--threads", "1", *extra]
    t = time.perf_counter()
    subprocess.run(command, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - t
    results = json.loads((out / "results.json").read_text())
    return {"results": results, "process_s": seconds, "wall_s": results["wall_seconds"],
            "harness_s": sum(results["stage_seconds"].values())}


def method_numbers(results: dict) -> dict:
    """Each method's numbers, less timings and step counts."""
    methods = without_timings({"methods": results["methods"]})["methods"]
    return {m: {k: v for k, v in s.items() if k not in STEP_COUNTS} for m, s in methods.items()}


def same_numbers(a: dict, b: dict) -> bool:
    """Whether ``a`` and ``b`` agree on every method and every key both record."""
    a, b = method_numbers(a), method_numbers(b)
    if set(a) != set(b):
        return False
    return all(a[m][k] == b[m][k] for m in a for k in set(a[m]) & set(b[m]))


def bench_domain(domain: str, trees: dict[str, Path], work: Path, repeats: int,
                 extra: list[str]) -> dict:
    runs = {name: [] for name in trees}
    for r in range(repeats):
        order = list(trees) if r % 2 == 0 else list(reversed(trees))
        for name in order:
            runs[name].append(run_recipe(trees[name], domain, work / f"{domain}-{name}-{r}", extra))
    row = {"domain": domain, "repeats": repeats}
    for key in ("harness_s", "wall_s", "process_s"):
        for name in trees:
            row[f"{key}_{name}"] = round(statistics.median(x[key] for x in runs[name]), 3)
        row[f"x_{key}"] = round(row[f"{key}_baseline"] / row[f"{key}_tree"], 2)
    for name in trees:  # where the harness's time goes: each stage's median
        stages = runs[name][0]["results"]["stage_seconds"]
        row[f"stage_s_{name}"] = {k: round(statistics.median(
            x["results"]["stage_seconds"][k] for x in runs[name]), 3) for k in stages}
    last = {name: runs[name][-1]["results"] for name in trees}
    row["same_results"] = all(same_numbers(runs["baseline"][i]["results"], x["results"])
                              for i, x in enumerate(runs["tree"]))
    row["ours_mean_return"] = last["tree"]["methods"]["ours"]["mean_return"]
    row["steps_tree"] = {m: {k: s.get(k) for k in STEP_COUNTS}
                         for m, s in last["tree"]["methods"].items()}
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["nav2d", "cartpole"])
    parser.add_argument("--baseline", default=BASELINE,
                        help="the commit whose harness is the baseline (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true",
                        help="one trial of 2 episodes on 2 targets, one repeat")
    parser.add_argument("--note", default=None, help="a note on the machine's state")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    extra = ["--trials", "1", "--episodes", "2", "--bpr-model-episodes", "2",
             "--oracle-episodes", "1"] if args.quick else []
    repeats = 1 if args.quick else args.repeats
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        trees = {"baseline": tree_of(args.baseline, work / "baseline"), "tree": ROOT}
        rows = [bench_domain(d, trees, work, repeats, extra) for d in args.domains]
    result = benchmark_record(
        "main_job", argv, started=start, quote=True, quick=args.quick, threads=1,
        baseline=args.baseline,
        baseline_commit=subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", args.baseline], capture_output=True,
            text=True, check=True).stdout.strip(),
        torchrl=torchrl.__version__, note=args.note, rows=rows)
    write_benchmark(args.out, result)
    for row in rows:
        print(f"{row['domain']}: harness x{row['x_harness_s']} ({row['harness_s_baseline']} s -> "
              f"{row['harness_s_tree']} s), recipe x{row['x_wall_s']}, process "
              f"x{row['x_process_s']}, same results: {row['same_results']}")
    return result


if __name__ == "__main__":
    main()
