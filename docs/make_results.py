"""Write ``docs/results.md`` from the ``results.json`` files under ``docs/results/``.

    python docs/make_results.py            # rewrite docs/results.md
    python docs/make_results.py --check    # exit 1 if docs/results.md is out of date

Every number on the page comes from a ``results.json`` written by a recipe; the page prints the
recipe's command beside each table. To refresh a domain: run the command, copy its output folder
to ``docs/results/<recipe>-<domain>/`` and rerun this script.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

import torch

from torchrl_bpr.experiments.results import METHOD_NAMES, display_name, recorded_belief
from torchrl_bpr.experiments.results import TABLE_ORDER as REUSE_ORDER
from torchrl_bpr.presets import BUILTIN_NAMES

DOCS = Path(__file__).resolve().parent
RESULTS = DOCS / "results"
PAGE = DOCS / "results.md"


def error(run: dict, summary: dict, *, final: bool = False) -> dict:
    """A method's standard error and what it is over (``stderr_over``), old files included.

    A file written before ``stderr_over`` counted every (target, trial) run, copies included.
    Its stored numbers tell whether each target's trials had equal mean returns: the sum of
    squares over the runs (from ``stderr``) then equals that between the targets (from
    ``per_target_mean``). Where they do, the error and the bootstrap interval are recomputed
    over the targets' means, as ``summarise_returns`` does (``"inferred": True``).
    ``final``: the continual harness's episode-K numbers (``final_stderr``, ``per_target_final``).
    Returns ``stderr``, ``over`` (``"targets"`` or ``"runs"``), ``inferred`` and ``ci95``.
    """
    stderr = summary["final_stderr" if final else "stderr"]
    means = summary.get("per_target_final" if final else "per_target_mean")
    out = {"stderr": stderr, "over": summary.get("stderr_over", "runs"), "inferred": False,
           "ci95": None if final else summary.get("ci95")}
    trials = run["trials"]
    if "stderr_over" in summary or trials < 2 or not means or len(means) < 2:
        return out
    n, total_runs = len(means), len(means) * trials
    total = (stderr * math.sqrt(total_runs)) ** 2 * (total_runs - 1)
    grand = sum(means) / n
    between = trials * sum((m - grand) ** 2 for m in means)
    if abs(total - between) > 1e-9 * max(total, 1e-12):
        return out
    per_target = torch.tensor(means, dtype=torch.float64)
    ci = None
    if not final:
        from torchrl_bpr.experiments.stats import summarise_returns
        seed = run["config"].get("seed", 0)
        ci = summarise_returns(per_target.reshape(n, 1, 1), seed=seed)["ci95"]
    return {"stderr": float(per_target.std(unbiased=True) / math.sqrt(n)), "over": "targets",
            "inferred": True, "ci95": ci}


def pm(run: dict, summary: dict, *, final: bool = False) -> str:
    """``mean +- stderr`` with the error over the distinct runs (:func:`error`)."""
    mean = summary["final_return" if final else "mean_return"]
    return f"{mean:.2f} +- {error(run, summary, final=final)['stderr']:.2f}"


def over_sentence(cells: list[tuple[str, dict, dict]], *, final: bool = False,
                  what: str = "The +- (standard error) is") -> str:
    """Says over what the +- of a table is computed; ``cells``: (row label, run, summary)."""
    targets, inferred = [], False
    for label, run, summary in cells:
        e = error(run, summary, final=final)
        if e["over"] == "targets" and label not in targets:
            targets.append(label)
            inferred |= e["inferred"]
    text = f"{what} over the (target, trial) runs"
    if targets:
        text += (f"; for {', '.join(targets)}, whose trials are identical runs (deterministic env "
                 "and policies), over the targets, one run each"
                 + (" (recomputed from the stored per-target means: the results.json predates "
                    "`stderr_over`)" if inferred else ""))
    return text + "."


def cite(*paths: str) -> str:
    """The line naming the files a section's numbers come from (tests/test_results_page.py)."""
    return "Source: " + ", ".join(f"`{p}`" for p in paths)


def _file(run: dict) -> str:
    return f"docs/{run['_dir']}/results.json"


def load(kind: str) -> list[dict]:
    runs = []
    for path in sorted(RESULTS.glob(f"{kind}-*/results.json")):
        result = json.loads(path.read_text())
        result["_dir"] = path.parent.relative_to(DOCS).as_posix()
        runs.append(result)
    return runs


def reuse_section(runs: list[dict]) -> list[str]:
    lines = ["## Policy reuse on near target tasks (paper Tables 1 and 3)", ""]
    if not runs:
        return lines + ["No reuse results yet.", ""]
    lines += [
        cite(*(_file(r) for r in runs)), "",
        "Mean return over all episodes of all target tasks and trials, +- standard error. The",
        "oracle is the best source policy per target in hindsight. " + over_sentence(
            [(display_name(r["domain"]), r, r["methods"][m]) for r in runs
             for m in REUSE_ORDER if m in r["methods"]]), "",
        "Our method plays the argmax of its belief, and an exact tie goes to the first index "
        "(as `torch.argmax`; `BPRActorSelector`): at the uniform prior every source ties, so "
        "the first step of every target's run uses the first source's policy, which favours "
        "the targets whose best source is listed first by that one step. The baselines break "
        "exact ties at random with the run's seed (`tie_break` in each file's `config`).", "",
        "| Domain | " + " | ".join(METHOD_NAMES[m] for m in REUSE_ORDER) + " |",
        "|---|" + "---|" * len(REUSE_ORDER),
    ]
    for r in runs:
        cells = []
        for m in REUSE_ORDER:
            s = r["methods"].get(m)
            cells.append(pm(r, s) if s else "-")
        lines.append(f"| {display_name(r['domain'])} | " + " | ".join(cells) + " |")
    lines += locked_baselines(runs)
    lines += ["", "What the method should achieve, per domain:", "",
              "| Domain | ours vs oracle (of the oracle's magnitude) | correct source | "
              "identification steps (median) | ours > BPR > max(PR-DRL, OPS-DRL) |",
              "|---|---|---|---|---|"]
    for r in runs:
        m = r["methods"]
        gap = abs(m["ours"]["mean_return"] - m["oracle"]["mean_return"]) / abs(m["oracle"]["mean_return"])
        rank = m["ours"]["mean_return"] > m["bpr"]["mean_return"] > max(
            m["pr_drl"]["mean_return"], m["ops_drl"]["mean_return"])
        lines.append(
            f"| {display_name(r['domain'])} | {100 * gap:.1f}% | "
            f"{100 * m['ours']['correct_source_rate']:.0f}% | "
            f"{m['ours']['identification_steps_median']:g} | {'yes' if rank else 'no'} |")
    lines.append("")
    for r in runs:
        c = r["config"]
        lines += [
            f"### {display_name(r['domain'])}", "", cite(_file(r), *CITES.get(_file(r), ())), "",
            f"`{c['command']}` ({r['episodes']} episodes x {r['trials']} trials x "
            f"{len(r['targets'])} targets, library `{c['library']}`, {r['wall_seconds']:.0f} s on "
            "the 2-core CPU machine)", "",
            *_note(_file(r)),
            "Mean return per episode index:", "",
            "| episode | " + " | ".join(str(i + 1) for i in range(r["episodes"])) + " |",
            "|---|" + "---|" * r["episodes"],
        ]
        for m in REUSE_ORDER:
            if m in r["methods"]:
                per = r["methods"][m]["per_episode_mean"]
                lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(f"{v:.1f}" for v in per) + " |")
        lines += ["", f"![returns]({r['_dir']}/returns.png)", f"![belief]({r['_dir']}/belief.png)", ""]
    return lines


def locked_baselines(runs: list[dict]) -> list[str]:
    """Why PR-DRL and OPS-DRL give the same numbers on a domain whose returns are positive."""
    same = [r for r in runs if {"pr_drl", "ops_drl"} <= set(r["methods"])
            and r["methods"]["pr_drl"]["per_episode_mean"] == r["methods"]["ops_drl"]["per_episode_mean"]
            and min(r["methods"]["pr_drl"]["per_episode_mean"]) > 0]
    if not same:
        return []
    names = " and ".join(display_name(r["domain"]) for r in same)
    negative = [display_name(r["domain"]) for r in runs if "pr_drl" in r["methods"]
                and max(r["methods"]["pr_drl"]["per_episode_mean"]) < 0]
    steps = ", ".join(
        f"{100 * r['methods']['pr_drl']['correct_policy_step_rate']:.0f}% of all their steps "
        f"against {100 * r['methods']['pr_drl']['first_episode_step_rate']:.0f}% of the first "
        f"episode's on {display_name(r['domain'])}" for r in same)
    return [
        "", f"PR-DRL and OPS-DRL have identical rows on {names}, episode by episode: both lock "
        "onto the first policy they play. Every reuse gain starts at W_j = 0 (the paper's "
        "Algorithms 2 and 3; for OPS-DRL its change for a fair comparison), and both draw the "
        "first episode's policy from generators seeded alike (PR-DRL's softmax at nu = 0 is "
        "uniform, OPS-DRL's bounds all tie and the tie is broken at random), so they play the "
        "same one. Its return is positive there, so its gain W_j is too, while every untried "
        "policy's stays 0: OPS-DRL's exploration term, at most sqrt(2 ln 10) in 10 episodes, "
        "never makes up a gain of the size of these returns, and PR-DRL's softmax weighs it by "
        "exp(nu W_j) against 1 from the second episode on. So both measure the policy drawn "
        f"first, and the share of their steps on the correct source stays that of the first "
        f"episode ({steps})."
        + (f" Where every return is negative ({', '.join(negative)}), an untried policy's 0 "
           "beats the gains of those played, and both explore." if negative else "")]


