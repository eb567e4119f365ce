"""Env steps per second of the full policy-reuse loop, in a torchrl ``Collector`` and in the
harness's raw-tensor episode loop, against the same env driven by one fixed source policy in a
``Collector``, in one run.

    python benchmarks/reuse_loop.py --out benchmarks/results/reuse_loop.json

For each domain (nav2d, cartpole, lunarlander, ant) and env batch size B (one env from
:func:`torchrl_bpr.envs.make` for B = 1; the harness's vectorised
:func:`~torchrl_bpr.experiments.make_batched_env` of B copies of the target task for B > 1):

- ``reuse``: env + :class:`~torchrl_bpr.BeliefTransform` (``carry_over=True``, as the method's
  Algorithm 1) + :class:`~torchrl_bpr.BPRActorSelector` over a library of n source policies, in
  a ``Collector``, with GP models (``model="gp"``, N samples per task) and with MLP models
  (``model="mlp"``);
- ``reuse_fast``: the same method ("ours", :class:`~torchrl_bpr.baselines.BeliefSelector`,
  which builds that transform and selector) in the harness's episode loop
  (:func:`~torchrl_bpr.rollout.play_episodes` with ``fast=True``, on
  :func:`~torchrl_bpr.experiments.make_batched_env` of B copies of the target, B = 1 included),
  recording the policy indices and beliefs as the harness does;
- ``reuse_no_math``: the ``reuse`` loop with the transform's likelihood and Bayes step replaced
  by nothing (the belief stays the prior): the cost of the transform design's plumbing alone,
  the ceiling of the ``reuse`` row;
- ``fixed_policy``: the same env and target task, no transform, driven by one of those source
  policies in a ``Collector`` (the one the selector picked most often in the warm-up runs, so
  that both loops see the same kind of trajectories and about as many resets).

The library is synthetic, so that the benchmark needs no trained zoo: random-weight
:func:`~torchrl_bpr.make_policy` policies of each domain's dims and architecture, GP models on N
transitions collected with those policies in their source tasks
(:func:`~torchrl_bpr.trainers.collect_transitions`), MLP models fitted on the same data with a
few steps (:meth:`~torchrl_bpr.MLPTransitionLikelihood.from_datasets`). Per-step cost does not
depend on how good the models or policies are.

Every row has the median steps/s over the repeats (all loops' runs interleaved, their order
rotated, so a load change on a shared machine hits all of them), ``ratio_vs_fixed`` (reuse /
fixed; target >= 0.8 at B = 1 and >= 0.9 for B > 1), and a per-frame ``breakdown_ms`` (a frame
is one step of one env of the batch) from one instrumented run: the env step (the base env's
``_step``; the sub-envs' step in the harness loop), the belief update (``BeliefTransform._step``,
or its ``_update`` in the harness loop) and within it the likelihood call, the policy call (the
selector) and within it the chosen source policy, and ``other`` = the rest of the loop's step
(transform plumbing, resets, tensordict bookkeeping, the harness's records). The instrumented
run's own total (``breakdown_ms["total"]``) sits beside the timed ``ms_per_step``, so the
timers' overhead shows. ``--clock thread`` (default) times by the thread's CPU clock
(``time.thread_time``: the loops are single-threaded, and the time the process waits for a core
on a shared machine does not count); ``--clock wall`` by ``time.perf_counter``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from collections import Counter
from pathlib import Path

import torch
import torchrl
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from torchrl_bpr import (
    BeliefTransform,
    BPRActorSelector,
    GPTransitionLikelihood,
    MLPTransitionLikelihood,
    envs,
    make_policy,
    rollout,
)
from torchrl_bpr.baselines import BeliefSelector
from torchrl_bpr.experiments import cli, make_batched_env
from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.presets import domain_help
from torchrl_bpr.selector import _PolicyActions
from torchrl_bpr.sources import transition_signal
from torchrl_bpr.trainers import collect_transitions

DOMAINS = ("nav2d", "cartpole", "lunarlander", "ant")  # the default selection (any family runs)
FULL = dict(num_tasks=4, gp_samples=200, mlp_cells=(256, 256), mlp_steps=200, mlp_samples=200,
            frames=3000, frames_per_batch=100, warmup_frames=300, repeats=5, policy_cells=None,
            batches=(1, 16))
QUICK = dict(num_tasks=2, gp_samples=20, mlp_cells=(16,), mlp_steps=2, mlp_samples=20,
             frames=40, frames_per_batch=20, warmup_frames=20, repeats=1, policy_cells=(16,),
             batches=(1, 2))
TARGET_RATIO = {1: 0.8}  # reuse / fixed at B = 1; TARGET_RATIO_BATCHED for B > 1
TARGET_RATIO_BATCHED = 0.9
CLOCKS = {"thread": time.thread_time, "wall": time.perf_counter}
_clock = CLOCKS["thread"]


def target_ratio(B: int) -> float:
    return TARGET_RATIO.get(B, TARGET_RATIO_BATCHED)


# -- the synthetic library -------------------------------------------------------------------
def policy_config(domain: str, env, cells) -> dict:
    info = envs.get_domain(domain)
    if info.discrete_actions:
        return {"kind": "qvalue", "observation_dim": info.observation_dim,
                "num_actions": info.action_dim, "num_cells": list(cells)}
    space = env.action_spec_unbatched.space
    return {"kind": "deterministic", "observation_dim": info.observation_dim,
            "action_dim": info.action_dim, "low": [float(x) for x in space.low],
            "high": [float(x) for x in space.high], "num_cells": list(cells)}


def build_library(domain: str, cfg: dict, seed: int = 0):
    """(signal, policies, GP likelihood, MLP likelihood, target task) of a synthetic library."""
    info = envs.get_domain(domain)
    signal = transition_signal(domain)
    probe = envs.make(domain, **info.sources[0])
    # The family's source-policy architecture (what its libraries hold).
    pcfg = policy_config(domain, probe, cfg["policy_cells"] or info.training.num_cells)
    probe.close()
    policies, datasets = [], []
    for j in range(cfg["num_tasks"]):
        torch.manual_seed(seed + j)
        policy = make_policy(pcfg).eval()
        source = info.sources[j % len(info.sources)]
        n = max(cfg["gp_samples"], cfg["mlp_samples"])
        data = collect_transitions(functools.partial(envs.make, domain, **source), policy, n,
                                   seed=seed + j)
        policies.append(policy)
        datasets.append(data)
    gp = GPTransitionLikelihood.from_datasets(signal, [d[: cfg["gp_samples"]] for d in datasets])
    mlp = MLPTransitionLikelihood.from_datasets(
        signal, [d[: cfg["mlp_samples"]] for d in datasets], num_cells=cfg["mlp_cells"],
        steps=cfg["mlp_steps"], batch_size=64)
    return signal, policies, gp, mlp, info.near_targets[0]


# -- the loops -------------------------------------------------------------------------------
class NoMathBelief(BeliefTransform):
    """The transform with its math removed: the step keeps the belief (the prior) and writes
    zero log-likelihoods, through all of the transform's plumbing."""

    def _update(self, belief, observation, action, reward=None, next_observation=None):
        return belief, torch.zeros_like(belief)


