"""Write ``docs/performance.md`` from the benchmark JSON files in ``benchmarks/results/`` (and the
measured block of ``docs/scale_out.md``, between its two ``scale-out numbers`` comments).

    python docs/make_performance.py            # rewrite docs/performance.md
    python docs/make_performance.py --check    # exit 1 if the page is out of date

Each benchmark times our components against their peers in the same process and writes JSON;
this page only formats those files, next to the command that made each.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
RESULTS = DOCS.parent / "benchmarks" / "results"
PAGE = DOCS / "performance.md"
SCALE_OUT_PAGE = DOCS / "scale_out.md"
SCALE_OUT_BEGIN = "<!-- scale-out numbers: written by python docs/make_performance.py -->"
SCALE_OUT_END = "<!-- end of the scale-out numbers -->"
SCALE_OUT_COMMAND = "python benchmarks/scale_out.py --out benchmarks/results/scale_out.json"


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _header(d: dict) -> list[str]:
    return [f"`{d['command']}` ({d['wall_seconds']:.0f} s, torch {d['torch']}, "
            f"{d.get('threads', 1)} thread(s), shared 2-core CPU machine)", ""]


BELIEF_UPDATE_FILES = {
    "belief_update": "python benchmarks/belief_update.py --out benchmarks/results/belief_update.json",
    "belief_update_fast_gp": "python benchmarks/belief_update.py --skip-mlp --gp-domains "
    "lunarlander_env lunarlander --out benchmarks/results/belief_update_fast_gp.json",
    "belief_update_mlp": "python benchmarks/belief_update.py --skip-gp --mlp-widths 256 128 "
    "--out benchmarks/results/belief_update_mlp.json",
    "belief_update_mlp_student_t": "python benchmarks/belief_update.py --skip-gp --mlp-widths "
    "128 --mlp-df 1 --out benchmarks/results/belief_update_mlp_student_t.json",
}


def belief_update(name: str, d: dict | None) -> list[str]:
    title = {"belief_update": "all models and peers",
             "belief_update_fast_gp": "the GP fast mode, on LunarLander data and on random data",
             "belief_update_mlp": "MLP models at the MuJoCo dims, beside the env step",
             "belief_update_mlp_student_t": "MLP models with Student's t noise (df 1, the "
                                            "Humanoid library's), beside the env step"}
    lines = [f"## Belief update ({title[name]}): log-likelihood under all n source models + "
             "Bayes step", ""]
    if d is None:
        return lines + [f"Not run yet: `{BELIEF_UPDATE_FILES[name]}`.", ""]
    lines += _header(d) + [
        "Median milliseconds per update; `x` is the ratio to ours (exact) measured in the same "
        "run; `error` the largest absolute log-likelihood difference (nats) from the float64 "
        "closed form. `ours_rank_<r>` is the fast GP mode (`variance_rank=r`, certified to "
        "0.01 nat): `bound` is the largest error it certified, `recomputed` the share of "
        "(transition, task) pairs whose bound exceeded 0.01 nat and were recomputed exactly, "
        "`ranks` the rank of each task group (`None`: kept exact).", ""]
    if d.get("note"):
        lines += [d["note"], ""]
    if "env_step" in d:
        e = d["env_step"]
        domains = [k[: -len("_torchrl_env_step_ms")] for k in e if k.endswith("_torchrl_env_step_ms")]
        steps = "; ".join(f"{dom} {e[dom + '_torchrl_env_step_ms']:.3f} ms as a torchrl env, "
                          f"{e[dom + '_gymnasium_step_ms']:.3f} ms in raw gymnasium"
                          for dom in domains)
        lines += [f"One env step (random actions) in the same run: {steps}.", ""]
        lines += _mlp_share_of_env_step(d)
    lines += ["| model | domain (x, y dims) | N | n | B | method | ms | x ours | error | bound "
              "| recomputed | ranks |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        dims = f"{r['domain']} ({r['x_dim']}, {r['y_dim']})"
        if r["model"] == "mlp":
            dims += f", {_cells(r)}" if r.get("num_cells") else ""
        if "median_ms" not in r:
            lines.append(f"| {r['model']} | {dims} | {r.get('N', '')} | {r['n']} | {r['B']} | "
                         f"{r['method']} | skipped: {r['skipped']} | | | | | |")
            continue
        fast = (f"{r['max_error_bound']:.1e} | {100 * r['recomputed_fraction']:.0f}% | "
                f"{', '.join(str(k) for k in r['ranks'])}" if "max_error_bound" in r else " | |")
        lines.append(f"| {r['model']} | {dims} | {r.get('N', '')} | {r['n']} | {r['B']} | "
                     f"{r['method']} | {r['median_ms']:.3f} | {r['ratio_vs_ours']:.1f} | "
                     f"{r['max_abs_ll_error']:.1e} | {fast} |")
    return lines + [""]


def _mlp_share_of_env_step(d: dict) -> list[str]:
    """The measure asked for: ours' MLP update at the paper's Humanoid signal, n = 4, per env step."""
    step = d["env_step"].get("humanoid_torchrl_env_step_ms")
    rows = [r for r in d["rows"] if r["model"] == "mlp" and r["domain"] == "humanoid_sar"
            and r["n"] == 4 and r["method"] == "ours" and "median_ms" in r]
    if step is None or not rows:
        return []
    shares = "; ".join(f"{_cells(r) + ', ' if 'num_cells' in r else ''}B = {r['B']}: {r['median_ms']:.3f} ms per update, "
                       f"{100 * r['median_ms'] / r['B'] / step:.1f}% of a step per env"
                       for r in rows)
    return [f"MLP update with 4 source models at the paper's Humanoid signal (s, a, r) against "
            f"one torchrl Humanoid step ({step:.3f} ms): {shares}.", ""]


def _cells(row: dict) -> str:
    """The hidden layers of an MLP row ("hidden 256x256"); older rows did not record them."""
    cells = row.get("num_cells")
    return f"hidden {'x'.join(map(str, cells))}" if cells else ""


GP_FLOAT32_COMMAND = ("python benchmarks/gp_float32.py --threads 1 "
                      "--out benchmarks/results/gp_float32.json")


def gp_float32(d: dict | None) -> list[str]:
    """The GP update with the float32 variance factor, certified, against the exact one."""
    lines = ["## GP belief update with the float32 variance factor "
             "(`GPConfig(factor_dtype=\"float32\")`), certified to 0.01 nat", ""]
    if d is None:
        return lines + [f"Not run yet: `{GP_FLOAT32_COMMAND}`.", ""]
    target = d["target"]
    lines += _header(d) + [
        "One update: the log-likelihood of B transitions under n source GPs and the Bayes step. "
        "Each repeat times the exact (float64) model, the certified float32 one and the "
        "uncertified one (`variance_tolerance=None`) back to back, in alternating order; "
        "median times over the repeats, and `x` the median over the repeats of exact / "
        "certified time (the speed-up, measured in this run; uncertified in parentheses). "
        "`error`: the largest log-likelihood difference (nats) from the exact "
        "model over 256 transitions and all tasks, `bound` the largest certified bound; of the "
        "(transition, task) pairs, `first over` is the share whose first float32 bound "
        "exceeded 0.01 nat, `second` the share a second float32 solve then certified, "
        "`float64` the share recomputed exactly. `MiB` per task kept for the variance: exact / "
        "certified (the float32 factor and its probes, and any float64 factor rebuilt for an exact "
        "recomputation) / uncertified. `float64 kept`: every "
        "task's float32 bound failed on its own samples, so the certified model keeps the "
        "float64 factor alone (the target does not apply).", ""]
    if d.get("note"):
        lines += [d["note"], ""]
    if "load_average" in d:
        start, end = d["load_average"]
        lines += [f"Load average of the 2-core machine at the start and end of the run: "
                  f"{start:.1f}, {end:.1f} (the benchmark itself holds one core).", ""]
    at = [r for r in d["rows"] if "meets_target" in r]
    if at:
        verdicts = "; ".join(f"{r['domain']} B = {r['B']}: x{r['speedup']:.2f} "
                             f"{'met' if r['meets_target'] else 'missed'}" for r in at)
        lines += [f"Target, at least {target['speedup']}x the exact update at N = "
                  f"{target['N']}, certified to {target['tolerance']} nat: {verdicts}.", ""]
    lines += ["| domain (x, y dims) | N | B | exact ms | float32 ms | x (uncertified) | error | "
              "bound | first over | second | float64 | MiB | target |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        mib = r["factor_mib_per_task"]
        verdict = ("float64 kept" if r.get("kept_float64") else "" if "meets_target" not in r
                   else "met" if r["meets_target"] else "missed")
        lines.append(
            f"| {r['domain']} ({r['x_dim']}, {r['y_dim']}) | {r['N']} | {r['B']} | "
            f"{r['exact_ms']:.3f} | {r['float32_ms']:.3f} | {r['speedup']:.2f} "
            f"({r['speedup_uncertified']:.2f}) | {r['max_abs_ll_error']:.1e} | "
            f"{r['max_error_bound']:.1e} | {100 * r['first_bound_over']:.0f}% | "
            f"{100 * r['second_bound']:.0f}% | {100 * r['recomputed_float64']:.0f}% | "
            f"{mib['exact']:.1f} / {mib['float32']:.1f} / {mib['float32_uncertified']:.1f} | "
            f"{verdict} |")
    return lines + [""]


REUSE_METHODS = {
    "fixed_policy": "the env driven by one source policy in a torchrl `Collector` (the baseline)",
    "reuse": "the same env with `BeliefTransform` (`carry_over=True`) + `BPRActorSelector` over "
             "the n source tasks, in the `Collector`: the transform design",
    "reuse_fast": "the same method (\"ours\") in the harness's episode loop with its raw-tensor "
                  "step (`play_episodes(fast=True)`: the transform's update and the chosen "
                  "policies' actions on tensors, bit for bit the `Collector` loop's), on "
                  "`make_batched_env` of B copies of the target, recording the policy indices "
                  "and beliefs",
    "reuse_no_math": "the `reuse` loop with the transform's likelihood and Bayes step removed "
                     "(the belief stays the prior): the transform design's plumbing alone",
}


def reuse_loop(d: dict | None) -> list[str]:
    lines = ["## Reuse loop: env steps per second, against a plain rollout", ""]
    if d is None:
        return lines + ["Not run yet: `python benchmarks/reuse_loop.py --out "
                        "benchmarks/results/reuse_loop.json`.", ""]
    rows = d["rows"]
    n = rows[0]["n"] if rows else ""
    lines += _header(d)
    lines += [f"- `{m}`: {text}." for m, text in REUSE_METHODS.items()
              if any(r["method"] == m for r in rows)]
    clock = {"thread": "the thread's CPU clock (`time.thread_time`: the time spent waiting for "
                       "a core on the loaded machine does not count)",
             "wall": "wall time"}.get(d.get("clock", "wall"), d.get("clock"))
    load = (f" The machine was loaded (load average {d['load_average'][0]:.1f} on "
            f"{d['cpus']} cores at the end of the run): read medians." if "load_average" in d
            else "")
    lines += ["", f"n = {n} source tasks. `x fixed` is the row's steps/s over the fixed-policy "
              f"rollout's, the median of {d['config']['repeats']} runs of each loop "
              f"interleaved in one process (their order rotated), timed by {clock}.{load} "
              "Per-step breakdown in ms from one instrumented run of each loop.", "",
              "| domain | B | method | model | steps/s | x fixed | target | env step | belief "
              "update (likelihood) | policy (source policy) | other |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b = r["breakdown_ms"]
        belief = (f"{b['belief_update']:.3f} ({b['likelihood']:.3f})" if "belief_update" in b
                  else "")
        policy = (f"{b['policy']:.3f} ({b['source_policy']:.3f})" if "source_policy" in b
                  else f"{b['policy']:.3f}")
        ratio = f"{r['ratio_vs_fixed']:.2f}" if "ratio_vs_fixed" in r else ""
        target = (f"{_target(r):.1f} {'met' if r['ratio_vs_fixed'] >= _target(r) else 'missed'}"
                  if "ratio_vs_fixed" in r and r["method"] != "reuse_no_math" else "")
        lines.append(f"| {r['domain']} | {r['B']} | {r['method']} | {r['model'] or ''} | "
                     f"{r['steps_per_s']:.0f} | {ratio} | {target} | {b['env_step']:.3f} | "
                     f"{belief} | {policy} | {b['other']:.3f} |")
    return lines + [""] + _reuse_targets(rows)


def _target(row: dict) -> float:
    return row.get("target_ratio", 0.8)


def _reuse_targets(rows: list[dict]) -> list[str]:
    """Each target met or missed by the transform and the fast path, and the design's ceiling."""
    by = {(r["domain"], r["B"], r["method"], r["model"]): r for r in rows}
    if not any(m == "reuse_fast" for (_, _, m, _) in by):
        return []
    domains = list(dict.fromkeys(r["domain"] for r in rows))
    cases = sorted({(r["domain"], r["B"], r["model"]) for r in rows
                    if r["method"] in ("reuse", "reuse_fast")},
                   key=lambda c: (domains.index(c[0]), c[1], c[2]))
    lines = ["Targets (x fixed >= 0.8 at B = 1, >= 0.9 for a batch); each cell is the median "
             "ratio, the range of the runs' ratios (each run against the fixed-policy run of "
             "the same repeat) and whether the median meets the target:", "",
             "| domain | B | model | target | transform (`reuse`) | fast path (`reuse_fast`) |",
             "|---|---|---|---|---|---|"]
    met = {"reuse": 0, "reuse_fast": 0}
    for domain, B, model in cases:
        cells = []
        for method in ("reuse", "reuse_fast"):
            r = by.get((domain, B, method, model))
            if r is None:
                cells.append("")
                continue
            ok = r["ratio_vs_fixed"] >= _target(r)
            met[method] += ok
            spread = (f" ({_span(r['ratio_vs_fixed_runs'])})" if r.get("ratio_vs_fixed_runs")
                      else "")
            cells.append(f"{r['ratio_vs_fixed']:.2f}{spread} {'met' if ok else 'missed'}")
        target = _target(by.get((domain, B, "reuse", model)) or by[domain, B, "reuse_fast", model])
        lines.append(f"| {domain} | {B} | {model} | {target:.1f} | {cells[0]} | {cells[1]} |")
    lines += ["", f"The transform meets {met['reuse']} of {len(cases)} targets, the fast path "
              f"{met['reuse_fast']} of {len(cases)}."]
    missed = [by[c[0], c[1], "reuse_fast", c[2]] for c in cases
              if (c[0], c[1], "reuse_fast", c[2]) in by
              and by[c[0], c[1], "reuse_fast", c[2]]["ratio_vs_fixed"]
              < _target(by[c[0], c[1], "reuse_fast", c[2]])]
    if missed:
        lines[-1] += (" Where the fast path misses, its likelihood call against its whole "
                      "step and the fixed-policy step (instrumented runs, ms a frame): " + "; ".join(
                          f"{r['domain']} B = {r['B']} {r['model']}: likelihood "
                          f"{r['breakdown_ms']['likelihood']:.3f} of "
                          f"{r['breakdown_ms']['total']:.3f}, fixed-policy step "
                          f"{by[r['domain'], r['B'], 'fixed_policy', None]['breakdown_ms']['total']:.3f}"
                          for r in missed) + ".")
    ceiling = [r for r in rows if r["method"] == "reuse_no_math"]
    if ceiling:
        batches = sorted({r["B"] for r in ceiling})

        def best(method):
            return ", ".join(
                f"{max(r['ratio_vs_fixed'] for r in rows if r['method'] == method and r['B'] == B):.2f}"
                f" at B = {B}" for B in batches)

        per_b = "; ".join(
            f"B = {B}: {_span([r['ratio_vs_fixed'] for r in ceiling if r['B'] == B])}"
            for B in batches)
        low = [r for r in ceiling if r["ratio_vs_fixed"] < _target(r)]
        verdict = (
            "That ceiling is itself below the target at " + ", ".join(
                f"{r['domain']} B = {r['B']}" for r in low) + ": there no model, however cheap, "
            "lets the transform meet it." if low else
            "That ceiling is at or above every target: what the transform misses them by is the "
            "cost of the models inside a `Collector` step, on top of the `Collector`'s and the "
            "torchrl env's own per-step work, which the fast path does not pay.")
        lines += ["", "The measured ceiling of the transform design: with no likelihood and no "
                  "Bayes step at all (`reuse_no_math`), the `Collector` loop with the transform "
                  f"and the selector ran at {per_b} times the fixed-policy rollout's steps/s "
                  "(the selector runs its source policies as plain functions, the baseline its "
                  f"policy module). With its models the transform reached at best {best('reuse')}; "
                  f"the fast path, with the same models, {best('reuse_fast')}. {verdict}"]
    return lines + [""]