ZOO = DOCS.parent / "zoo"
# Libraries too large to commit (100k transitions per task); their recipe's results.json is
# copied to docs/results/sources-<domain>/ so that this page does not depend on a local build.
UNCOMMITTED_LIBRARIES: tuple[str, ...] = ()


def source_records() -> list[dict]:
    """The ``results.json`` of every committed library, then of the uncommitted ones."""
    paths = [p for p in sorted(ZOO.glob("*/results.json"))
             if p.parent.name not in UNCOMMITTED_LIBRARIES]
    paths += sorted(RESULTS.glob("sources-*/results.json"))
    return [{**json.loads(p.read_text()), "_files": [
        q.relative_to(DOCS.parent).as_posix() for q in (p, _model_check_path(p)) if q.exists()]}
        for p in paths]


def _model_check_path(sources: Path) -> Path:
    """The held-out model check of the library whose train_sources results are ``sources``:
    ``docs/results/model-check-<domain>/results.json`` for a committed library (a library's
    folder is replaced whole when it is saved again), else ``model_check.json`` beside it."""
    if sources.parent.parent == ZOO:
        return RESULTS / f"model-check-{sources.parent.name}" / "results.json"
    return sources.parent / "model_check.json"


def _span(values) -> str:
    low, high = f"{min(values):.0f}", f"{max(values):.0f}"
    return low if low == high else f"{low}-{high}"


def model_check_lines(path: Path) -> list[str]:
    """The held-out check of a library's models (``recipes/model_check.py``), in brief."""
    check = json.loads(path.read_text())
    tasks = check["tasks"]
    own_first = sum(max(range(len(t["mean_log_likelihood"])),
                        key=lambda j: t["mean_log_likelihood"][j]) == i
                    for i, t in enumerate(tasks))
    shares = [100 * t["own_model_most_likely"] for t in tasks]
    scored = (f"{check['fresh']} transitions per task sampled afresh, from env seeds no "
              f"training or sampling used" if check.get("fresh") else
              f"stored transitions from {check['start']} on, which no model was fitted on")
    lines = [f"Held-out model check, `{check['command']}` ({scored}): the own task's model has the "
             f"highest mean log-likelihood on {own_first} of {len(tasks)} tasks and is the most "
             f"likely model for {_span(shares)}% of single transitions "
             f"(chance: 1 in {len(tasks)})"]
    found = [t["identification"] for t in tasks if "identification" in t]
    if found:
        runs = sum(len(f["identification_steps"]) for f in found)
        settled = sum(f["correct_source_rate"] * len(f["identification_steps"]) for f in found)
        lines[0] += (f"; each source played as a target settles on itself in {settled:.0f} of "
                     f"{runs} runs")
        median = identification_median(check)
        if median is not None:
            lines[0] += f", median {median:g} steps"
    return [lines[0] + ".", ""]


def identification_median(check: dict) -> float | None:
    """The median identification steps over every run of a model check (``None``: none
    identified): the one number of the check's line that its file does not store."""
    steps = [s for t in check.get("tasks", ()) if isinstance(t, dict)
             for s in (t.get("identification") or {}).get("identification_steps", ())
             if s is not None]
    return statistics.median(steps) if steps else None


def _ci(run: dict, stats: dict) -> str:
    low, high = error(run, stats)["ci95"]
    return f"[{low:.1f}, {high:.1f}]"


def _model_kind(run: dict) -> str:
    kind = run["config"].get("likelihood")
    return {"gp": "GP", "mlp": "MLP"}.get(kind, "observation model")


def _left_out(run: dict) -> str:
    """What of the first N samples a fit left out (``fit_episode_ends=False``)."""
    config = run["config"].get("likelihood_config") or {}
    return ", less those that end an episode" if config.get("fit_episode_ends") is False else ""


def sample_size_section(runs: list[dict]) -> list[str]:
    lines = ["## Observation-model sample size (paper Tables 2 and 4)", ""]
    if not runs:
        return lines + ["No sample-size results yet.", ""]
    order = {d: i for i, d in enumerate(BUILTIN_NAMES)}
    runs = sorted(runs, key=lambda r: (order.get(r["domain"], len(order)),
                                       _model_setting(r) != "selected", r["_dir"]))
    for r in runs:
        sizes = r["sample_sizes"]
        m = r["methods"]
        paper = PAPER["sample_size"].get(r["domain"], {})
        lines += [
            f"### {display_name(r['domain'])}, {_SETTING_NAMES[_model_setting(r)]}", "",
            cite(_file(r)), "",
            f"`{r['config']['command']}` ({r['episodes']} episodes x {r['trials']} trials x "
            f"{len(r['targets'])} targets; the {_model_kind(r)} refitted on the first N samples of "
            f"each task{_left_out(r)})", "",
            over_sentence([(display_name(r["domain"]), r, x) for x in m.values()],
                          what="The +- (standard error) and the 95% CI (bootstrap) are"), "",
            "| N | " + " | ".join(str(n) for n in sizes) + " | oracle |",
            "|---|" + "---|" * (len(sizes) + 1),
            "| mean return | " + " | ".join(pm(r, m[f"ours_n{n}"]) for n in sizes)
            + f" | {m['oracle']['mean_return']:.2f} |",
            *(["| paper's ours (Table 2) | " + " | ".join(
                f"{paper[n][0]:.2f} +- {paper[n][1]:.2f}" if n in paper else "-" for n in sizes)
                + " | |"] if paper else []),
            "| 95% CI | " + " | ".join(_ci(r, m[f"ours_n{n}"]) for n in sizes)
            + f" | {_ci(r, m['oracle'])} |",
            "| identification steps (median) | " + " | ".join(
                f"{m[f'ours_n{n}']['identification_steps_median']:g}" for n in sizes) + " | |",
            "| correct source | " + " | ".join(
                f"{100 * m[f'ours_n{n}']['correct_source_rate']:.0f}%" for n in sizes) + " | |",
            "", *_note(_file(r)), f"![returns]({r['_dir']}/returns.png)", "",
        ]
    return lines


def _targets(r: dict) -> str:
    """The paper's far targets, or the targets file a run was given."""
    cmd = r["config"]["command"].split()
    return f"targets {cmd[cmd.index('--targets') + 1]}" if "--targets" in cmd else "far targets"


def _final(run: dict, method: dict | None) -> str:
    """A method's final return +- stderr; "not run" for a method the run skipped."""
    if method is None:
        return "not run (`--no-scratch`)"
    return pm(run, method, final=True)


