"""What the experiment recipes share: loading a library and targets, the ``results.json`` shape
(``docs/results_format.md``), and the paper-style tables.

Each experiment's ``results.json`` is assembled here from its runs: :func:`reuse_results`
(with :func:`belief_record`) and :func:`sample_size_results`; the continual experiment's is
:func:`torchrl_bpr.experiments.continual_trials.continual_results`. :func:`format_reuse_tables` and
:func:`format_sample_size_tables` print them as the paper's tables.

Examples:
    >>> from torchrl_bpr.experiments.results import format_method_table
    >>> print(format_method_table({"nav2d": {"ours": {"mean_return": -55.3, "stderr": 1.6}}}))
    Method         | Our method
    ---------------+--------------
    2-D Navigation | -55.30 ± 1.60
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

from .. import envs
from .._io import atomic_torch_save, atomic_write_text, inside, load_torch, sha256_file
from .._machine import host_info
from ..belief import BeliefConfig
from ..library import PolicyLibrary
from ..presets import recorded_family, same_family
from .reuse import run_info

__all__ = [
    "TIMING_KEYS",
    "without_timings",
    "METHOD_NAMES",
    "belief_record",
    "display_name",
    "format_method_table",
    "format_reuse_tables",
    "format_row_table",
    "format_sample_size_tables",
    "load_library",
    "load_targets",
    "read_manifest",
    "read_results_file",
    "recorded_belief",
    "reuse_results",
    "sample_size_results",
    "target_params",
    "target_vectors",
    "validate_results",
    "write_results",
]

#: How the paper's tables name the methods.
METHOD_NAMES = {"pr_drl": "PR-DRL", "ops_drl": "OPS-DRL", "bpr": "BPR", "ours": "Our method",
                "oracle": "Oracle"}
#: The paper's column order (Table 1), the oracle last.
TABLE_ORDER = ("pr_drl", "ops_drl", "bpr", "ours", "oracle")

REQUIRED_TOP = {"domain": str, "recipe": str, "episodes": int, "trials": int, "targets": list,
                "methods": dict, "config": dict, "wall_seconds": (int, float)}
REQUIRED_METHOD = ("mean_return", "stderr", "per_episode_mean")
REQUIRED_OURS = ("identification_steps_median", "correct_source_rate")
#: What a method's standard error is over (``summarise_returns``); optional: files written before
#: the key existed counted every (target, trial) run, copies included.
STDERR_OVER = ("targets", "runs")


def display_name(domain: str) -> str:
    """How tables name a domain: its registered family's ``display_name``, or ``domain``
    itself (a ``"module:ATTR"`` read from a ``results.json`` is data, never imported).

    Examples:
        >>> display_name("nav2d"), display_name("not-a-family")
        ('2-D Navigation', 'not-a-family')
    """
    family = recorded_family(domain)
    return domain if family is None else family.display_name


def read_manifest(domain: str | None, path: str | os.PathLike | None = None) -> dict:
    """The manifest of the library at ``path`` (default ``zoo/<domain>``), without loading its
    files: the recipes check their flags against it before any work.

    Raises:
        FileNotFoundError: no library there, with a message saying how to train it.
        ValueError: an unreadable manifest, or a library of another domain than ``domain``
            (``None``: any).
    """
    path = Path(path) if path is not None else Path("zoo") / str(domain)
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(
            f"no source library at {path}. Train it first:\n"
            f"    python recipes/train_sources.py --domain {domain} --out {path}\n"
            "or pass --library DIR (a directory written by PolicyLibrary.save)"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{manifest_path} is corrupt: {err}") from err
    if not isinstance(manifest, dict) or not isinstance(manifest.get("tasks"), list):
        raise ValueError(f"{manifest_path} is not a policy library manifest")
    recorded = manifest.get("domain")
    if domain is not None and recorded is not None and not same_family(recorded, domain):
        raise ValueError(f"{path} holds a {recorded!r} library, not {domain!r}")
    return manifest


def load_library(domain: str, path: str | os.PathLike | None = None) -> PolicyLibrary:
    """The source library of ``domain`` (default ``zoo/<domain>``), with a message saying how to
    train it when it is missing."""
    path = Path(path) if path is not None else Path("zoo") / domain
    read_manifest(domain, path)
    library = PolicyLibrary.load(path)
    if library.domain is not None and not same_family(library.domain, domain):
        raise ValueError(f"{path} holds a {library.domain!r} library, not {domain!r}")
    return library


def load_targets(domain: str, path: str | os.PathLike | None = None,
                 default: Sequence[dict[str, Any]] | None = None) -> list[dict]:
    """The target tasks: a JSON list from ``path``, or without it ``default`` (default: the
    paper's near targets of ``domain``).

    ``path`` is a JSON file, or the JSON text itself (a string starting with ``[``, as
    ``--targets '[{"goal": [10.5, 10]}]'``). The list's entries are task dicts
    (``{"goal": [10.5, 10]}``) or flat vectors in ``TaskFamily.param_names`` order
    (``[10.5, 10]``; Ant: ``[1.1, 1.1, 60]``).

    Examples:
        >>> load_targets("nav2d", '[{"goal": [10.5, 10]}, [-7, -7.5]]')
        [{'goal': (10.5, 10)}, {'goal': (-7.0, -7.5)}]
    """
    info = envs.get_domain(domain)
    if path is None:
        return [dict(t) for t in (info.near_targets if default is None else default)]
    text = path if isinstance(path, str) and path.lstrip().startswith("[") else None
    if text is not None:
        path = "the inline JSON"  # what the messages below call it
    try:
        data = json.loads(text if text is not None else _read_small_file(Path(path)))
    except (OSError, UnicodeDecodeError, ValueError) as err:  # JSONDecodeError, digit limits
        raise ValueError(f"cannot read the target tasks from {path}: {err}") from err
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path} must hold a non-empty JSON list of target tasks")
    # The size of each parameter, from the first source task: goal -> 2, gear -> 1, ...
    sizes = [len(v) if isinstance(v, (list, tuple)) else 1
             for v in (info.sources[0][n] for n in info.param_names)]
    targets = []
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            if not isinstance(entry, list) or len(entry) != sum(sizes):
                raise ValueError(
                    f"target {i} in {path} must be a dict or a list of {sum(sizes)} numbers "
                    f"({', '.join(info.param_names)}), got {entry!r}"
                )
            task, at = {}, 0
            for name, size in zip(info.param_names, sizes):
                chunk = entry[at:at + size]
                task[name] = chunk if isinstance(info.sources[0][name], (list, tuple)) else chunk[0]
                at += size
            entry = task
        try:
            task = info.check_task(entry)
        except ValueError as err:
            raise ValueError(f"target {i} in {path}: {err}") from None
        # Vectors hold floats (a JSON 60 is the gear 60.0); a dict keeps the numbers it gives.
        if not isinstance(data[i], dict):
            task = {k: tuple(map(float, v)) if isinstance(v, tuple) else float(v)
                    for k, v in task.items()}
        targets.append(task)
    return targets


#: The largest targets file :func:`load_targets` reads (a list of tasks is a few kB).
MAX_TARGETS_BYTES = 1 << 20


def _read_small_file(file: Path) -> str:
    """The text of ``file``, a regular file of at most :data:`MAX_TARGETS_BYTES` (a device
    such as ``/dev/zero`` would be read until the memory runs out)."""
    if file.exists() and not file.is_file():
        raise OSError(f"{file} is not a regular file")
    with open(file, "rb") as f:
        data = f.read(MAX_TARGETS_BYTES + 1)
    if len(data) > MAX_TARGETS_BYTES:
        raise OSError(f"{file} is over {MAX_TARGETS_BYTES} bytes: not a list of target tasks")
    return data.decode("utf-8")


def target_vectors(domain: str, targets: Sequence[dict]) -> list[list[float]]:
    """Targets as flat lists (``results.json``'s ``targets``)."""
    info = envs.get_domain(domain)
    return [list(info.as_vector(t)) for t in targets]


def target_params(domain: str, targets: Sequence[dict]) -> list[dict]:
    """Targets as parameter dicts (``results.json``'s ``target_params``): the flat vectors of
    ``targets`` do not say which number is which parameter.

    Examples:
        >>> target_params("ant", [{"goal": (1.1, 1.1), "gear": 60}])
        [{'goal': [1.1, 1.1], 'gear': 60.0}]
    """
    info = envs.get_domain(domain)
    out = []
    for task in targets:
        task = info.check_task(dict(task))
        out.append({k: [float(x) for x in v] if isinstance(v, (tuple, list)) else float(v)
                    for k, v in task.items()})
    return out


def validate_results(results: dict, *, required_methods: Sequence[str] = ()) -> None:
    """Raise ``ValueError`` listing every way ``results`` departs from the ``results.json`` shape.

    Checks the top-level keys and types, that every method has ``mean_return``, ``stderr`` and
    ``per_episode_mean`` (``episodes`` entries), that "ours" has
    ``identification_steps_median`` and ``correct_source_rate``, and that the
    ``required_methods`` are there. ``stderr_over`` (one of :data:`STDERR_OVER`) and
    ``distinct_runs`` (an int from 1 to targets x trials) are optional, for the files written
    before them, and checked where present.
    """
    problems = []
    for key, kind in REQUIRED_TOP.items():
        if key not in results:
            problems.append(f"missing {key!r}")
        elif not isinstance(results[key], kind) or isinstance(results[key], bool):
            problems.append(f"{key!r} is {type(results[key]).__name__}, expected {kind}")
    methods = results.get("methods", {})
    if isinstance(methods, dict):
        for name in required_methods:
            if name not in methods:
                problems.append(f"methods lacks {name!r}")
        for name, summary in methods.items():
            for key in REQUIRED_METHOD:
                if key not in summary:
                    problems.append(f"methods[{name!r}] lacks {key!r}")
            per_episode = summary.get("per_episode_mean")
            if isinstance(per_episode, list) and isinstance(results.get("episodes"), int) and (
                    len(per_episode) != results["episodes"]):
                problems.append(f"methods[{name!r}].per_episode_mean has {len(per_episode)} "
                                f"entries for {results['episodes']} episodes")
            over = summary.get("stderr_over")
            if over is not None and over not in STDERR_OVER:
                problems.append(f"methods[{name!r}].stderr_over is {over!r}, expected one of "
                                f"{STDERR_OVER}")
            count = summary.get("distinct_runs")
            if count is not None:
                most = (len(results["targets"]) * results["trials"]
                        if isinstance(results.get("targets"), list)
                        and isinstance(results.get("trials"), int) else None)
                if not isinstance(count, int) or isinstance(count, bool) or count < 1 or (
                        most is not None and count > most):
                    problems.append(f"methods[{name!r}].distinct_runs is {count!r}, expected an "
                                    "int from 1 to targets x trials")
            if name == "ours" or name.startswith("ours_"):
                for key in REQUIRED_OURS:
                    if key not in summary:
                        problems.append(f"methods[{name!r}] lacks {key!r}")
    targets = results.get("targets")
    if isinstance(targets, list) and not all(
            isinstance(t, list) and all(isinstance(v, (int, float)) for v in t) for t in targets):
        problems.append("targets must be a list of lists of numbers")
    params = results.get("target_params")
    if params is not None and (not isinstance(params, list) or not all(
            isinstance(t, dict) for t in params) or (
            isinstance(targets, list) and len(params) != len(targets))):
        problems.append("target_params must be a list of parameter dicts, one per target")
    if problems:
        raise ValueError("results do not have the results.json shape: " + "; ".join(problems))
    json.dumps(results, allow_nan=False)  # must be strict JSON (no NaN)


def write_results(results: dict, out_dir: str | os.PathLike, *, files: dict | None = None,
                  **validate_kwargs) -> Path:
    """Validate and write ``results`` to ``out_dir/results.json``; returns the path.

    ``files`` (``{name: object}``): data files written with :func:`torch.save` into
    ``out_dir`` *before* ``results.json``, each atomically; ``results.json`` records their
    sha256 under ``"files"``. A run killed in between leaves the new data files next to the old
    ``results.json``, whose checksums then no longer match: :func:`read_results_file` refuses
    them instead of mixing two runs. The objects must hold only tensors and plain types.
    ``results.json`` also records where it ran, ``host``
    (:func:`torchrl_bpr._machine.host_info`), which is set in ``results`` unless it has one.
    """
    validate_results(results, **validate_kwargs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results.setdefault("host", host_info())
    results = dict(results)
    if files:
        results["files"] = {
            name: {"sha256": atomic_torch_save(obj, inside(out, name, what="a results file"))}
            for name, obj in files.items()
        }
    path = out / "results.json"
    atomic_write_text(path, json.dumps(results, indent=1, allow_nan=False))
    return path


#: The results.json keys that measure time, which differ from run to run.
TIMING_KEYS = frozenset({"wall_seconds", "seconds", "stage_seconds", "fit_seconds",
                         "train_wall_seconds", "total_wall_seconds"})


def without_timings(obj, also: Sequence[str] = ("command", "executor", "host")):
    """``obj`` (a results.json, or part of one) without what may differ between two runs of the
    same experiment: its :data:`TIMING_KEYS` and the keys ``also`` (by default the command line,
    the executor's record and the machine's, ``host``), at every depth. Two runs that differ only in where their units
    ran compare equal after it."""
    if isinstance(obj, dict):
        return {k: without_timings(v, also) for k, v in obj.items()
                if k not in TIMING_KEYS and k not in also}
    if isinstance(obj, list):
        return [without_timings(v, also) for v in obj]
    return obj


def read_results_file(out_dir: str | os.PathLike, name: str):
    """The data file ``name`` that :func:`write_results` wrote next to ``results.json``.

    Checked against the sha256 that ``results.json`` records (``ValueError`` when the file is
    not recorded or belongs to another run) and loaded with ``weights_only=True``.
    """
    out = Path(out_dir)
    try:
        recorded = json.loads((out / "results.json").read_text()).get("files", {})
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(f"cannot read {out / 'results.json'}: {err}") from err
    entry = recorded.get(name) if isinstance(recorded, dict) else None
    if not isinstance(entry, dict) or "sha256" not in entry:
        raise ValueError(f"{out / 'results.json'} does not record a data file {name!r}")
    file = inside(out, name, what="a results file")
    if not file.is_file():
        raise FileNotFoundError(f"{file} is missing (recorded in {out / 'results.json'})")
    if sha256_file(file) != entry["sha256"]:
        raise ValueError(f"{file} does not match the sha256 that {out / 'results.json'} records: "
                         "it is corrupt or was written by another run (rerun the recipe)")
    return load_torch(file, f"the results file {name!r}")


def _pm(summary: dict) -> str:
    mean, err = summary.get("mean_return"), summary.get("stderr")
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    return f"{mean:.2f} ± {err:.2f}" if err is not None else f"{mean:.2f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda cells: " | ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    sep = "-+-".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def format_method_table(by_domain: dict[str, dict[str, dict]], order: Sequence[str] = TABLE_ORDER) -> str:
    """The paper's Table 1: a row per domain, a column per method, ``mean ± stderr``."""
    present = [m for m in order if any(m in methods for methods in by_domain.values())]
    header = ["Method", *(METHOD_NAMES.get(m, m) for m in present)]
    rows = [[display_name(d), *(_pm(methods[m]) if m in methods else "-" for m in present)]
            for d, methods in by_domain.items()]
    return _table(header, rows)


def format_row_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain text table (the recipes' detail tables)."""
    return _table([str(h) for h in header], [[str(c) for c in r] for r in rows])


def _experiment(recipe: str, run, methods: dict, config: dict) -> dict:
    """The keys every experiment's ``results.json`` starts with."""
    return {
        "domain": run.domain,
        "recipe": recipe,
        "episodes": run.episodes,
        "trials": run.trials,
        "targets": target_vectors(run.domain, run.targets),
        "target_params": target_params(run.domain, run.targets),
        "methods": methods,
        "config": config,
    }


def recorded_belief(config: dict) -> dict:
    """The belief settings of the run whose ``results.json`` has ``config``, in
    :meth:`BeliefConfig.to_dict <torchrl_bpr.BeliefConfig.to_dict>`'s shape, from every shape
    the files have had: ``config["belief"]`` (written now); the settings given,
    ``belief_kwargs``, with the evidence cap and the floor, ``belief_evidence_cap`` and
    ``belief_floor`` (files written before :class:`~torchrl_bpr.BeliefConfig`); and
    ``belief_kwargs`` alone (files written before the evidence cap existed, which ran the
    paper's rule: no cap).

    Examples:
        >>> recorded_belief({"belief_kwargs": {}, "belief_evidence_cap": None,
        ...                  "belief_floor": 1e-06})["floor"]
        1e-06
        >>> recorded_belief({"belief_kwargs": {}})["evidence_cap"] is None
        True
    """
    if "belief" in config:
        return {**BeliefConfig().to_dict(), **config["belief"]}
    settings = {**BeliefConfig().to_dict(), **(config.get("belief_kwargs") or {})}
    settings["evidence_cap"] = config.get("belief_evidence_cap")
    settings["floor"] = config.get("belief_floor", settings["floor"])
    return settings


def reuse_results(run, methods: dict, library: PolicyLibrary, *, library_path: str | os.PathLike,
                  threads: int, command: str, observation_model: dict | None = None) -> dict:
    """``results.json`` of the reuse recipe from its :class:`~torchrl_bpr.experiments.ReuseRun`
    and ``methods`` (its :func:`~torchrl_bpr.experiments.summarise`), without ``belief_example``,
    ``figures`` and ``wall_seconds``: the common keys, the run's config with the library and
    ``command``, and the per-target facts (:func:`~torchrl_bpr.experiments.run_info`)."""
    config = {**run.config, "library": str(library_path), "library_tasks": library.names,
              "threads": threads, "command": command}
    extra = {"observation_model": observation_model} if observation_model else {}
    return {**_experiment("reuse", run, methods, config), **extra, **run_info(run)}


def belief_record(run, library: PolicyLibrary, target: int) -> tuple[dict, dict]:
    """The method's belief trajectories: ``(belief_example, beliefs.pt payload)``, the first
    being trial 0 on target ``target`` (its steps, episode by episode), the second every run's
    (float32 beliefs, episode and policy indices, correct sources)."""
    log = run.logs["ours"]
    r = target * run.trials
    keep = log.episode[r] >= 0
    vectors = target_vectors(run.domain, run.targets)
    example = {
        "target": vectors[r // run.trials], "trial": 0, "source_names": library.names,
        "correct_source": int(run.run_correct[r]), "belief": log.belief[r][keep].tolist(),
        "episode": log.episode[r][keep].tolist(),
    }
    payload = {
        "belief": log.belief.float(), "episode": log.episode, "policy_index": log.policy_index,
        "correct_source": run.run_correct, "targets": vectors, "trials": run.trials,
    }
    return example, payload


def sample_size_results(run_config: dict, methods: dict, info: dict, library: PolicyLibrary, *,
                        domain: str, targets: Sequence[dict], sizes: Sequence[int],
                        library_path: str | os.PathLike, threads: int, command: str,
                        observation_model: dict | None = None) -> dict:
    """``results.json`` of the sample-size recipe, from
    :func:`~torchrl_bpr.experiments.sample_size_experiment`'s ``(methods, info, config)``,
    without ``figures`` and ``wall_seconds``: the common keys, ``sample_sizes``, the config
    with the likelihood settings (``observation_model``'s, as
    :func:`~torchrl_bpr.experiments.run_observation_model` records them, else the library's), and
    the oracle run's per-target facts."""
    kind = (observation_model or {}).get("likelihood", library.likelihood_kind)
    settings = (observation_model or {}).get("config", library.likelihood_config.to_dict())
    extra = {"observation_model": observation_model} if observation_model else {}
    return {
        "domain": domain,
        "recipe": "sample_size",
        "episodes": run_config["episodes"],
        "trials": run_config["trials"],
        "targets": target_vectors(domain, targets),
        "target_params": target_params(domain, targets),
        "sample_sizes": list(sizes),
        "methods": methods,
        "config": {**run_config, "methods": list(methods), "sizes": list(sizes),
                   "library": str(library_path), "library_tasks": library.names,
                   "likelihood": kind, "likelihood_config": settings,
                   "threads": threads, "command": command},
        **extra,
        **info,
    }


def format_reuse_tables(domain: str, methods: dict[str, dict]) -> str:
    """The paper's Table 1 row of ``domain`` and a detail table per method (mean, stderr, CI,
    std, correct-policy steps, identification, seconds)."""
    rows = []
    for name, s in methods.items():
        ident = s.get("identification_steps_median")
        rate = s.get("correct_source_rate")
        rows.append([
            name, f"{s['mean_return']:.2f}", f"{s['stderr']:.2f}",
            f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]", f"{s['std']:.2f}",
            f"{s['correct_policy_step_rate']:.2f}", "-" if ident is None else f"{ident:g}",
            "-" if rate is None else f"{rate:.2f}", f"{s['seconds']:.1f}",
        ])
    detail = format_row_table(["method", "mean", "stderr", "95% CI", "std",
                               "correct-policy steps", "ident. steps (median)", "correct source",
                               "seconds"], rows)
    return "\n".join(["", format_method_table({domain: methods}), "", detail])


def format_sample_size_tables(domain: str, methods: dict[str, dict], sizes: Sequence[int]) -> str:
    """The paper's Table 2 row of ``domain`` (``mean ± stderr`` per N) and a detail table."""
    cells = [f"{methods[f'ours_n{n}']['mean_return']:.2f} ± {methods[f'ours_n{n}']['stderr']:.2f}"
             for n in sizes]
    detail = format_row_table(
        ["N", "mean", "stderr", "ident. steps (median)", "correct source", "fit s", "run s"],
        [[n, f"{m['mean_return']:.2f}", f"{m['stderr']:.2f}",
          "-" if m["identification_steps_median"] is None
          else f"{m['identification_steps_median']:g}",
          f"{m['correct_source_rate']:.2f}", f"{m['fit_seconds']:.1f}", f"{m['seconds']:.1f}"]
         for n, m in ((n, methods[f"ours_n{n}"]) for n in sizes)])
    return "\n".join(["", format_row_table(["Sample size", *map(str, sizes)],
                                           [[display_name(domain), *cells]]), "", detail])
