"""The GP belief update with the float32 variance factor (``GPConfig(factor_dtype="float32")``,
certified to 0.01 nat) against the exact float64 one, in one run.

    python benchmarks/gp_float32.py --out benchmarks/results/gp_float32.json

One update is the log-likelihood of B transitions under n = 4 source GPs and the Bayes step, as
in ``belief_update.py``. Each repeat times the exact model, the certified float32 one and the
uncertified one (``variance_tolerance=None``: the float32 solve alone) back to back (in
alternating order), on the next B transitions of a pool of 256, so that a noisy neighbour slows
all three alike; rows report the medians over the repeats, and ``speedup``, the median over the
repeats of exact / certified time (``speedup_of_medians``: the ratio of the medians). Over the
whole pool, ``max_abs_ll_error`` is the largest difference from the exact log-likelihoods,
``max_error_bound`` the largest certified bound; of the (transition, task) pairs,
``first_bound_over`` is the share whose first bound exceeded 0.01 nat, ``second_bound`` the
share the second bound (a second float32 solve) certified, ``recomputed_float64`` the share
recomputed exactly. ``factor_mib_per_task`` is what each model keeps per task for the variance
(after scoring the pool: with the float64 factors the certified mode rebuilt for it, of
``rebuilt_float64_factors`` tasks).

Domains: ``nav2d`` and ``lunarlander`` are random smooth tasks (``belief_update.gp_tasks``) at the
dims of those signals, x 4 -> y 1 and x 10 -> y 8, with the paper's hyperparameters (noise 0.1);
``nav2d_zoo`` is the committed nav2d library's tasks with their fitted hyperparameters
(standardised, noise ~5e-5 of an outputscale ~6, Student's t with df 4), conditioned on their
first N stored transitions, scoring task 1's last 256 stored ones (inside its conditioning set
at N = 2000): a badly conditioned kernel matrix, where no float32 variance can be certified and
the certified mode keeps the float64 factor alone.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import gpytorch
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from belief_update import bayes, gp_tasks, signal_for  # noqa: E402

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark  # noqa: E402
from torchrl_bpr.likelihoods import GPConfig, GPTransitionLikelihood  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FULL = dict(sizes=(500, 1000, 2000), batches=(1, 16), tasks=4, pool=256, repeats=200,
            budget_s=40.0, domains=("nav2d", "lunarlander", "nav2d_zoo"))
QUICK = dict(sizes=(60,), batches=(1, 3), tasks=2, pool=16, repeats=3, budget_s=5.0,
             domains=("nav2d", "lunarlander"))
DIMS = {"nav2d": (2, 2, 1), "lunarlander": (8, 2, 8)}
#: the speed-up asked of the certified float32 update at this N
TARGET = dict(N=2000, speedup=1.5)
TOLERANCE = GPConfig.variance_tolerance


def random_problem(name, n, N, pool):
    obs_dim, act_dim, y_dim = DIMS[name]
    tasks = gp_tasks(n, N, obs_dim, act_dim, y_dim)
    states = [{"train_x": x, "train_y": y, "outputscale": torch.ones(1, dtype=torch.float64),
               "lengthscale": torch.tensor([2.0], dtype=torch.float64),
               "noise": torch.tensor([0.1], dtype=torch.float64)} for x, y, _ in tasks]
    g = torch.Generator().manual_seed(1)
    x = torch.randn(pool, obs_dim + act_dim, generator=g, dtype=torch.float64)
    y = torch.sin(x @ tasks[0][2]) + 0.1 * torch.randn(pool, y_dim, generator=g,
                                                        dtype=torch.float64)
    return signal_for(obs_dim, act_dim, y_dim), states, GPConfig(), x, y


def zoo_problem(n, N, pool):
    from torchrl_bpr.library import PolicyLibrary

    lib = PolicyLibrary.load(ROOT / "zoo" / "nav2d")
    sig = lib.signal
    states = []
    for task in lib.tasks[:n]:
        x, y = sig.split(task.transitions[:N], dtype=torch.float64)
        states.append({**{k: v for k, v in task.model.items() if k not in ("train_x", "train_y")},
                       "train_x": x, "train_y": y})
    held = lib.tasks[1].transitions
    x, y = sig.split(held[held.shape[0] - pool:], dtype=torch.float64)
    return sig, states, lib.likelihood_config, x, y


def factor_mib(model) -> float:
    """MiB per task of what the model keeps for the variance (factors, probes and the float64
    factors rebuilt so far for the exact recomputation)."""
    return sum(model.factor_nbytes()) / model.num_tasks / 2**20


def bench(domain, N, cfg):
    n = cfg["tasks"]
    if domain == "nav2d_zoo":
        sig, states, config, x_pool, y_pool = zoo_problem(n, N, cfg["pool"])
    else:
        sig, states, config, x_pool, y_pool = random_problem(domain, n, N, cfg["pool"])
    settings = config.to_dict()
    models = {
        "exact": GPTransitionLikelihood(sig, states, config=config),
        "float32": GPTransitionLikelihood(sig, states, config=GPConfig.from_dict(
            {**settings, "factor_dtype": "float32"})),
        "float32_uncertified": GPTransitionLikelihood(sig, states, config=GPConfig.from_dict(
            {**settings, "factor_dtype": "float32", "variance_tolerance": None})),
    }
    ref = models["exact"].log_likelihood_xy(x_pool, y_pool)
    ll, bound = models["float32"].log_likelihood_and_error_bound_xy(x_pool, y_pool)
    first = models["float32_uncertified"].log_likelihood_and_error_bound_xy(x_pool, y_pool)[1]
    over = first > TOLERANCE
    quality = dict(
        max_abs_ll_error=(ll - ref).abs().max().item(),
        max_abs_ll_error_uncertified=(models["float32_uncertified"].log_likelihood_xy(
            x_pool, y_pool) - ref).abs().max().item(),
        max_error_bound=bound.max().item(),
        first_bound_over=over.double().mean().item(),
        second_bound=(over & (bound > 0)).double().mean().item(),
        recomputed_float64=(bound == 0).double().mean().item(),
        factor_mib_per_task={k: round(factor_mib(m), 2) for k, m in models.items()},
        rebuilt_float64_factors=len(models["float32"].rebuilt_float64_factors),
    )
    rows = []
    for B in cfg["batches"]:
        log_belief = torch.full((B, n), -math.log(n), dtype=torch.float64)
        starts = range(0, cfg["pool"] - B + 1, B)
        steps = {}
        for name, model in models.items():  # warm-up, and the B-row batches of the pool
            def step(model=model, k=0):
                return bayes(log_belief, model._log_likelihood_xy(x_pool[k: k + B],
                                                                  y_pool[k: k + B]))
            step()
            steps[name] = step
        times = {name: [] for name in models}
        t0 = time.perf_counter()
        order = list(steps)
        for r in range(cfg["repeats"]):
            k = starts[r % len(starts)]
            for name in order if r % 2 == 0 else order[::-1]:  # no method always goes first
                t = time.perf_counter()
                steps[name](k=k)
                times[name].append(time.perf_counter() - t)
            if time.perf_counter() - t0 > cfg["budget_s"]:
                break
        med = {name: 1e3 * statistics.median(ts) for name, ts in times.items()}

        def paired(name):  # the median of the repeats' own ratios: robust to a slow drift
            return statistics.median(e / t for e, t in zip(times["exact"], times[name]))
        row = dict(domain=domain, x_dim=sig.input_dim, y_dim=sig.target_dim, N=N, n=n, B=B,
                   df=config.df, repeats=len(times["exact"]), exact_ms=med["exact"],
                   float32_ms=med["float32"], float32_uncertified_ms=med["float32_uncertified"],
                   speedup=paired("float32"), speedup_uncertified=paired("float32_uncertified"),
                   speedup_of_medians=med["exact"] / med["float32"], **quality)
        kept = not any("L32_T" in g for g in models["float32"]._groups)
        if kept:  # every task kept the float64 factor alone: the target does not apply
            row["kept_float64"] = True
        elif N == TARGET["N"]:
            row["meets_target"] = row["speedup"] >= TARGET["speedup"]
        rows.append(row)
        print(f"{domain:>11} N={N:5d} B={B:3d}: exact {med['exact']:8.3f} ms, float32 "
              f"{med['float32']:8.3f} ms (x{row['speedup']:.2f}; uncertified "
              f"x{row['speedup_uncertified']:.2f}), error {quality['max_abs_ll_error']:.1e}, "
              f"first bound over {100 * quality['first_bound_over']:.0f}%, float64 "
              f"{100 * quality['recomputed_float64']:.0f}%", flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=None, help="timed updates per method and row")
    p.add_argument("--domains", nargs="+", choices=("nav2d", "lunarlander", "nav2d_zoo"),
                   default=None)
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="N, samples per task")
    p.add_argument("--note", default="", help="conditions of the run, shown on docs/performance.md")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(QUICK if args.quick else FULL)
    if args.repeats:
        cfg["repeats"] = args.repeats
    if args.domains:
        cfg["domains"] = tuple(args.domains)
    if args.sizes:
        cfg["sizes"] = tuple(args.sizes)
    t0, load_start = time.perf_counter(), os.getloadavg()
    rows = [r for d in cfg["domains"] for N in cfg["sizes"] for r in bench(d, N, cfg)]
    result = benchmark_record(
        "gp_float32", argv, started=t0, drop=("--note",),  # the note is shown on its own
        quick=args.quick, threads=args.threads, config=cfg,
        target=dict(TARGET, tolerance=TOLERANCE), gpytorch=gpytorch.__version__, note=args.note,
        # the 1-minute load average of the machine (other jobs share it) at the start and end
        load_average=[round(load_start[0], 2), round(os.getloadavg()[0], 2)], rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