def continual_section(runs: list[dict]) -> list[str]:
    lines = ["## Continual learning on far target tasks (paper Table 5)", ""]
    if not runs:
        return lines + ["No continual-learning results yet.", ""]
    lines += [
        cite(*(_file(r) for r in runs)), "",
        "Final received return (episode K), mean +- standard error. " + over_sentence(
            [(display_name(r["domain"]), r, r["methods"][m]) for r in runs
             for m in ("bpr", "ours", "scratch") if m in r["methods"]], final=True),
        "`scratch`: a policy trained on the target alone with the same budget; `replay`: the",
        "grown library reused afresh on every target (no learning).",
        *([] if all(r.get("observation_model") for r in runs) else [
            "Runs without an `observation_model` record predate the observation model selected",
            "on source data and the performance novelty test: they used the libraries' earlier",
            "models (the family settings) and the threshold test (`U_min - margin`), as their",
            "`config` records."]), "",
        "The paper's columns are its Table 5 (10 trials). `new entry found`: of the runs that",
        "added an entry, the share whose reuse phase after learning settled on it, and the share",
        "where the replay of the grown library (fresh belief) did.", "",
        "| Domain | trials | BPR (fixed library) | Our method | paper: BPR | paper: ours | "
        "scratch | replay | learning phases | new entry found (after / replay) | "
        "identification steps (median) |", "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        m = r["methods"]
        lines.append(
            f"| {display_name(r['domain'])} ({_targets(r)}) | {r['trials']} | "
            f"{pm(r, m['bpr'], final=True)} | {pm(r, m['ours'], final=True)} | "
            f"{_paper_cell('bpr', r)} | {_paper_cell('ours', r)} | "
            f"{_final(r, m.get('scratch'))} | "
            f"{r['replay']['final_return']:.2f} | {_learning_rate(r)} | {_found(m['ours'])} | "
            f"{_steps(m['ours']['identification_steps_median'])} |")
    lines += ["", "The paper says its +- are standard errors; its CartPole numbers cannot be "
              "standard errors over its runs (the section on the sample size, CartPole, gives "
              "the arithmetic), so this page reads them as a spread (a standard deviation). "
              "Ours is the standard error over distinct runs, as everywhere on this page.", ""]
    missing = [display_name(domain) for domain in BUILTIN_NAMES
               if domain not in {r["domain"] for r in runs}]
    if missing:
        lines += [f"Not run yet: {', '.join(missing)} (`python recipes/continual.py --domain D "
                  "--out DIR`).", ""]
    for r in runs:
        lines += [f"### {display_name(r['domain'])}: {_targets(r)}", "",
                  cite(_file(r), *CITES.get(_file(r), ())), "",
                  f"`{r['config']['command']}` (threshold {r['threshold']:.1f}, window "
                  f"{r['config']['window']} episodes; {_learning_cost(r)})", ""]
        lines += _note(_file(r))
        lines += ["| target | BPR | ours | scratch |", "|---|---|---|---|"]
        for t in r["per_target"]:
            scratch = t.get("scratch_final")
            lines.append(f"| {t['target']} | {t['bpr_final']:.2f} | {t['ours_final']:.2f} | "
                         f"{'not run' if scratch is None else f'{scratch:.2f}'} |")
        lines += ["", f"![returns]({r['_dir']}/returns.png)", ""]
    return lines


#: Files a note quotes beside its section's own results file (the key).
CITES = {"docs/results/reuse-lunarlander/results.json": ("zoo/lunarlander/results.json",),
         "docs/results/reuse-cartpole/results.json": ("zoo/cartpole/results.json",)}

#: The papers' numbers that the page quotes: the BPR paper's Table 5 LunarLander row, and the
#: TD3 paper's discount that the sources' notes compare with.
PAPER = {
    # Tables 1 and 3, "Our method" (N = 2000 GP samples per task; NN on Ant and Humanoid).
    "reuse_ours": {"nav2d": (-55.33, 16.53), "cartpole": (98.08, 3.53),
                   "lunarlander": (259.75, 41.98), "ant": (-56.94, 25.78),
                   "humanoid": (1196.59, 243.20)},
    # Table 2, "Our method" per GP sample size N.
    "sample_size": {
        "nav2d": {100: (-59.87, 30.06), 200: (-54.46, 14.09), 500: (-55.75, 16.01),
                  1000: (-56.53, 19.33), 2000: (-55.33, 16.53)},
        "cartpole": {100: (72.31, 29.62), 200: (97.65, 3.54), 500: (98.53, 3.72),
                     1000: (98.70, 3.50), 2000: (98.08, 3.53)},
        "lunarlander": {100: (186.43, 105.72), 200: (192.43, 125.87), 500: (206.37, 70.66),
                        1000: (237.42, 53.50), 2000: (251.97, 54.57)},
    },
    # Table 5: the final received return (BPR, our method), mean +- the paper's spread (it
    # says standard errors; SIZE_NOTES gives why they are not).
    "continual": {"nav2d": {"bpr": (-895.15, 292.44), "ours": (-39.82, 5.39)},
                  "cartpole": {"bpr": (34.0, 10.34), "ours": (96.44, 2.90)},
                  "lunarlander": {"bpr": (-33.25, 87.71), "ours": (-24.96, 5.29)},
                  "ant": {"bpr": (-288.05, 62.82), "ours": (-70.08, 11.30)},
                  "humanoid": {"bpr": (343.61, 110.79), "ours": (1347.82, 89.98)}},
    "td3": {"gamma": 0.99},
}

_REUSE_HUMANOID = "docs/results/reuse-humanoid/results.json"
_CONTINUAL_HUMANOID = "docs/results/continual-humanoid/results.json"
_REUSE_LUNAR = "docs/results/reuse-lunarlander/results.json"
#: Numbers of earlier runs that the notes quote. With ``commit``: read from ``file`` at that
#: commit (``key``: the path inside it; tests/test_results_page.py checks them against
#: ``git show COMMIT:FILE`` where the history is there). Without: ``source`` says where they
#: were read, a run whose results.json was never committed.
EARLIER: dict[str, dict] = {
    "humanoid_tuned_ours": {"value": 1026.78, "commit": "3b3ac5f", "file": _REUSE_HUMANOID,
                            "key": ["methods", "ours", "mean_return"]},
    "humanoid_tuned_oracle": {"value": 1125.6, "commit": "3b3ac5f", "file": _REUSE_HUMANOID,
                              "key": ["methods", "oracle", "mean_return"]},
    "humanoid_tuned_steps": {"value": 29.5, "commit": "3b3ac5f", "file": _REUSE_HUMANOID,
                             "key": ["methods", "ours", "identification_steps_median"]},
    "humanoid_huber1": {"value": 680.19, "commit": "5a56010", "file": _REUSE_HUMANOID,
                        "key": ["methods", "ours", "mean_return"]},
    "humanoid_fixed_t_ours": {"value": 707.67, "commit": "15bd800", "file": _REUSE_HUMANOID,
                              "key": ["methods", "ours", "mean_return"]},
    "humanoid_fixed_t_steps": {"value": 383, "commit": "15bd800", "file": _REUSE_HUMANOID,
                               "key": ["methods", "ours", "identification_steps_median"]},
    "lunar_earlier_ours": {"value": 171.04, "commit": "617d4b9", "file": _REUSE_LUNAR,
                           "key": ["methods", "ours", "mean_return"]},
    "lunar_earlier_bpr": {"value": 132.72, "commit": "617d4b9", "file": _REUSE_LUNAR,
                          "key": ["methods", "bpr", "mean_return"]},
    "lunar_earlier_oracle": {"value": 179.54, "commit": "617d4b9", "file": _REUSE_LUNAR,
                             "key": ["methods", "oracle", "mean_return"]},
    "lunar_seed2000": {"value": -26.7, "commit": "617d4b9", "file": "zoo/lunarlander/results.json",
                       "key": ["sources", 2, "mean_return"]},
    "lunar_seed2000_heldout": {"value": -49.7, "commit": "617d4b9",
                               "file": "zoo/lunarlander/results.json",
                               "key": ["sources", 2, "heldout", "mean_return"]},
    "humanoid_admit_ours": {"value": 882.39, "commit": "617d4b9", "file": _CONTINUAL_HUMANOID,
                            "key": ["methods", "ours", "final_return"]},
    "humanoid_admit_stderr": {"value": 276.49, "commit": "617d4b9", "file": _CONTINUAL_HUMANOID,
                              "key": ["methods", "ours", "final_stderr"]},
    "humanoid_admit_chosen": {"value": 53.7, "commit": "617d4b9", "file": _CONTINUAL_HUMANOID,
                              "key": ["per_target", 2, "ours_final"]},
    "humanoid_admit_replay": {"value": 363.2, "commit": "617d4b9", "file": _CONTINUAL_HUMANOID,
                              "key": ["replay", "final_return"]},
    "ant_earlier_ours": {"value": -86.23, "commit": "a7d8475",
                         "file": "docs/results/reuse-ant/results.json",
                         "key": ["methods", "ours", "mean_return"]},
    "ant_earlier_oracle": {"value": -82.84, "commit": "a7d8475",
                           "file": "docs/results/reuse-ant/results.json",
                           "key": ["methods", "oracle", "mean_return"]},
    "humanoid_gaussian": {"value": 387.62, "source": "the reuse run of commit 5b5860d (not "
                          "committed)"},
    "lunar_continual_earlier": {"value": [-36.9, -23.84, 50.95, -187.29, 102.12, -84.5, -67.1],
                                "source": "the continual run with the library of commit "
                                "617d4b9 (threshold, ours and BPR final +- stderr, ours and "
                                "BPR over all episodes; not committed)"},
    "lunar_seeds_800k": {"value": [128.2, 20.1], "source": "the 800k-frame evaluations of "
                         "seeds 2000 and 2001 (training logs, not committed)"},
    "humanoid_earlier_models": {"value": [20, 53], "source": "recipes/model_check.py on an "
                                "earlier build's models (not committed)"},
    "nav2d_gaussian_floor": {"value": -84.21, "commit": "3e937ef",
                             "file": "docs/results/floor-nav2d/results.json",
                             "key": ["methods", "ours", "mean_return"]},
    "nav2d_gaussian_default": {"value": -69.50, "commit": "3e937ef",
                               "file": "docs/results/reuse-nav2d/results.json",
                               "key": ["methods", "ours", "mean_return"]},
}


def earlier(name: str, i: int | None = None) -> str:
    """An :data:`EARLIER` number as the notes print it."""
    value = EARLIER[name]["value"]
    return f"{value if i is None else value[i]:g}"


def _paper_size(domain: str, n: int) -> str:
    """The paper's Table 2 "Our method" at sample size ``n``, as the page prints it."""
    mean, spread = PAPER["sample_size"][domain][n]
    return f"{mean:.2f} +- {spread:.2f}"


def _paper(method: str, domain: str = "lunarlander") -> str:
    mean, spread = PAPER["continual"][domain][method]
    return f"{mean:.2f} +- {spread:.2f}"

CONTINUAL_NOTES = {
    "docs/results/continual-nav2d/results.json": (
        "Ten trials, the paper's protocol, without the scratch baseline (`--no-scratch`: Table 5 "
        "has BPR and ours only, and scratch doubles a trial's training). A learning phase "
        "started on every far target in every trial, after the burn-in episode and the "
        "two-episode window; each new policy reached its goal in every evaluation episode (the "
        "family's rule) and beat the bar at 8k or 12k frames, and every new entry was the one "
        "the belief settled on, in the reuse episodes after learning and in the replay of the "
        "grown library. BPR's standard error is over its 7 distinct runs of the 40 (the env "
        "and policies are deterministic, so most of its trials repeat one another)."
    ),
    "docs/results/continual-nav2d-duplicate/results.json": (
        "One trial, with the scratch baseline: a check that a target next to a learned one "
        "reuses the new entry instead of learning again. The targets are the paper's far "
        "target (0, 10) and (0, 10.3) beside it, in that order. On (0, 10) the first two reuse "
        "episodes averaged -928.2, below the threshold, and the learning phase's policy reached "
        "its goal at 8000 frames (evaluation -46.27). On (0, 10.3) no learning phase started, so "
        "learning ran on 1 of the 2 targets: the new entry, the grown library's best policy "
        "there, is the one the belief settled on (after 1 step), and it finished at -49.18 "
        "beside the -49.49 of the scratch policy trained on that target alone."
    ),
    "docs/results/continual-cartpole/results.json": (
        "Ten trials, the paper's protocol. A learning phase started on F' = 8 in every trial, "
        "after the burn-in episode and the two-episode window, and never on F' = -8: there the "
        "library's own policies already balance the pole for the whole episode (BPR's final "
        "return on that target is the maximum), so the target is not novel for this library. "
        "Each new policy beat the bar (the best library policy's return measured on the "
        "target, or the window mean) at its first evaluation, and its entry was the one the "
        "belief settled on, after learning and in the replay of the grown library."
    ),
    "docs/results/continual-lunarlander/results.json": (
        "One trial. A learning phase trains a fixed 200k frames (`--max-frames 200000`; the "
        "sources' rule, on until a mean return of 200 up to 800k, would take up to three hours "
        "a phase here); the new policies evaluate at -102.6 on (0.5, 0.5) and 36.3 on (-0.5, "
        "0.5). Learning started on both targets because the first two reuse episodes, while "
        "the belief settled, scored -139/-211 and -264/-140, below the threshold -84.5. "
        "**Read the final-episode numbers as noise**: single episodes swing by hundreds (ours "
        "after learning: -260 to 258), and there are 2 targets x 1 trial. Over all 10 episodes "
        "ours averages -22.9, below BPR's 109.0 and the fixed library's hindsight-best policy "
        "(103.9): with lunarlander-2 now landing under the +0.5 lateral power, the far targets "
        "(which share it) are not far from this library, and the new 200k-frame policies are "
        "worse than it. The same learning phases with the earlier library (lunarlander-2 at "
        f"seed 2000's 300k policy, threshold {earlier('lunar_continual_earlier', 0)}; `git checkout 617d4b9 -- zoo/lunarlander` "
        f"and the command above) gave ours {earlier('lunar_continual_earlier', 1)} +- "
        f"{earlier('lunar_continual_earlier', 2)} against BPR "
        f"{earlier('lunar_continual_earlier', 3)} +- {earlier('lunar_continual_earlier', 4)} "
        f"(final episode), {earlier('lunar_continual_earlier', 5)} against "
        f"{earlier('lunar_continual_earlier', 6)} over all episodes. The paper: ours "
        f"{_paper('ours')}, BPR {_paper('bpr')}. More trials (about 1.5 CPU-hours of "
        "training each) would be needed for a comparison."
    ),
    "docs/results/continual-ant/results.json": (
        "Run on the earlier Ant library (Source libraries below), not on the committed "
        "`zoo/ant`. The threshold is the weakest source's own-task return (ant-3, -150.3 over the recipe's "
        "episodes) minus a margin of 100. A policy that reaches a goal scores about -25, but "
        "reusing a source on the first two targets scores -145 to -215, above the threshold, "
        "so the learning phase started in 1 of those 6 runs; on them the method does no better "
        "than BPR. Where it learned (the other two targets, every run) the final return is "
        "-19 to -53. A tighter threshold would learn more often; the runs keep the recipe's "
        "default margin."
    ),
    "docs/results/continual-humanoid/results.json": (
        "Run on the earlier Humanoid library (Source libraries below) with the model tuned "
        "on the near targets, not on the committed `zoo/humanoid`. One trial. The new policies' evaluations at 150k frames were 1148, 1146, 55 and 392 "
        "(targets in the table's order). The one for target (0.25, -0.6) never learned to "
        "stand (every evaluation 54, episodes of 18 steps: a failed TD3 seed); the last swung "
        "from 1222 at 112k to 392. Both evaluate below the reuse episodes that started their "
        "learning phases (659.7 and 683.9), so the agent discarded them and reused the library "
        "on those targets: 1159.4 on the first (the fixed library's BPR: 1160.2), 178.2 on the "
        "second (BPR 197.2). The run before commit 86be858, which added every new policy as "
        "`--admit-worse` (the paper's Algorithm 1) does and whose training checkpoints this "
        "run replayed (the command above with `--admit-worse` repeats it), gave ours "
        f"{earlier('humanoid_admit_ours')} +- {earlier('humanoid_admit_stderr')} (commit "
        "617d4b9's results.json): the failed policy entered the library and, its model fitting "
        f"the target best, was chosen there ({earlier('humanoid_admit_chosen')}), and the "
        f"replay of that grown library scored {earlier('humanoid_admit_replay')} against 908.1 "
        "here. A learning phase that "
        "trained on until its policy clears the threshold might have kept the second one: "
        "`--max-frames` above 150k does that (not run yet)."
    ),
}


def _steps(median) -> str:
    """An identification median; ``None`` where no run's belief settled on its correct source."""
    return "never settled" if median is None else f"{median:g}"


def _learning_rate(r: dict) -> str:
    """Runs with a learning phase, and how many of them discarded the new policy."""
    started = sum(bool(run["learning"]) for run in r["runs"]) / len(r["runs"])
    discarded = sum(run.get("rejected", 0) > 0 for run in r["runs"]) / len(r["runs"])
    return f"{100 * started:.0f}% of runs" + (
        f" ({100 * discarded:.0f}% discarded the new policy)" if discarded else "")


def _paper_cell(method: str, r: dict) -> str:
    """The paper's Table 5 number of a run on the paper's far targets ("-" for other targets)."""
    far = "--targets" not in r["config"]["command"].split() or _targets(r) == "targets far"
    return _paper(method, r["domain"]) if far else "-"


def _found(ours: dict) -> str:
    """How often a learned entry was found afterwards (runs that predate the record: "-")."""
    if "new_entries" not in ours:
        return "not recorded"
    if not ours["new_entries"]:
        return "no entry added"
    return (f"{100 * ours['new_entry_identified_rate']:.0f}% / "
            f"{100 * ours['replay_new_entry_identified_rate']:.0f}% of {ours['new_entries']}")


def _learning_cost(r: dict) -> str:
    phases = [x for run in r["runs"] for x in run["learning"]]
    train = sum(x["train_wall_seconds"] for x in phases)
    # A run restarted from its checkpoints replays the finished parts quickly, so its own wall
    # time undercounts; the training time of each phase is summed over the restarts.
    return (f"{len(phases)} learning phase{'' if len(phases) == 1 else 's'}, {train:.0f} s of policy training in all; "
            f"{r['wall_seconds']:.0f} s wall time of the recipe's last start")


REUSE_NOTES = {
    "docs/results/reuse-nav2d/results.json": (
        "The GP observation model is the one selected on the sources' own data (the section "
        "'The observation model' below gives it, why, and the paper's settings beside it), "
        "fitted on N = 200 samples per task, where the paper's Table 1 uses 2000. Every trial "
        "is the same run here (deterministic env and policies), so the standard error is over "
        "the 12 targets, one run each."
    ),
    "docs/results/reuse-cartpole/results.json": (
        "The GP observation model is the one selected on the sources' own data (section 'The "
        "observation model' below), fitted on N = 200 samples per task, where the paper's "
        "Table 1 uses 2000. The sources are DQN policies (the `algo` of the library's "
        "`config`), where the paper's were most likely REINFORCE's (Source libraries, "
        "CartPole, below): the method reuses whatever policies the library holds, but the "
        "policies, and the transitions their models are fitted on, are not the paper's."
    ),
    "docs/results/reuse-ant/results.json": (
        "On the committed `zoo/ant`, whose four sources reach their goal in 9-10 of 10 "
        "episodes on held-out seeds (Source libraries below), with the observation model "
        "chosen on the sources' held-out transitions: MLPs with Student's t noise (signal "
        "(s, a, r, s'), eps^2 = 0.1, df 4, 2x256 hidden, fitted on 50k transitions per task). "
        "The library sets the ceiling: on the earlier library of 100k-frame sources that "
        "stopped whether or not they solved, and the family's Gaussian model, the oracle "
        f"scored {earlier('ant_earlier_oracle')} and the method {earlier('ant_earlier_ours')} "
        "(commit a7d8475's file). Models of an even earlier build (the code before commit "
        "0d788c5) divided the constant goal inputs by a clamped std of 1e-6, so every other "
        "task's data scored about -1e12 and the goal alone told the tasks apart; with constant "
        "features only centred, the models judge the dynamics."
    ),
    "docs/results/reuse-lunarlander/results.json": (
        "The GP observation model is the one selected on the sources' own data (section 'The "
        "observation model' below), fitted on N = 500 samples per task (the paper's Table 1: "
        "2000). "
        "The committed library (sources 0 and 1 solve their tasks; source 2, seed 2002's "
        "policy, does not: 164.4, held-out 83.4): 10 trials, 100 BPR model episodes. "
        "On target (0, 0.45), whose nearest source is 2, policy 0 scores 266.5 against "
        "policy 2's 159.6 in the oracle's evaluation, so 'correct source' (the oracle's "
        "choice) is policy 0 there, not the nearest dynamics. With the earlier library (seed 2000's "
        "300k policy as source 2, `git checkout 617d4b9 -- zoo/lunarlander`) ours scored "
        f"{earlier('lunar_earlier_ours')} against BPR's {earlier('lunar_earlier_bpr')} and the "
        f"oracle's {earlier('lunar_earlier_oracle')} (commit 617d4b9's results.json)."
    ),
    "docs/results/reuse-humanoid/results.json": (
        "On the committed `zoo/humanoid`, with the observation model chosen on the sources' "
        "held-out transitions (Source libraries below): reward MLPs fitted by MSE without the "
        "episode-ending steps, with Student's t noise of df 4 and its maximum-likelihood "
        "squared scale (learned-scale-t-without-episode-ends, 2x256 hidden, 50k transitions "
        "per task). Before the selection had that candidate it chose, on the same sources, "
        "fixed-variance-t (eps^2 = 1, df 4, MSE on every step), which identified under half "
        f"of the held-out windows: ours scored {earlier('humanoid_fixed_t_ours')}, below "
        f"BPR, identification median {earlier('humanoid_fixed_t_steps')} steps (commit "
        "15bd800's results.json). The earlier run of this section, on an uncommitted "
        "library of 150k-frame sources with the model tuned while looking at these 12 "
        "targets (`torchrl_bpr.presets.humanoid:TARGET_TUNED`: 2x128 reward MLPs fitted by "
        "the Huber loss without the episode-ending steps, Student's t of df 1 and squared "
        f"scale 0.01), scored {earlier('humanoid_tuned_ours')} against the oracle's "
        f"{earlier('humanoid_tuned_oracle')}, identification median "
        f"{earlier('humanoid_tuned_steps')} steps (commit 3b3ac5f's results.json); that "
        "number was obtained after looking at the targets. With the paper's Gaussian and MSE "
        f"on that library the method scored {earlier('humanoid_gaussian')} (commit 5b5860d; "
        "its results.json was not committed); with Huber 1, 2000 updates and the Gaussian, "
        f"{earlier('humanoid_huber1')} (commit 5a56010's results.json)."
    ),
}

# How a library was actually made, where the recorded command (the last, assembling run) does not
# tell the whole story.
SOURCE_NOTES = {
    "docs/results/sources-ant/results.json": (
        "An earlier Ant library, replaced by the committed `zoo/ant` above (its sources were "
        "trained with the torchrl TD3 step and stopped at 100k frames whether or not they "
        "solved; the reuse, sample-size and continual Ant rows on this page were run on it). "
        "Not committed (351 MB: 100k transitions per task). "
        "A modest budget: 100k TD3 frames per source (the paper gives none), trained as "
        "parallel processes sharing the checkpoints, `python recipes/train_sources.py --domain "
        "ant --tasks I --out /tmp/ant-I --work zoo/.work-ant --threads 1 --no-progress`: "
        "sources 0 and 1 beside a LunarLander run (3 processes on 2 cores, ~40 frames/s each, "
        "~44 min), then 2 and 3 as a pair (~75-87 frames/s each, ~22 min). The command above "
        "then assembled the library from the checkpoints in 9 min (sampling 100k transitions "
        "per task, fitting the MLPs on the first 50k, the cross-task matrix). Every policy "
        "reaches its goal in 8-10 of 10 episodes and does far better in its own task than any "
        "other policy. Held-out check, `python recipes/model_check.py --library zoo/ant --count "
        "2000 --out docs/results/sources-ant/model_check.json` (stored transitions "
        "50,000-51,999 of each task, which no model was fitted on): the own task's model has "
        "the highest mean log-likelihood on every task (ant-0: -10.5 against -35.9 to -210; "
        "ant-3: -190 against -265 to -806) and is the most likely model for 58-92% of single "
        "transitions; the belief multiplies these over steps."
    ),
    "docs/results/sources-humanoid/results.json": (
        "An earlier Humanoid library, replaced by the committed `zoo/humanoid` above (the "
        "size and continual Humanoid rows on this page that say so were run on it). "
        "Not committed (1.1 GB: 100k transitions per task). "
        "A modest budget: 150k TD3 frames per source, trained as parallel pairs sharing the "
        "checkpoints, `python recipes/train_sources.py --domain humanoid --tasks I --out "
        "/tmp/humanoid-I --work zoo/.work-humanoid --threads 1 --no-progress` (55-65 frames/s "
        "each, ~41 min per source); the command above then assembled the library in 10 min. "
        "Every policy reaches its own goal (10, 10, 10 and 9 of 10 episodes, in ~40 steps) "
        "and never another's. This needs the goal bonus of 1000 (`docs/envs.md`): with 100, "
        "standing beat reaching the goal under the discount 0.99, and a 150k-frame policy "
        "stood ~100 steps and fell anywhere. Held-out check, `python recipes/model_check.py "
        "--library zoo/humanoid --count 2000 --out docs/results/sources-humanoid/"
        "model_check.json` (stored transitions 50,000-51,999, which no model was fitted on): "
        "the own task's model has the highest mean log-likelihood on every task (0.54 to 0.65 "
        "nat against -0.37 to -1.03) and is the most likely model for 71-78% of single "
        f"transitions (chance: 25%; {earlier('humanoid_earlier_models', 0)}-"
        f"{earlier('humanoid_earlier_models', 1)}% with an earlier build's models, whose check "
        "was not committed)."
    ),
    "zoo/ant/results.json": (
        "Committed light (3.5 MB: policies, models, manifest and evaluations). The command "
        "above is its remake: run on a copy of the light library (`cp -r zoo/ant "
        "/work/ant-full`), it samples the 100k transitions per task again under all four "
        "policies and refits every model without training, and two remakes gave the same "
        "files. The policies were trained by `python recipes/train_sources.py --domain ant "
        "--out zoo/ant --threads 1 --workers 2 --no-progress`, run as `--tasks 0 1`, then "
        "`--tasks 2 3`; the second run left the models of ant-0 and ant-1 as the first had "
        "fitted them (on transitions sampled under the first two policies; commit 80cf466's "
        "files), which a remake does not reproduce, so the committed models are now the "
        "remake's. Each source trained 100k TD3 "
        "frames with the plain TD3 step, then on in steps of 25k until it reached its goal in "
        "9 of 10 episodes on its selection seeds and on its held-out seeds "
        "(`torchrl_bpr/presets/ant.py`: `solved=SuccessRateAtLeast(0.9)`, "
        "`confirm_heldout=True`), two sources at a time on the 2 cores: ant-2 needed 150k "
        "frames and ant-3 175k. Every policy reaches only its own goal in the cross-task "
        "table. The observation model was chosen on the sources' held-out transitions "
        "(`--observation-model selected`): the MLP with Student's t noise (fixed-variance-t)."
    ),
    "zoo/humanoid/results.json": (
        "Committed light (policies, models, manifest and evaluations; the 100k transitions "
        "per task are remade by the command above, on the light library, without training). "
        "Each source trained 150k TD3 frames with the plain TD3 step, then on in steps of 25k "
        "until it reached its goal in 9 of 10 episodes on its selection seeds and on its "
        "held-out seeds (`torchrl_bpr/presets/humanoid.py`: `solved=SuccessRateAtLeast(0.9)`, "
        "`confirm_heldout=True`), one or two at a time on the 2 cores: humanoid-0 and -1 as "
        "`--tasks 0 1` (committed first, light), humanoid-2 and -3 afterwards, each as its own "
        "process sharing the checkpoints, and the command above assembled the library. "
        "Humanoid-2's first seed (2000) reached its goal in at most 3 of 10 episodes up to "
        "the 300k cap (its own task's evaluations), so it trains from seed offset 1 "
        "(`seed_offsets={2: 1}`), which solved at 250k. Every policy reaches only its own goal "
        "in the cross-task table. The observation model was chosen on the sources' held-out "
        "transitions (`--observation-model selected`): the reward MLP fitted without the "
        "episode-ending steps, with Student's t noise and its maximum-likelihood scale "
        "(learned-scale-t-without-episode-ends). The library's first models, chosen before "
        "the selection had that candidate, were fixed-variance-t's (commit 15bd800); "
        "the policies are the same. The models were remade by the command above on the light "
        "copy (`cp -r zoo/humanoid /work/hum-full`), which samples the transitions and refits "
        "every model without training."
    ),
    "zoo/cartpole/results.json": (
        "DQN policies (`torchrl_bpr/presets/cartpole.py`: `algo=\"dqn\"`, 64x64 Q-networks), "
        "each trained until it solved its own task (mean return >= 95 of 100). The paper says "
        "only that it trains the sources of its three GP domains with REINFORCE and TD3; TD3 "
        "acts in continuous action spaces only, so its CartPole sources were most likely "
        "REINFORCE's. Either way a source is a policy that solves its task, but which one the "
        "library holds changes the transitions its models are fitted on, and so the models."
    ),
    "zoo/lunarlander/results.json": (
        "Made on this 2-core machine with rl-baselines3-zoo's TD3 settings for "
        "LunarLanderContinuous (gamma 0.98, lr 1e-3, 10k random frames; with the TD3 paper's "
        "0.99, 3e-4 and 1k an earlier library's sources 0 and 2 were unsolved at 300k frames, "
        "source 0 hovering to the time limit). The policies trained as separate processes "
        "sharing the checkpoints, `python recipes/train_sources.py --domain lunarlander --tasks I "
        "--out /tmp/lunar-I --work zoo/.work-lunarlander --threads 1 --no-progress` for I = 0, "
        "1, 2 (about 80 frames/s each with two processes on two cores), and the command above "
        "assembled the library from the checkpoints (sampling, models, evaluations). "
        "lunarlander-0 solved its task at 200k frames, lunarlander-1 at 300k. "
        "**lunarlander-2 does not solve its task** (criterion: mean return >= 200) in any of "
        "three training seeds of 800k frames each. Its +0.5 on the lateral command leaves only "
        "one side booster usable (gymnasium fires the left one below -0.5, which `clip(a + 0.5)` "
        "never reaches), and gymnasium's hand-written controller, which lands at (0, 0.45) in "
        "20 of 20 episodes, lands at (0, 0.5) in 7 of 20 (the table below). Seed 2000 (evaluated "
        "at every 50k checkpoint past 200k): the recipe's 10-episode evaluation was "
        f"{earlier('lunar_seed2000')} at 300k (commit 617d4b9's library) and "
        f"{earlier('lunar_seeds_800k', 0)} at 800k; seed 2001: {earlier('lunar_seeds_800k', 1)} "
        "at 800k (training logs, not committed; the trainer's 5-episode evaluations "
        "of the two swung between -213 and 221). The library holds seed 2002's policy "
        "(`torchrl_bpr/presets/lunarlander.py`: `seed_offsets={2: 2}`, `keep_best`, "
        "evaluated every 25k frames past 200k; "
        "10751 s of training): its best evaluation was its last, 164.4 at 800k, and on "
        "held-out episode seeds it scores 83.4. The earlier library with seed 2000's 300k "
        f"policy ({earlier('lunar_seed2000')}, held-out {earlier('lunar_seed2000_heldout')}) is "
        "in the git history (commit 617d4b9). Sources 0 "
        "and 1 are the same policies as before; their models changed, since every task's "
        "transitions are collected under all of the library's policies."
    ),
}


SIZE_NOTES = {
    "docs/results/size-cartpole/results.json": (
        "The paper's row: the paper says its numerical results are presented with standard "
        f"errors, but {_paper_size('cartpole', 100)} at N = 100 cannot be one over its runs: "
        "CartPole's returns lie in [0, 100], and n numbers in [0, 100] with mean m have a "
        "standard error of at most sqrt(m (100 - m) / (n - 1)) (their variance is at most "
        "m (100 - m)), so that +- needs n <= 3, where each paper number averages ten trials on "
        f"each of 6 targets ({_paper_size('cartpole', 2000)} at N = 2000 needs n <= 16). This page "
        "reads the paper's +- as a spread of its runs (a standard deviation); the +- of our "
        "rows is a standard error, which is smaller by the square root of the number of runs."
    ),
}

#: The note of each results section, keyed by the file its numbers come from (the first file
#: of its ``Source:`` line): a note states facts of that run, never of another run of the domain.
NOTES = {**REUSE_NOTES, **SIZE_NOTES, **CONTINUAL_NOTES, **SOURCE_NOTES}


def _note(path: str) -> list[str]:
    """The lines of the note of the section whose results file is ``path`` (none: ``[]``)."""
    return [NOTES[path], ""] if path in NOTES else []


def sources_section() -> list[str]:
    lines = ["## Source libraries (`zoo/`)", "",
             "Each source policy evaluated deterministically in its own task (10 episodes).", ""]
    for r in source_records():
        files = r.get("_files", [])
        if r["domain"] == "lunarlander" and (RESULTS / "heuristic-lunarlander").exists():
            files = [*files, "docs/results/heuristic-lunarlander/results.json"]
        lines += [f"### {display_name(r['domain'])}", "", *([cite(*files), ""] if files else []),
                  f"`{r['command']}`", ""]
        lines += _note(files[0]) if files else []
        goal = any("success_rate" in src for src in r["sources"])
        heldout = any("heldout" in src for src in r["sources"])
        if heldout:
            lines += ["Held-out: the same policy on other episode seeds (training stopped at the "
                      "first evaluation that solved, or kept the best, so that one is selected).",
                      ""]
        lines += ["| task | parameters | mean return | episodes ending in termination | "
                  + ("reaches the goal | " if goal else "")
                  + ("held-out mean return | " if heldout else "")
                  + "frames | training wall time (s) |",
                  "|---|---|---|---|" + ("---|" if goal else "") + ("---|" if heldout else "")
                  + "---|---|"]
        for src in r["sources"]:
            reached = (f"{_share(src.get('success_rate'))} | " if goal else "")
            held = (f"{_heldout(src.get('heldout'))} | " if heldout else "")
            lines.append(f"| {src['name']} | {json.dumps(src['params'])} | {src['mean_return']:.1f} | "
                         f"{100 * src['terminated_rate']:.0f}% | {reached}{held}{src['frames']} | "
                         f"{src['train_wall_seconds']:.0f} |")
        lines.append("")
        if "cross_task_returns" in r:
            c = r["cross_task_returns"]
            success = c.get("success_rate")
            lines += [f"Cross-task returns: policy (row) in task (column), mean of {c['episodes']} "
                      "deterministic episodes; the diagonal is each policy in its own task"
                      + (", in brackets the share of episodes reaching the goal." if success else "."),
                      "", "| policy | " + " | ".join(c["tasks"]) + " |",
                      "|---|" + "---|" * len(c["tasks"])]
            for i, (name, row) in enumerate(zip(c["policies"], c["mean_return"])):
                cells = []
                for j, v in enumerate(row):
                    cell = f"{v:.1f}" + (f" ({_share(success[i][j])})" if success else "")
                    cells.append(f"**{cell}**" if i == j else cell)
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            lines.append("")
        check = next((f for f in files if f.startswith("docs/results/model-check-")), None)
        if check is not None:
            lines += model_check_lines(DOCS.parent / check)
        if r["domain"] == "lunarlander":
            lines += heuristic_lines()
    return lines


def heuristic_lines() -> list[str]:
    """How far apart the LunarLander tasks are for a hand-written controller."""
    path = RESULTS / "heuristic-lunarlander" / "results.json"
    if not path.exists():
        return []
    h = json.loads(path.read_text())
    lines = ["How far apart tasks close in parameter are: gymnasium's hand-written lander "
             "controller with the task's power subtracted from its command "
             "(`recipes/lunarlander_heuristic.py`; it cannot make up for a part of an engine's "
             "range that the power takes away, which TD3 learns to do for main -0.5):",
             "", f"`{h['command']}`", "",
             "| power | mean return | lowest | episodes >= 200 |", "|---|---|---|---|"]
    for row in h["powers"]:
        lines.append(f"| {tuple(row['power'])} | {row['mean_return']:.1f} | "
                     f"{row['min_return']:.1f} | {row['episodes_at_least_200']} of {h['episodes']} |")
    return lines + [""]


def _heldout(ev: dict | None) -> str:
    if ev is None:
        return "not measured"
    return f"{ev['mean_return']:.1f}" + ("" if ev.get("solved") is None else
                                        f" ({'solves' if ev['solved'] else 'does not solve'})")


def _share(rate) -> str:
    return "-" if rate is None else f"{100 * rate:.0f}%"


def _by_domain(kind: str) -> dict[str, dict]:
    return {r["domain"]: r for r in load(kind)}


def _before_cap(cfg: dict) -> bool:
    """Whether a run was made before the evidence cap existed (it records no cap at all)."""
    return "belief" not in cfg and "belief_evidence_cap" not in cfg


def _belief_rule(r: dict) -> str:
    cfg = r["config"]
    if _before_cap(cfg):
        return "paper's rule (made before the cap existed)"
    belief = recorded_belief(cfg)
    cap, floor = belief["evidence_cap"], belief["floor"]
    parts = ["no cap (paper's rule)" if cap is None else f"cap {cap:g} nats"]
    if floor:
        parts.append(f"floor {floor:g}")
    return ", ".join(parts)


def _ours_cells(r: dict) -> list[str]:
    m = r["methods"]["ours"]
    ident = m.get("identification_steps_median")
    rate = m.get("correct_source_rate")
    return [pm(r, m),
            "-" if ident is None else f"{ident:g}", "-" if rate is None else f"{rate:.2f}"]


def _model_setting(r: dict) -> str:
    """How a reuse run's observation model was set: ``paper``, ``selected`` or ``family``."""
    record = r.get("observation_model")
    if record is None:
        return "family"  # made before the selection existed: the family's settings
    if record["setting"] == "paper":
        return "paper"
    return record.get("library_setting") or "family"


_SETTING_NAMES = {"paper": "paper settings", "selected": "selected on source data",
                  "family": "family settings"}


def observation_model_section() -> list[str]:
    """Per domain: the paper's value, the paper-settings row and the selected row."""
    reuse, paper = _by_domain("reuse"), _by_domain("paper-model")
    rows = [(d, r) for d in BUILTIN_NAMES if d in reuse
            for r in (paper.get(d), reuse[d]) if r is not None]
    zoo = [f"zoo/{d}/results.json" for d in dict(rows) if _zoo_selection(d)]
    paper_rows = [d for d, r in rows if _model_setting(r) == "paper"]
    # the paper-settings GPs (an MLP's output is no GP prior mean)
    delta = [d for d in paper_rows if _predicts_difference(d)
             and paper[d]["observation_model"]["likelihood"] == "gp"]
    zoo += [f"zoo/{d}/manifest.json" for d in delta]
    lines = [
        "## The observation model: the paper's settings and the one chosen on source data", "",
        cite(*(_file(r) for _, r in rows), *zoo), "",
        "Ours on the near targets with each observation model. *Paper settings*: the paper's",
        "GP (delta = 1, l = 2, eps_GP^2 = 0.1, N = 2000 samples per source task) or NN (eps^2 of",
        "0.1 on Ant, 1 on Humanoid, MSE fit), refitted from the library's stored transitions",
        "(`recipes/reuse.py --observation-model paper`), on y = s' - s where the signal holds",
        "s' (below the table: not the paper's y = s'); *fast GP*: the predictive variance from",
        "a low-rank factor, each log-likelihood certified to within 0.01 nat of the exact GP's",
        "or recomputed exactly (`--gp-mode fast`). *Selected on source data*: the model",
        "`recipes/train_sources.py` chose on the sources' own held-out transitions",
        "(`torchrl_bpr.likelihoods.selection`): every candidate is fitted on the first N stored",
        "transitions of each source task; those that identify held-out 10-step windows of the",
        "sources' own data as well as the best (within 1 point) are eligible, and the one with",
        "the highest held-out log-likelihood of each task's own model wins. No target task is",
        "used. "
        + ("*Family settings*: rows made before the selection existed, with the "
           "`likelihood_config` of `torchrl_bpr/presets/<domain>.py`. "
           if any(_model_setting(r) == "family" for _, r in rows) else "")
        + over_sentence([(display_name(d), r, r["methods"]["ours"]) for d, r in rows]), "",
        "| Domain | model | N per task | ours | paper's ours | oracle | ours vs oracle | "
        "correct source | identification steps (median) | ours > BPR > max(PR-DRL, OPS-DRL) "
        "(the paper's ranking) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for domain, r in rows:
        m = r["methods"]
        ours, oracle = m["ours"], m.get("oracle")
        gap = "-" if oracle is None else (
            f"{100 * abs(ours['mean_return'] - oracle['mean_return']) / abs(oracle['mean_return']):.1f}%")
        ref = PAPER["reuse_ours"].get(domain)
        record = r.get("observation_model") or {}
        n = record.get("samples", "-")
        mode = record.get("gp_mode")
        others = [m.get(k) for k in ("bpr", "pr_drl", "ops_drl")]
        beats = "-" if None in others else (
            "yes" if ours["mean_return"] > others[0]["mean_return"] > max(
                others[1]["mean_return"], others[2]["mean_return"]) else "no")
        lines.append(
            f"| {display_name(domain)} | {_SETTING_NAMES[_model_setting(r)]}"
            + (f" ({mode} GP)" if mode == "fast" else "") + f" | {n} | {pm(r, ours)} | "
            + ("-" if ref is None else f"{ref[0]:.2f} +- {ref[1]:.2f}")
            + f" | {'-' if oracle is None else pm(r, oracle)} | {gap} | "
            f"{100 * ours['correct_source_rate']:.0f}% | "
            f"{ours['identification_steps_median']:g} | {beats} |")
    if delta:
        names = " and ".join(display_name(d) for d in delta)
        lines += ["", f"*What the paper-settings GPs predict.* On {names}, whose signal is "
                  "(s, a, s'), every GP predicts y = s' - s where the paper writes y = s' (x = "
                  "(s, a), y = (r, s')); the libraries record it (`\"delta\": true` in "
                  "`zoo/<domain>/manifest.json`), and `torchrl_bpr.sources.transition_signal` "
                  "builds every library so, Ant-Navigation's MLPs included. Under the paper's "
                  "zero-mean GP this is not a neutral change of variables. Away from a task's "
                  "samples the posterior mean falls back to the prior mean 0: on y = s' - s that "
                  "predicts that the state stays where it is, on y = s' that the next state is "
                  "the origin; near them the mean is pulled towards that prior mean by the "
                  "noise eps^2 = 0.1. So the models, and the evidence each step gives the belief, differ between the two: these "
                  "rows are the paper's GP on y = s' - s, and no run with y = s' is committed. "
                  "(The selected models are standardised: their prior mean is each task's mean "
                  "of y. 2-D Navigation's signal is the reward, y = r, as in the paper.)"]
    lines += ["", "The models, and why they were chosen:", ""]
    for domain, r in rows:
        record = r.get("observation_model")
        if record is None:
            continue
        selection = _with_candidates(domain, record.get("selection") or {})
        text = (f"- {display_name(domain)}, {_SETTING_NAMES[_model_setting(r)]}: "
                f"{record['likelihood'].upper()} `{_config_text(record['config'])}` on "
                f"{record['samples']} samples per task, `{r['config']['command']}`")
        if selection.get("candidates"):
            text += ". " + _selection_text(selection)
        lines.append(text + ".")
    return lines + [""]


def _predicts_difference(domain: str) -> bool:
    """Whether the committed library ``zoo/<domain>`` predicts s' - s (its signal's ``delta``)."""
    path = ZOO / domain / "manifest.json"
    if not path.exists():
        return False
    signal = json.loads(path.read_text()).get("signal", {})
    return bool(signal.get("delta")) and "next_observation" in signal.get("targets", ())


def _zoo_selection(domain: str) -> dict | None:
    """The observation-model record of the committed library ``zoo/<domain>``, if any."""
    path = ZOO / domain / "results.json"
    if not path.exists():
        return None
    return json.loads(path.read_text()).get("observation_model")


def _with_candidates(domain: str, selection: dict) -> dict:
    """``selection`` with its candidates' scores: a run's record made before they were copied
    into it reads them from the committed library's record of the same choice."""
    if not selection or selection.get("candidates"):
        return selection
    zoo = _zoo_selection(domain)
    if not zoo or zoo.get("chosen") != selection.get("chosen"):
        return selection
    from torchrl_bpr.likelihoods.selection import candidate_summaries

    return {**selection, "candidates": candidate_summaries(zoo)}


def _selection_text(selection: dict) -> str:
    """The choice, from the candidates' scores: the chosen one, the runner-up among the
    eligible, and those left out for identifying less."""
    cands = [c for c in selection["candidates"] if c["score"] is not None]
    best = next(c for c in cands if c["name"] == selection["chosen"]["name"])
    text = (f"Chosen: {best['name']}, which identifies {100 * best['correct_rate']:.0f}% of "
            f"the held-out 10-step windows with a held-out log-likelihood of "
            f"{best['score']:.3f} nats per transition")
    others = sorted((c for c in cands if c["eligible"] and c is not best),
                    key=lambda c: -c["score"])
    if others:
        text += f" (next: {others[0]['name']}, {others[0]['score']:.3f})"
    out = [c for c in cands if not c["eligible"]]
    if out:
        text += "; left out for identifying less: " + ", ".join(
            f"{c['name']} ({100 * c['correct_rate']:.0f}%, {c['score']:.3f})" for c in out)
    return text


def _config_text(config: dict) -> str:
    """The settings that differ from the defaults of their config class."""
    from torchrl_bpr.likelihoods import GPConfig, MLPConfig

    cls = GPConfig if "lengthscale" in config else MLPConfig
    default = cls().to_dict()
    changed = {k: v for k, v in config.items() if default.get(k) != v}
    return json.dumps(changed) if changed else "defaults (the paper's)"


def novelty_section() -> list[str]:
    """The novelty tests measured without training: learning phases they would start on the
    near targets (the library suffices) and the far ones."""
    runs = []
    for path in sorted(RESULTS.glob("novelty-*/*/results.json")):
        r = json.loads(path.read_text())
        r["_dir"] = path.parent.relative_to(DOCS).as_posix()
        runs.append(r)
    if not runs:
        return []
    order = {d: i for i, d in enumerate(BUILTIN_NAMES)}
    runs.sort(key=lambda r: (order.get(r["domain"], len(order)), r["target_set"] != "near"))
    tests = [k for k in ("threshold", "performance", "likelihood", "combined")
             if any(k in r["detection"] for r in runs)]
    lines = [
        "## When a learning phase starts: the novelty tests on near and far targets", "",
        cite(*(_file(r) for r in runs)), "",
        "`recipes/continual.py --detect-only` plays the reuse episodes of every (target, trial) "
        "once and replays each novelty test over them (nothing differs between the tests "
        "before the first learning phase), without training. *threshold*: the mean return of "
        "the last 2 episodes below U_min - margin (`TaskFamily.novelty_margin`). *performance*: "
        "after a first episode of burn-in, the mean return of the last 2 episodes below the "
        "settled source's own-task mean - z x its spread, z and the spread floor set from the "
        "sources' own returns only (`torchrl_bpr.continual`, docs/concepts.md). *likelihood*: "
        "after the burn-in, the mean per-step log-likelihood of the last 2 episodes under the "
        "settled source's model below the q-quantile of that source's own-task windows, less "
        "half the least drop a source's own episodes suffer under another source's model; "
        "*combined*: performance or likelihood (the `novelty-likelihood-*` rows; a `-` where "
        "a run predates the test). On the near "
        "targets the library suffices (no phase should start); on the far ones every run "
        "should start one where the library's best policy falls below the sources' own level.",
        "",
        "| Domain | targets | " + " | ".join(f"{t} test: phases / runs (episode)" for t in tests)
        + " | command |",
        "|---|---|" + "---|" * len(tests) + "---|",
    ]
    for r in runs:
        cells = []
        for t in tests:
            d = r["detection"].get(t)
            if d is None:
                cells.append("-")
                continue
            after = sorted(set(x for x in d["detected_after"] if x is not None))
            cells.append(f"{d['learning_phases']} / {d['runs']}"
                         + (f" (after {', '.join(map(str, after))})" if after else ""))
        lines.append(f"| {display_name(r['domain'])} | {r['target_set']} | " + " | ".join(cells)
                     + f" | `{r['config']['command']}` |")
    return lines + [
        "", "The commands wrote to `/tmp/nov/...`; their files are copied to the folders cited "
        "above. CartPole's far target -8 is not new to this library: after the first episode the "
        "policy of source -5 balances there as at home (the per-episode returns in the file), so "
        "the performance test rightly stays quiet on it, while the threshold test fired there "
        "only through the first episode in its window. On LunarLander the belief settles on "
        "source 2, whose own-task return is itself unreliable (its spread in the file's "
        "`novelty.performance.own_std`), so the performance test's bound lies low and misses "
        "both far targets; both tests fire on some near targets where the library's reuse "
        "scores far below the sources' own level. The likelihood test's drop grows with the "
        "square of the dynamics' change under CartPole's GP models (about 500 nats a step "
        "half a unit of force off a source, 2 x 10^4 at the far targets, 2 x 10^5 between the "
        "two sources), so half the sources' gap lies above both far targets and the test "
        "misses +8, which the performance test finds; on 2-D Navigation it stays quiet on "
        "every near target and fires on every far one. On Ant-Navigation one of the "
        "performance test's two near-target phases comes from a run whose belief settles on "
        "a wrong source, source 2, for the whole run (on source 1's own task (1, -1, gear "
        "100); its episodes return -203 to -304): the models rank source 2's first over the "
        "first episode, and the library as played there does fall far below source 1's own "
        "level, so that phase is the models' miss, not the test's; the other is two poor "
        "episodes in a row of the right source (-132 and -275 on (-1.1, -1.1, gear 190)). "
        "Ant's far targets start a phase in every run under the performance test; the "
        "likelihood test misses three of the twelve. On the sources' own tasks "
        "(`benchmarks/novelty_sources.py`: each source task as the target, and each source "
        "left out of the library) no test raised a false alarm and the performance, "
        "likelihood and combined tests found every left-out source on both domains, so the "
        "performance test stays the default.", ""]


def belief_rule_section() -> list[str]:
    """The default evidence cap against the paper's exact rule (and a floor), per domain."""
    default, paper, floor = _by_domain("reuse"), _by_domain("paper-rule"), _by_domain("floor")
    lines = [
        "## The belief's protection against one bad reading", "",
        cite(*(_file(r) for kind in (default, paper, floor) for r in kind.values())), "",
        "By default the belief caps the evidence of one step at 100 nats (`BeliefTransform`'s",
        "`evidence_cap`; docs/robustness.md), so that one outlier reading cannot rule the true",
        "task out; the paper's rule has no cap. Ours, on the near targets, under each rule. "
        + over_sentence([(display_name(r["domain"]), r, r["methods"]["ours"])
                         for kind in (default, paper, floor) for r in kind.values()]), "",
        "| Domain | belief rule | ours | identification steps (median) | correct source | "
        "same numbers as the default | command |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = ("mean_return", "stderr", "per_episode_mean", "identification_steps_median",
            "correct_source_rate")
    for domain, r in default.items():
        name = display_name(domain)
        lines.append(f"| {name} | {_belief_rule(r)} | " + " | ".join(_ours_cells(r))
                     + f" | - | `{r['config']['command']}` |")
        for other in (paper.get(domain), floor.get(domain)):
            if other is None:
                continue
            same = all(other["methods"]["ours"].get(k) == r["methods"]["ours"].get(k)
                       for k in keys)
            lines.append(f"| {name} | {_belief_rule(other)} | " + " | ".join(_ours_cells(other))
                         + f" | {'yes' if same else 'no'} | `{other['config']['command']}` |")
    not_rerun = [display_name(d) for d, r in default.items()
                 if _before_cap(r["config"])]
    if not_rerun:
        lines += ["", f"Not rerun with the cap: {', '.join(not_rerun)} (their libraries are not "
                  "committed; the reuse rows above were made under the paper's rule)."]
    lines += ["", "With the library's earlier Gaussian GP models of 2-D Navigation, whose steps "
              "carried 10^4 nats, the floor-nav2d and reuse-nav2d commands above gave ours "
              f"{EARLIER['nav2d_gaussian_floor']['value']:.2f} with the floor against "
              f"{EARLIER['nav2d_gaussian_default']['value']:.2f} with the default cap (commit "
              "3e937ef's `docs/results/floor-nav2d/results.json` and "
              "`docs/results/reuse-nav2d/results.json`): the floor caps how far the true task can "
              "lead, so one strong misleading step took the lead from it; evidence caps of 30, "
              "100 and 300 nats left every number of that run unchanged."]
    return lines + [""]


def warm_start_section() -> list[str]:
    """Learning phases from the library's best policy against from scratch, on the sources
    alone (``recipes/warm_start.py``)."""
    runs = load("warm-start")
    if not runs:
        return []
    lines = ["## Learning phases: from the library's best policy or from scratch", "",
             cite(*(_file(r) for r in runs)), "",
             "Leave one out on the sources: each source task is the new task of a library of the "
             "other sources, its bar the best other policy's mean return there. A learning phase "
             "trains until its policy beats the bar and solves the task (the continual "
             "learner), from scratch (*cold*) or from the best other policy's weights (*warm*: "
             "DQN's whole Q-network, TD3's actor), with the same seed. *Frames*: what the phase "
             "trained, in the learner's steps; *first above the bar*: the first in-run "
             "evaluation above it.", "",
             "| family | start | runs | median frames | mean frames | median first above the bar "
             "| beat the bar | solved | mean training s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for start in ("cold", "warm"):
            m = r["summary"].get(start)
            if m is None:
                continue
            first = m["median_first_frame_above_bar"]
            first = "never" if first is None else f"{first:.0f}"
            if m["never_above_bar"]:
                first += f" ({m['never_above_bar']} never)"
            lines.append(
                f"| {display_name(r['domain'])} | {start} | {m['runs']} | "
                f"{m['median_trained_frames']:.0f} | {m['mean_trained_frames']:.0f} | {first} | "
                f"{100 * m['beats_bar_rate']:.0f}% | {100 * m['solved_rate']:.0f}% | "
                f"{m['mean_train_wall_seconds']:.0f} |")
        summary = r["summary"]
        lines += ["", f"{display_name(r['domain'])}, `{r['command']}`: of {summary['pairs']} "
                  f"pairs, the warm phase trained fewer frames in {summary['warm_fewer_frames']} "
                  f"and more in {summary['warm_more_frames']}.", ""]
    return lines + WARM_START_NOTE


#: What the warm-start measurement decided (``TrainerLearner.warm_start``'s default).
WARM_START_NOTE = [
    "A warm phase never trained fewer frames than its cold pair, so the learning phases start "
    "from scratch by default (`recipes/continual.py` without `--warm-start`). On CartPole "
    "both starts beat the bar at the first in-run evaluation, but the learner's first check "
    "comes after the whole first budget (40k frames), and there two of the four warm DQN "
    "runs (whose epsilon-greedy exploration starts at 1, as a cold run's) did not solve the "
    "task and trained on to the frame cap, one ending below the bar. LunarLander's warm start (TD3: the actor alone, the critics fresh) is not measured "
    "yet.", ""]


def page() -> str:
    lines = [
        "# Results", "",
        "Generated by `python docs/make_results.py` from the `results.json` files in",
        "`docs/results/`; do not edit by hand. Each table names the command that made it.", "",
        "The paper's numbers are printed as the paper gives them, mean +- a spread. The paper "
        "calls that spread a standard error, which its CartPole numbers rule out (the "
        "sample-size section, CartPole, gives the arithmetic), so read it as a standard "
        "deviation. Our +- is a standard error over distinct runs throughout.", "",
    ]
    lines += reuse_section(load("reuse"))
    lines += observation_model_section()
    lines += belief_rule_section()
    lines += sample_size_section(load("size"))
    lines += novelty_section()
    lines += continual_section(load("continual"))
    lines += warm_start_section()
    lines += sources_section()
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    text = page()
    if args.check:
        if not PAGE.exists() or PAGE.read_text() != text:
            print("docs/results.md is out of date: run python docs/make_results.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