def make_env(domain, target, likelihood=None, seed=0, num_envs=1, transform_class=None):
    """B = 1: :func:`torchrl_bpr.envs.make`; B > 1: the harness's vectorised batch of B copies."""
    if num_envs == 1:
        env = envs.make(domain, **target, seed=seed)
    else:
        env = make_batched_env(domain, [target] * num_envs, seed=seed)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    transform = None
    if likelihood is not None:
        transform = (transform_class or BeliefTransform)(likelihood, carry_over=True)
        env.append_transform(transform)
    return env, transform


def _frames_per_batch(cfg, num_envs):
    """``frames_per_batch`` rounded to a multiple of the batch (the collector needs one)."""
    return num_envs * max(1, round(cfg["frames_per_batch"] / num_envs))


def run(env, policy, cfg, num_envs=1, on_timed_start=None) -> dict:
    """Frames/s of ``policy`` on ``env`` in a Collector, after ``warmup_frames`` untimed frames.

    A frame is one step of one env of the batch (B frames per batched step).
    """
    fpb = _frames_per_batch(cfg, num_envs)
    collector = Collector(env, policy, frames_per_batch=fpb, total_frames=-1,
                          auto_register_policy_transforms=False)
    it = iter(collector)
    try:
        for _ in range(max(1, cfg["warmup_frames"] // fpb)):
            next(it)
        batches = max(1, cfg["frames"] // fpb)
        episodes, index = 0, Counter()
        if on_timed_start is not None:
            on_timed_start()
        t0, wall0 = _clock(), time.perf_counter()
        for _ in range(batches):
            batch = next(it)
            episodes += int(batch["next", "done"].sum())
            if "policy_index" in batch.keys():
                index.update(batch["policy_index"].reshape(-1).tolist())
        seconds, wall = _clock() - t0, time.perf_counter() - wall0
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    frames = batches * fpb
    return dict(steps_per_s=frames / seconds, frames=frames, seconds=seconds, wall_seconds=wall,
                episodes=episodes, policy_index_counts={str(k): v for k, v in sorted(index.items())})


def run_fast(domain, target, likelihood, policies, cfg, num_envs=1, on_timed_start=None) -> dict:
    """Frames/s of "ours" in the harness's raw-tensor episode loop (``play_episodes(fast=True)``)
    on ``make_batched_env`` of ``num_envs`` copies of the target, after ``warmup_frames``
    untimed frames; the timed window ends at the first episode end after ``frames`` frames."""
    env = make_batched_env(domain, [target] * num_envs, seed=0)
    stats: dict = {}
    loop = rollout.play_episodes(env, BeliefSelector(policies, likelihood), 10**9, fast=True,
                                 stats=stats, max_iterations=10**9)
    t0 = wall0 = f0 = None
    episodes, index = 0, Counter()
    try:
        for ended in loop:
            if t0 is None:
                if stats["executed_steps"] >= cfg["warmup_frames"]:
                    if on_timed_start is not None:
                        on_timed_start()
                    t0, wall0, f0 = _clock(), time.perf_counter(), stats["executed_steps"]
                    it0 = stats["iterations"]
                continue
            episodes += len(ended)
            for e in ended:  # the policy of each step in the window (of the ended episodes)
                index.update(e.policy_index[max(0, it0 - e.first_step):].tolist())
            if stats["executed_steps"] - f0 >= cfg["frames"]:
                break
        seconds, wall = _clock() - t0, time.perf_counter() - wall0
    finally:
        loop.close()
    if not stats["fast"]:
        raise RuntimeError("the harness loop did not run its raw-tensor step")
    frames = stats["executed_steps"] - f0
    return dict(steps_per_s=frames / seconds, frames=frames, seconds=seconds, wall_seconds=wall,
                episodes=episodes, policy_index_counts={str(k): v for k, v in sorted(index.items())})


class _Timer:
    """Wraps a bound method on its instance and adds up the seconds spent in it."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._patched: list[tuple[object, str]] = []
        self._classes: list[tuple[type, str, object]] = []

    def wrap(self, obj, name: str, label: str) -> None:
        inner = getattr(obj, name)
        self.seconds.setdefault(label, 0.0)

        object.__setattr__(obj, name, self._timed(inner, label))  # shadows the method
        self._patched.append((obj, name))

    def wrap_class(self, cls, name: str, label: str) -> None:
        """Times ``cls.name`` for every instance (restored by :meth:`restore`)."""
        inner = cls.__dict__[name]
        self.seconds.setdefault(label, 0.0)
        setattr(cls, name, self._timed(inner, label))
        self._classes.append((cls, name, inner))

    def _timed(self, inner, label):
        def timed(*args, **kwargs):
            t = _clock()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[label] += _clock() - t

        return timed

    def zero(self) -> None:
        self.seconds = dict.fromkeys(self.seconds, 0.0)

    def restore(self) -> None:
        for obj, name in self._patched:
            object.__delattr__(obj, name)
        self._patched.clear()
        for cls, name, inner in self._classes:
            setattr(cls, name, inner)
        self._classes.clear()


def profile(env, policy, cfg, num_envs=1, transform=None) -> dict:
    """ms per frame of each part of the loop, from one run with timers on the parts."""
    timer = _Timer()
    timer.wrap(env.base_env, "_step", "env_step")
    timer.wrap(policy, "forward", "policy")
    if transform is not None:
        timer.wrap(transform, "_step", "belief_update")
        timer.wrap(transform.likelihood, "_log_likelihood_xy", "likelihood")
        timer.wrap(policy._actions, "policy_action", "source_policy")
    try:
        result = run(env, policy, cfg, num_envs, on_timed_start=timer.zero)
    finally:
        timer.restore()
    return _per_frame(timer, result)


def profile_fast(domain, target, likelihood, policies, cfg, num_envs=1) -> dict:
    """:func:`profile` of the harness loop: timers on the sub-envs' step, the transform's
    update, the likelihood, the selector's step (index and actions) and the source policies."""
    timer = _Timer()
    timer.wrap_class(rollout.fast._SubEnvs, "step", "env_step")
    timer.wrap_class(rollout.fast._FastActor, "__call__", "policy")
    timer.wrap_class(BeliefTransform, "_update", "belief_update")
    timer.wrap(likelihood, "_log_likelihood_xy", "likelihood")
    timer.wrap_class(_PolicyActions, "policy_action", "source_policy")
    try:
        result = run_fast(domain, target, likelihood, policies, cfg, num_envs,
                          on_timed_start=timer.zero)
    finally:
        timer.restore()
    return _per_frame(timer, result)


def _per_frame(timer, result) -> dict:
    frames = result["frames"]
    ms = {k: 1e3 * v / frames for k, v in timer.seconds.items()}
    total = 1e3 / result["steps_per_s"]
    ms["other"] = total - ms["env_step"] - ms["policy"] - ms.get("belief_update", 0.0)
    ms["total"] = total
    return {k: round(v, 4) for k, v in ms.items()}


def _env_for(domain, target, models, num_envs, kind=None, transform_class=None):
    return make_env(domain, target, models.get(kind), num_envs=num_envs,
                    transform_class=transform_class)


#: The runs of one (domain, B), interleaved: (row method, model).
RUNS = (("fixed_policy", None), ("reuse", "gp"), ("reuse", "mlp"), ("reuse_fast", "gp"),
        ("reuse_fast", "mlp"), ("reuse_no_math", None))


def bench_domain(domain: str, cfg: dict, out: list) -> None:
    signal, policies, gp, mlp, target = build_library(domain, cfg)
    models = {"gp": gp, "mlp": mlp}
    for B in cfg["batches"]:
        env_for = functools.partial(_env_for, domain, target, models, B)

        # Warm-up runs of the reuse loops; they also pick the fixed policy (the most selected).
        picked = Counter()
        for kind in models:
            env, _ = env_for(kind)
            counts = run(env, BPRActorSelector(policies), cfg, B)["policy_index_counts"]
            picked.update({int(k): v for k, v in counts.items()})
            run_fast(domain, target, models[kind], policies, dict(cfg, frames=cfg["warmup_frames"]),
                     B)
        fixed_index = picked.most_common(1)[0][0]
        fixed = policies[fixed_index]

        def one(method, model):
            if method == "fixed_policy":
                return run(env_for()[0], fixed, cfg, B)
            if method == "reuse":
                return run(env_for(model)[0], BPRActorSelector(policies), cfg, B)
            if method == "reuse_fast":
                return run_fast(domain, target, models[model], policies, cfg, B)
            return run(env_for("gp", NoMathBelief)[0], BPRActorSelector(policies), cfg, B)

        runs = {key: [] for key in RUNS}
        for r in range(cfg["repeats"]):
            shift = r % len(RUNS)
            for key in RUNS[shift:] + RUNS[:shift]:  # rotate the order between repeats
                runs[key].append(one(*key))

        breakdown = {("fixed_policy", None): profile(env_for()[0], fixed, cfg, B)}
        for kind in models:
            env, transform = env_for(kind)
            breakdown["reuse", kind] = profile(env, BPRActorSelector(policies), cfg, B, transform)
            breakdown["reuse_fast", kind] = profile_fast(domain, target, models[kind], policies,
                                                         cfg, B)
        env, transform = env_for("gp", NoMathBelief)
        breakdown["reuse_no_math", None] = profile(env, BPRActorSelector(policies), cfg, B,
                                                   transform)

        base = dict(domain=domain, n=cfg["num_tasks"], x_dim=signal.input_dim,
                    y_dim=signal.target_dim, B=B, frames_per_batch=_frames_per_batch(cfg, B),
                    target=target)
        fixed_sps = statistics.median(x["steps_per_s"] for x in runs["fixed_policy", None])
        for (method, model), rs in runs.items():
            sps = statistics.median(x["steps_per_s"] for x in rs)
            row = dict(base, method=method, model=model,
                       steps_per_s=sps, ms_per_step=1e3 / sps,
                       steps_per_s_runs=[round(x["steps_per_s"], 1) for x in rs],
                       wall_steps_per_s=statistics.median(x["frames"] / x["wall_seconds"]
                                                          for x in rs),
                       frames_per_run=rs[-1]["frames"],
                       episodes_per_run=[x["episodes"] for x in rs],
                       breakdown_ms=breakdown[method, model])
            if method == "fixed_policy":
                row["fixed_policy_index"] = fixed_index
            else:
                if model == "gp":
                    row["gp_samples"] = cfg["gp_samples"]
                elif model == "mlp":
                    row["mlp_cells"] = list(cfg["mlp_cells"])
                row["ratio_vs_fixed"] = sps / fixed_sps
                row["ratio_vs_fixed_runs"] = [round(x["steps_per_s"] / f["steps_per_s"], 3)
                                              for x, f in zip(rs, runs["fixed_policy", None])]
                row["target_ratio"] = target_ratio(B)
                row["meets_target"] = row["ratio_vs_fixed"] >= row["target_ratio"]
                row["policy_index_counts"] = rs[-1]["policy_index_counts"]
            out.append(row)
            print(_fmt(row), flush=True)


def _fmt(r):
    name = r["method"] if r["model"] is None else f"{r['method']}/{r['model']}"
    ratio = f"  x{r['ratio_vs_fixed']:.2f}" if "ratio_vs_fixed" in r else ""
    parts = " ".join(f"{k}={v:.3f}" for k, v in r["breakdown_ms"].items())
    return (f"{r['domain']:>11} B={r['B']:>2} {name:>18} {r['steps_per_s']:9.1f} steps/s{ratio:>8}  "
            f"[ms/step {parts}]")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--domains", nargs="+", type=cli.domain, default=list(DOMAINS),
                   help=domain_help())
    p.add_argument("--frames", type=int, default=None, help="timed frames per run")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--batches", type=int, nargs="+", default=None, help="env batch sizes B")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="thread",
                   help="the timing clock: the thread's CPU time (default) or wall time")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    global _clock
    _clock = CLOCKS[args.clock]
    cfg = dict(QUICK if args.quick else FULL)
    for key in ("frames", "repeats", "batches"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for domain in args.domains:
        bench_domain(domain, cfg, rows)
    result = benchmark_record(
        "reuse_loop", argv, started=t0, quick=args.quick, threads=args.threads,
        clock=args.clock, load_average=[round(x, 2) for x in os.getloadavg()],
        cpus=os.cpu_count(),
        config={k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()},
        torchrl=torchrl.__version__, rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