def _span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.2f}" if f"{lo:.2f}" == f"{hi:.2f}" else f"{lo:.2f}-{hi:.2f}"


TD3_FILES = {
    "td3_throughput": ("Pendulum and Ant, one seed",
                       "python benchmarks/td3_throughput.py --out benchmarks/results/td3_throughput.json"),
    "td3_throughput_pendulum_seeds": (
        "Pendulum, two seeds, with stable-baselines3",
        "python benchmarks/td3_throughput.py --seeds 0 1 --envs Pendulum-v1 "
        "--out benchmarks/results/td3_throughput_pendulum_seeds.json"),
    "td3_throughput_plain_pendulum": (
        "Pendulum, three seeds, `TD3Config(update=\"plain\")` against stable-baselines3",
        "python benchmarks/td3_throughput.py --envs Pendulum-v1 --seeds 0 1 2 --frames 10000 "
        "--methods ours_plain sb3 "
        "--out benchmarks/results/td3_throughput_plain_pendulum.json"),
    "td3_throughput_plain_ant": (
        "Ant-v5, three seeds, `TD3Config(update=\"plain\")` against stable-baselines3",
        "python benchmarks/td3_throughput.py --envs Ant-v5 --seeds 0 1 2 --frames 10000 "
        "--methods ours_plain sb3 "
        "--out benchmarks/results/td3_throughput_plain_ant.json"),
}


