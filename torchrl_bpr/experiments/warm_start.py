"""Warm against cold learning phases, measured on the source tasks alone (leave one out).

A continual agent's learning phase can start a new policy from the library policy that does
best on the new task (:class:`~torchrl_bpr.continual.TrainerLearner`'s ``warm_start``) or from
a fresh initialisation. Which start to make the default is decided without any target task:
each source task in turn plays the new task of a library made of the *other* sources. Its bar is
the best other policy's mean return there (as :meth:`ContinualAgent.library_best
<torchrl_bpr.continual.ContinualAgent.library_best>` measures it), and the learner trains on it
until its policy beats that bar and solves the task, once from scratch and once from the best
other policy's weights, with the same seed.

A run's record: ``trained_frames`` (the frames the learning phase took, in the learner's steps),
``first_frame_above_bar`` (the first in-run evaluation above the bar, at the trainer's
``eval_every`` resolution; ``None``: never), ``eval_return``, ``beats_bar``, ``solved`` and
``train_wall_seconds``.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import tempfile
from collections.abc import Sequence

import torch

from .. import envs
from ..continual import TrainerLearner
from ..library import PolicyLibrary
from ..rollout import evaluate_policies
from ..trainers.config import derive_seed

#: The two starts compared, in the order each pair is trained.
STARTS = ("cold", "warm")


def leave_one_out_bars(domain: str, library: PolicyLibrary, *, episodes: int, gamma: float,
                       seed: int) -> list[dict]:
    """For each source task j: the best mean return of the *other* policies on it over
    ``episodes`` episodes (``bar``) and which policy that is (``policy``)."""
    if len(library) < 2:
        raise ValueError(f"leave-one-out needs a library of 2 or more sources, got {len(library)}")
    tasks = [dict(source.params) for source in library.tasks]
    returns = evaluate_policies(domain, tasks, library, episodes=episodes, gamma=gamma,
                                seed=seed)["returns"].mean(-1)  # [tasks, policies]
    others = returns.clone()
    others.fill_diagonal_(-torch.inf)
    best = others.argmax(-1)
    return [{"task": library.names[j], "bar": float(others[j, best[j]]),
             "policy": int(best[j]), "own_return": float(returns[j, j])}
            for j in range(len(library))]


def learning_phase(learner: TrainerLearner, domain: str, task: dict, *, bar: float,
                   init_policy, seed: int) -> dict:
    """One learning phase on ``task`` that must beat ``bar``, from ``init_policy``'s weights
    (``None``: from scratch); its record (the module docstring)."""
    make_env = functools.partial(envs.make, domain, **task)
    with tempfile.TemporaryDirectory(prefix="bpr-warm-start-") as out_dir:
        learned = learner(make_env, seed=seed, out_dir=out_dir, beat=bar, init_policy=init_policy)
    first = next((h["frame"] for h in learned.history if h["eval_return"] > bar), None)
    return {
        "trained_frames": int(learned.evaluation.get("trained_frames", learned.frames)),
        "frames": int(learned.frames), "first_frame_above_bar": first,
        "eval_return": float(learned.eval_return), "beats_bar": bool(learned.eval_return > bar),
        "solved": learned.solved, "warm_started": learned.warm_started,
        "train_wall_seconds": round(float(learned.wall_seconds), 2),
        "history": [{"frame": int(h["frame"]), "eval_return": float(h["eval_return"])}
                    for h in learned.history],
    }


def warm_start_trial(learner: TrainerLearner, domain: str, library: PolicyLibrary,
                     bars: Sequence[dict], *, trial: int, seed: int) -> list[dict]:
    """Trial ``trial``: every source task learned cold and warm (the same seed for both)."""
    runs = []
    for j, (source, bar) in enumerate(zip(library.tasks, bars)):
        phase_seed = derive_seed(seed, "learn", j, trial)
        for start in STARTS:
            cold = start == "cold"
            phase = learning_phase(
                dataclasses.replace(learner, warm_start=not cold), domain,
                dict(source.params), bar=bar["bar"], seed=phase_seed,
                init_policy=None if cold else library.policies[bar["policy"]])
            runs.append({"task": bar["task"], "trial": trial, "start": start, "seed": phase_seed,
                         **phase})
    return runs


def summarize(runs: Sequence[dict]) -> dict:
    """Per start: the median and mean frames, the median first frame above the bar (runs that
    never got there left out, and counted), the shares that beat the bar and solve, the mean
    wall time; and over the pairs, how often the warm run took fewer frames than the cold one."""
    out = {}
    for start in STARTS:
        mine = [r for r in runs if r["start"] == start]
        if not mine:
            continue
        frames = [r["trained_frames"] for r in mine]
        above = [r["first_frame_above_bar"] for r in mine if r["first_frame_above_bar"] is not None]
        out[start] = {
            "runs": len(mine), "median_trained_frames": statistics.median(frames),
            "mean_trained_frames": statistics.fmean(frames),
            "median_first_frame_above_bar": statistics.median(above) if above else None,
            "never_above_bar": len(mine) - len(above),
            "beats_bar_rate": statistics.fmean(r["beats_bar"] for r in mine),
            "solved_rate": statistics.fmean(bool(r["solved"]) for r in mine),
            "mean_train_wall_seconds": statistics.fmean(r["train_wall_seconds"] for r in mine),
        }
    pairs = {}
    for r in runs:
        pairs.setdefault((r["task"], r["trial"]), {})[r["start"]] = r
    both = [p for p in pairs.values() if set(p) == set(STARTS)]
    out["pairs"] = len(both)
    out["warm_fewer_frames"] = sum(p["warm"]["trained_frames"] < p["cold"]["trained_frames"]
                                   for p in both)
    out["warm_more_frames"] = sum(p["warm"]["trained_frames"] > p["cold"]["trained_frames"]
                                  for p in both)
    return out
