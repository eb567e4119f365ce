"""Scale-out: the recipes in this process against the same recipes with ``--ray`` on a local Ray
of ``--cpus`` CPUs, in one run: cartpole reuse and nav2d source training at a small budget.

    python benchmarks/scale_out.py --out benchmarks/results/scale_out.json

Each job runs in this process (``--threads`` torch threads), then on a fresh local Ray twice:
``cold`` is the first run after ``ray.init`` (its wall time includes starting the workers, each
importing torch and the package), ``warm`` a second run on the same Ray (the workers up, as for
every unit but the first few of a long run). The speed-up is in-process seconds / Ray seconds,
measured in this run; each row also says whether the Ray runs' results are the in-process ones
(``results.json`` less timings, the command and the executor record; for training, the
library's tensors too). ``unit_seconds`` sums the units' own wall times of each run: where they
grow on Ray, the units shared the cores (with each other, the driver and other jobs).

- ``reuse``: ``recipes/reuse.py`` on cartpole's committed library (``zoo/cartpole``) and the
  family's 6 near targets, ``--trials 10 --episodes 10 --bpr-model-episodes 20``: five units
  (the oracle's evaluation and runs, BPR's model and runs, ours, PR-DRL, OPS-DRL).
- ``train_sources``: ``recipes/train_sources.py`` on nav2d's 4 sources at 2000 frames each
  (64x64 networks, 300 samples): four training units, then the driver's sampling and fits.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import tempfile
import time
from pathlib import Path

import torch
import torchrl

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.experiments.results import without_timings

ROOT = Path(__file__).resolve().parents[1]
FULL = dict(
    reuse=["--domain", "cartpole", "--library", str(ROOT / "zoo" / "cartpole"), "--trials", "10",
           "--episodes", "10", "--bpr-model-episodes", "20", "--oracle-episodes", "5",
           "--no-plots", "--quiet"],
    train_sources=["--domain", "nav2d", "--frames", "2000", "--max-frames", "2000", "--samples",
                   "300", "--model-samples", "100", "--num-cells", "64", "64", "--eval-episodes",
                   "2", "--observation-model", "family", "--no-progress"],
)
QUICK = dict(
    reuse=["--domain", "cartpole", "--library", str(ROOT / "zoo" / "cartpole"), "--trials", "2",
           "--episodes", "2", "--bpr-model-episodes", "2", "--oracle-episodes", "1",
           "--no-plots", "--quiet"],
    train_sources=["--domain", "nav2d", "--frames", "400", "--max-frames", "400", "--samples",
                   "60", "--model-samples", "30", "--num-cells", "8", "--eval-episodes", "1",
                   "--observation-model", "family", "--tasks", "0", "1", "--no-progress"],
)


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_recipe_{name}",
                                                  ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module



def same_library(a: Path, b: Path) -> bool:
    from torchrl_bpr import PolicyLibrary

    left, right = PolicyLibrary.load(a), PolicyLibrary.load(b)
    if left.names != right.names:
        return False
    for x, y in zip(left.tasks, right.tasks):
        px, py = x.policy.state_dict(), y.policy.state_dict()
        if px.keys() != py.keys() or not all(torch.equal(px[k], py[k]) for k in px):
            return False
        if not (x.transitions == y.transitions).all():
            return False
        if not all(torch.equal(v, y.model[k]) for k, v in x.model.items() if torch.is_tensor(v)):
            return False
    return True


def run(job: str, args: list[str], out: Path, threads: int, ray: bool) -> float:
    recipe = load_recipe(job)
    flags = [*args, "--out", str(out), "--threads", str(threads)] + (["--ray"] if ray else [])
    t0 = time.perf_counter()
    recipe.main(flags)
    return time.perf_counter() - t0


def bench(job: str, args: list[str], tmp: Path, threads: int, cpus: int) -> dict:
    import ray

    where = {k: tmp / job / k / ("zoo/nav2d" if job == "train_sources" else "run")
             for k in ("in_process", "ray_cold", "ray_warm")}
    seconds = {"in_process": run(job, args, where["in_process"], threads, ray=False)}
    # a fresh local Ray per job: its cold run starts the workers
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    try:
        for kind in ("ray_cold", "ray_warm"):
            seconds[kind] = run(job, args, where[kind], threads, ray=True)
    finally:
        ray.shutdown()
    results = {k: json.loads((p / "results.json").read_text()) for k, p in where.items()}
    same = all(without_timings(results[k]) == without_timings(results["in_process"])
               for k in ("ray_cold", "ray_warm"))
    if job == "train_sources":
        same = same and all(same_library(where["in_process"], where[k])
                            for k in ("ray_cold", "ray_warm"))
    executor = results["ray_warm"]["config"]["executor"]
    row = dict(job=job, recipe=f"recipes/{job}.py", args=args,
               units=_units(job, results["in_process"]),
               seconds={k: round(v, 2) for k, v in seconds.items()},
               unit_seconds={k: round(_unit_seconds(job, r), 2) for k, r in results.items()},
               speedup_cold=round(seconds["in_process"] / seconds["ray_cold"], 2),
               speedup_warm=round(seconds["in_process"] / seconds["ray_warm"], 2),
               ray_cpus=executor["cpus"], ray_workers=executor["workers"],
               retried=executor["retried"], same_results=same)
    print(f"{job}: in-process {seconds['in_process']:.1f}s, Ray cold {seconds['ray_cold']:.1f}s "
          f"(x{row['speedup_cold']:.2f}), warm {seconds['ray_warm']:.1f}s "
          f"(x{row['speedup_warm']:.2f}); same results: {same}", flush=True)
    return row


def _unit_seconds(job: str, results: dict) -> float:
    """The units' own wall seconds, summed: a unit slower on Ray than in one process shares its
    core (with the other workers, the driver, the machine's other jobs)."""
    if job == "train_sources":
        return sum(s["total_wall_seconds"] for s in results["sources"])
    return sum(results["stage_seconds"].values())


def _units(job: str, results: dict) -> int:
    if job == "train_sources":
        return len(results["sources"])
    methods = results["config"]["methods"]
    return len(methods) + (0 if "oracle" in methods else 1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1, help="torch threads, in process and per unit")
    p.add_argument("--cpus", type=int, default=2, help="the local Ray's CPUs")
    p.add_argument("--jobs", nargs="+", default=["reuse", "train_sources"],
                   choices=["reuse", "train_sources"])
    p.add_argument("--note", default="", help="recorded with the results (e.g. the load)")
    args = p.parse_args(argv)
    import ray

    torch.set_num_threads(args.threads)
    cfg = QUICK if args.quick else FULL
    if ray.is_initialized():
        raise SystemExit("the benchmark starts its own local Ray: call it without one")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench(job, cfg[job], Path(tmp), args.threads, args.cpus) for job in args.jobs]
    result = benchmark_record(
        "scale_out", argv, started=t0, drop=("--note",),  # the note is recorded on its own
        quick=args.quick, threads=args.threads, cpus=args.cpus, torchrl=torchrl.__version__,
        ray=ray.__version__, note=args.note, rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