def td3(name: str, d: dict | None) -> list[str]:
    title, command = TD3_FILES[name]
    lines = [f"## TD3 source trainer ({title}): frames per second and the return reached", ""]
    if d is None:
        return lines + [f"Not run yet: `{command}`.", ""]
    # each row's speed-up is against ours, or against ours_plain where ours did not run
    ref = "ours" if any("ours_speedup" in r for r in d["rows"]) else "ours_plain"
    lines += _header(d) + [f"| env | method | seed | frames | frames/s | x {ref} | eval return |",
                           "|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        if "fps" not in r:
            lines.append(f"| {r['env']} | {r['method']} | | | skipped: {r.get('skipped', '')} | | |")
            continue
        lines.append(f"| {r['env']} | {r['method']} | {r['seed']} | {r['frames']} | {r['fps']:.1f} "
                     f"| {r[ref + '_speedup']:.2f} | {r['eval_return']:.1f} |")
    versus = [r for r in d["rows"] if r["method"] == "sb3" and "ours_plain_speedup" in r]
    if versus:
        speedups = sorted(r["ours_plain_speedup"] for r in versus)
        median = speedups[len(speedups) // 2]
        returns = {m: [r["eval_return"] for r in d["rows"] if r["method"] == m and "fps" in r]
                   for m in ("ours_plain", "sb3")}
        spread = "; ".join(f"{m} {min(v):.1f} to {max(v):.1f}" for m, v in returns.items() if v)
        lines += ["", "Target: the plain update's frames/s at least 1.2x stable-baselines3's at "
                  "equal returns: per seed " + ", ".join(
                      f"x{r['ours_plain_speedup']:.2f}" for r in versus)
                  + f", median x{median:.2f}, **{'met' if median >= 1.2 else 'missed'}**; the "
                  f"eval returns over the seeds: {spread}. The plain update is the trainer's "
                  "default (`TD3Config.update`); the built-in TD3 families pin `\"torchrl\"` "
                  "(`SourceTraining.td3_update`), the step their recorded sources were trained "
                  "with, so that their commands rebuild them bit for bit."]
    curves = [r for r in d["rows"] if r.get("learning_curve")]
    if curves:
        bins = len(curves[0]["learning_curve"])
        span = curves[0]["frames"] // bins
        lines += ["", f"Learning curves: the mean return of the training episodes (exploration "
                  f"noise on) that ended in each {span}-frame span of the run (the first "
                  f"{d['config']['init_random_frames']} frames are random actions).", "",
                  "| method | seed | " + " | ".join(
                      f"to {span * (i + 1)}" for i in range(bins)) + " |",
                  "|---|---|" + "---|" * bins]
        for r in sorted(curves, key=lambda r: (r["method"], r["seed"])):
            cells = " | ".join("" if v is None else f"{v:.1f}" for v in r["learning_curve"])
            lines.append(f"| {r['method']} | {r['seed']} | {cells} |")
    return lines + [""]


TD3_PROFILE_COMMAND = ("python benchmarks/td3_step_profile.py "
                       "--out benchmarks/results/td3_step_profile.json")


def td3_profile(d: dict | None) -> list[str]:
    lines = ["## TD3 source trainer: where a training frame's time goes, against stable-baselines3",
             ""]
    if d is None:
        return lines + [f"Not run yet: `{TD3_PROFILE_COMMAND}`.", ""]
    lines += _header(d)
    rows, ratio = d["rows"], d.get("ours_over_sb3_time", {})
    if "skipped" in rows["sb3"]:
        lines += [f"stable-baselines3: {rows['sb3']['skipped']}.", ""]
    stages = (("collect_ms_per_frame", "collection, per frame"),
              ("sample_ms_per_update", "replay sampling, per update"),
              ("update_ms", "gradient step"), ("frame_ms_estimate", "one training frame (sum)"))
    plain, plain_ratio = rows.get("ours_plain"), d.get("ours_plain_over_sb3_time", {})
    lines += [f"{d['env']}, ms (medians). The ratio columns are a trainer's time over "
              "stable-baselines3's (above 1: slower). `plain` is `TD3Config(update=\"plain\")`, "
              "the same gradient step in plain torch (same collector and buffer).", "",
              "| stage | ours | stable-baselines3 | ours / sb3 |"
              + (" ours, plain | plain / sb3 |" if plain else ""),
              "|---|---|---|---|" + ("---|---|" if plain else "")]
    for key, label in stages:
        sb3 = rows["sb3"].get(key)
        line = (f"| {label} | {rows['ours'][key]:.3f} | "
                f"{'' if sb3 is None else f'{sb3:.3f}'} | "
                f"{'' if key not in ratio else f'{ratio[key]:.2f}'} |")
        if plain:
            line += (f" {plain[key]:.3f} | "
                     f"{'' if key not in plain_ratio else f'{plain_ratio[key]:.2f}'} |")
        lines.append(line)
    if plain and "update_ms" in plain_ratio:
        met = plain_ratio["update_ms"] <= 1 / 1.2
        lines += ["", f"Target: the plain gradient step at least 1.2x stable-baselines3's speed "
                      f"(time ratio <= {1 / 1.2:.2f}): {plain_ratio['update_ms']:.2f}, "
                      f"**{'met' if met else 'missed'}**."]
    lines += ["", "Ours' gradient step by stage (ms per update; the actor stages run every "
              "second update):", "", "| stage | ms |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in rows["ours"]["update_stages_ms"].items()]
    lines += ["", "Top operators of ours' gradient steps (`torch.profiler`, self CPU time):", "",
              "| operator | ms per update | calls per update |", "|---|---|---|"]
    lines += [f"| `{t['op']}` | {t['self_cpu_ms_per_update']:.3f} | {t['calls_per_update']:g} |"
              for t in rows["ours"]["profile_top_ops"][:10]]
    return lines + [""]


def reuse_compaction(d: dict | None) -> list[str]:
    """The reuse harness with and without finished runs leaving the batch."""
    if d is None:
        return []
    lines = ["## Reuse harness: finished runs leave the batch", ""] + _header(d) + [
        "`torchrl_bpr.rollout.play_episodes` (the loop of `reuse_experiment`, "
        "`evaluate_policies` and the continual agent) steps only the sub-envs whose K episodes "
        "are not over. The policies and the observation model still see every row of the "
        "batch, the finished ones frozen: their float results for a row depend on the batch "
        "size (1-ulp changes), and this keeps every number of results.json bit for bit that of "
        "the full-batch loop (`compact=False`; `tests/test_compaction.py`). Both loops on the "
        "main job's settings in one run (the target of 4x on nav2d; noisy: other jobs shared "
        "the machine):", "",
        "| domain | B | full-batch s | compacted s | x | ours executed / recorded steps, full "
        "| compacted | same results |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in d["rows"]:
        full, comp = row["steps_full"]["ours"], row["steps_compact"]["ours"]
        lines.append(
            f"| {row['domain']} | {row['B']} | {row['seconds_full']['total']:.1f} | "
            f"{row['seconds_compact']['total']:.1f} | {row['speedup']['total']:.2f} | "
            f"{full['executed_steps']} / {full['recorded_steps']} | "
            f"{comp['executed_steps']} / {comp['recorded_steps']} | "
            f"{'yes' if row.get('same_results') else 'no'} |")
    return lines + [""]


MAIN_JOB_TARGET = 4.0


def main_job(d: dict | None) -> list[str]:
    """``recipes/reuse.py`` from this tree against the harness of a baseline commit."""
    if d is None:
        return []
    lines = ["## Main job: `recipes/reuse.py` against the harness before compaction", ""] + \
        _header(d) + ([d["note"], ""] if d.get("note") else []) + [
        f"Each domain's `recipes/reuse.py --no-plots --threads 1` (10 trials of K = 10 episodes, "
        f"the committed `zoo/` library) as a subprocess from this tree and from commit "
        f"`{d['baseline_commit'][:7]}` (the harness before finished runs left the batch: "
        f"full-batch `Collector` episodes), {d['rows'][0]['repeats']} runs of each, "
        "interleaved; medians. `harness` is the sum of results.json's `stage_seconds` (the "
        "oracle's evaluation, BPR's performance model and every method's episodes), `recipe` "
        "its `wall_seconds` (loading too), `process` the subprocess's wall time (Python's "
        "start and imports too). `same results`: every method's numbers in the two "
        "results.json files are equal (timings and step counts aside).", "",
        "| domain | harness s, baseline | this tree | x | target | recipe x | process x "
        "| executed = recorded steps | same results |",
        "|---|---|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        steps = all(s["executed_steps"] == s["recorded_steps"] for s in r["steps_tree"].values())
        met = "met" if r["x_harness_s"] >= MAIN_JOB_TARGET else "missed"
        lines.append(
            f"| {r['domain']} | {r['harness_s_baseline']:.2f} | {r['harness_s_tree']:.2f} | "
            f"{r['x_harness_s']:.2f} | {MAIN_JOB_TARGET:g} {met} | {r['x_wall_s']:.2f} | "
            f"{r['x_process_s']:.2f} | {'yes' if steps else 'no'} | "
            f"{'yes' if r['same_results'] else 'no'} |")
    rows = [r for r in d["rows"] if "stage_s_tree" in r]
    if rows:
        stages = list(rows[0]["stage_s_tree"])
        lines += ["", "Where this tree's harness time goes (each stage's median, seconds), and "
                  f"what {MAIN_JOB_TARGET:g}x would leave for the `ours` episodes once the "
                  "other stages are paid:", "",
                  "| domain | " + " | ".join(f"`{k}`" for k in stages)
                  + f" | {MAIN_JOB_TARGET:g}x needs a harness of | left for `ours` |",
                  "|---|" + "---|" * (len(stages) + 2)]
        for r in rows:
            st = r["stage_s_tree"]
            need = r["harness_s_baseline"] / MAIN_JOB_TARGET
            left = need - sum(v for k, v in st.items() if k != "ours")
            lines.append(f"| {r['domain']} | " + " | ".join(f"{st[k]:.2f}" for k in stages)
                         + f" | {need:.2f} | {left:.2f} |")
        for r in rows:
            st = r["stage_s_tree"]
            if "oracle" not in st:
                continue
            need = r["harness_s_baseline"] / MAIN_JOB_TARGET
            floor = sum(v for k, v in st.items() if k != "ours") + st["oracle"]
            if floor > need:
                lines += ["", f"On {r['domain']}, even `ours` episodes that cost no more than the "
                          f"oracle's ({st['oracle']:.2f} s: the same envs and steps, one fixed "
                          "source policy per run, no observation model) would give a harness of "
                          f"{floor:.2f} s, above the {need:.2f} s of {MAIN_JOB_TARGET:g}x: the "
                          "other stages, as they run now, already hold it below the target."]
    return lines + [""]


def scale_out_table(d: dict | None) -> list[str]:
    """The scale-out benchmark's rows: in-process against Ray, cold and warm."""
    if d is None:
        return [f"Not run yet: `{SCALE_OUT_COMMAND}`.", ""]
    lines = _header(d) + ([d["note"], ""] if d.get("note") else []) + [
        "| job | units | in-process s | Ray cold s | x | Ray warm s | x | units' own s, "
        "in-process / Ray warm | same results |",
        "|---|---|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        s, u = r["seconds"], r["unit_seconds"]
        lines.append(
            f"| `{r['recipe']}` | {r['units']} | {s['in_process']:.1f} | {s['ray_cold']:.1f} | "
            f"{r['speedup_cold']:.2f} | {s['ray_warm']:.1f} | {r['speedup_warm']:.2f} | "
            f"{u['in_process']:.1f} / {u['ray_warm']:.1f} | "
            f"{'yes' if r['same_results'] else 'no'} |")
    return lines + [""]


def scale_out(d: dict | None) -> list[str]:
    """The recipes' units in one process against a local Ray of 2 CPUs."""
    if d is None:
        return []
    return ["## Scale-out: the recipes' units on a local Ray", "",
            f"`{SCALE_OUT_COMMAND}`: cartpole reuse and nav2d source training in one process, "
            f"then with `--ray` on a local Ray of {d['cpus']} CPUs (`docs/scale_out.md`); `x` is "
            "in-process seconds over Ray seconds, measured in the same run; `cold` includes "
            "starting the workers.", ""] + scale_out_table(d)


def scale_out_page(text: str) -> str:
    """``docs/scale_out.md`` with its measured block written from the benchmark's JSON."""
    head, rest = text.split(SCALE_OUT_BEGIN, 1)
    _, tail = rest.split(SCALE_OUT_END, 1)
    block = "\n".join(scale_out_table(_load("scale_out"))).rstrip()
    return f"{head}{SCALE_OUT_BEGIN}\n\n{block}\n\n{SCALE_OUT_END}{tail}"


def page() -> str:
    lines = ["# Performance", "",
             "Generated by `python docs/make_performance.py` from `benchmarks/results/*.json`; "
             "do not edit by hand. Timings are medians on a shared, noisy 2-core machine: read "
             "the ratios (measured in the same process), not the absolute values.", ""]
    for name in BELIEF_UPDATE_FILES:
        lines += belief_update(name, _load(name))
    lines += gp_float32(_load("gp_float32"))
    lines += reuse_loop(_load("reuse_loop"))
    lines += main_job(_load("main_job"))
    lines += reuse_compaction(_load("reuse_compaction"))
    lines += scale_out(_load("scale_out"))
    for name in TD3_FILES:
        lines += td3(name, _load(name))
    lines += td3_profile(_load("td3_step_profile"))
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    text = page()
    scale = SCALE_OUT_PAGE.read_text()
    if args.check:
        if not PAGE.exists() or PAGE.read_text() != text or scale_out_page(scale) != scale:
            print("docs/performance.md or the numbers of docs/scale_out.md are out of date: "
                  "run python docs/make_performance.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    SCALE_OUT_PAGE.write_text(scale_out_page(scale))
    return 0


if __name__ == "__main__":
    sys.exit(main())
