"""The compacted episode loop (finished envs leave the batch) against the full-batch loop.

Small nav2d and cartpole reuse runs of the committed ``zoo/`` libraries, every method, are run
with both loops in one process and must give the same bits: every return, discounted return,
episode length, policy index, belief (their sha256) and summary number.

``data/compaction_reference.json`` holds the same runs recorded with the full-batch loop
(``compact=False``, one thread) on an AMD EPYC CPU (AVX2)::

    python tests/test_compaction.py --out tests/data/compaction_reference.json

and a rerun is compared with it within the determinism contract's tolerance
(``docs/determinism.md``): the same policy choices, episode lengths, step counts and distinct-run
counts, the floats within ``RETURN_RTOL``; the beliefs' digests are left out, since their last
bits differ between CPUs. (The first recording, made with the full-batch loop of commit 0a092e7
on an AVX-512 CPU, agreed with a rerun on AVX2 within that tolerance except for BPR's count of
distinct nav2d runs, 7 against 4: its trials differed only in their last bits there, which is
why copies are now found within a tolerance, ``torchrl_bpr.experiments.stats.COPY_RTOL``.)
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import sys
from pathlib import Path

import pytest
import torch
from contract import assert_record_close

from torchrl_bpr.baselines import (
    BeliefSelector,
    BPRSelector,
    FixedSelector,
    OPSDRLSelector,
    PRDRLSelector,
)
from torchrl_bpr.experiments import reuse_experiment, summarise, toy_library
from torchrl_bpr.experiments.results import load_library, load_targets
from torchrl_bpr.rollout import make_batched_env, play_episodes, run_episodes

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = Path(__file__).parent / "data" / "compaction_reference.json"
CASES = {"nav2d": [0, 2, 4, 6], "cartpole": [0, 3, 5]}  # indices into the near targets


def _digest(t):
    return None if t is None else hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()


def fingerprint(domain: str, root: Path = ROOT, **protocol) -> tuple[dict, dict]:
    """(the run's records, ``executed_steps`` per method) of the reference reuse run."""
    library = load_library(domain, root / "zoo" / domain)
    targets = [load_targets(domain)[i] for i in CASES[domain]]
    run = reuse_experiment(domain, library, targets, episodes=3, trials=2, bpr_model_episodes=3,
                           oracle_episodes=2, seed=0, **protocol)
    methods = summarise(run)
    executed = {}
    for name, s in methods.items():
        s.pop("seconds", None)
        executed[name] = (s.pop("executed_steps", None), s["recorded_steps"])
    logs = {m: {"returns": log.returns.tolist(), "discounted": log.discounted.tolist(),
                "lengths": log.lengths.tolist(), "policy_index": _digest(log.policy_index),
                "episode": _digest(log.episode), "belief": _digest(log.belief)}
            for m, log in run.logs.items()}
    record = {"methods": methods, "logs": logs, "oracle_returns": run.oracle_returns.tolist(),
              "performance_mean": run.performance["mean"].tolist()}
    return json.loads(json.dumps(record)), executed  # the JSON round trip of the stored file


@functools.lru_cache(maxsize=None)
def _compacted_fingerprint(domain: str) -> tuple[dict, dict]:
    return fingerprint(domain, compact=True)


@pytest.mark.parametrize("domain", list(CASES))
def test_compacted_loop_is_bit_identical_to_the_full_batch_loop(domain):
    record, executed = _compacted_fingerprint(domain)
    full, full_executed = fingerprint(domain, compact=False)
    assert record == full
    for name, (ran, recorded) in executed.items():
        assert ran == recorded, name  # finished envs no longer step
        assert full_executed[name][1] == recorded and full_executed[name][0] >= recorded, name


def _without_belief_digests(record: dict) -> dict:
    logs = {m: {k: v for k, v in log.items() if k != "belief"} for m, log in record["logs"].items()}
    return {**record, "logs": logs}


@pytest.mark.parametrize("domain", list(CASES))
def test_reuse_run_matches_the_recorded_full_batch_run_within_the_contract(domain):
    reference = _without_belief_digests(json.loads(REFERENCE.read_text())[domain])
    record, _ = _compacted_fingerprint(domain)
    assert_record_close(_without_belief_digests(record), reference)


def _toy_runs(selector_fn, library, tasks, **loop):
    env = make_batched_env("nav2d", tasks, seed=3)
    return run_episodes(env, selector_fn(library), 3, seed=3, **loop)


@pytest.mark.parametrize("method", ["ours", "bpr", "pr_drl", "ops_drl", "fixed"])
def test_compacted_and_full_batch_loops_agree_in_one_process(method):
    library = toy_library(samples=40)
    perf = torch.tensor([[-10.0, -300.0, -300.0, -300.0]] * 4)
    make = {
        "ours": BeliefSelector,
        "bpr": lambda lib: BPRSelector(lib, perf, eps_u=50.0),
        "pr_drl": PRDRLSelector, "ops_drl": OPSDRLSelector,
        "fixed": lambda lib: FixedSelector(lib, index=torch.tensor([0, 1, 2, 3, 0, 2])),
    }[method]
    tasks = [{"goal": g} for g in [(3.0, 0.0), (10.5, 10.0), (-7.0, -7.5), (0.5, 0.5), (8.0, -8.0),
                                   (-9.0, 9.0)]]
    full = _toy_runs(make, library, tasks, compact=False)
    for rows in ("all", "live"):
        new = _toy_runs(make, library, tasks, compact=True, model_rows=rows)
        assert new.recorded_steps == full.recorded_steps
        assert new.executed_steps == new.recorded_steps < full.executed_steps
        if rows == "all":  # bit for bit
            for field in ("returns", "discounted", "lengths", "policy_index", "episode"):
                assert torch.equal(getattr(new, field), getattr(full, field)), field
            if full.belief is not None:
                assert torch.equal(new.belief.isnan(), full.belief.isnan())
                assert torch.equal(new.belief.nan_to_num(), full.belief.nan_to_num())
        else:  # the models on the live rows only: the same up to rounding
            assert torch.equal(new.lengths, full.lengths)
            assert torch.allclose(new.returns, full.returns, rtol=1e-6)


def test_loop_choice_and_its_stats():
    library = toy_library(samples=40)
    tasks = [{"goal": (3.0, 0.0)}, {"goal": (10.5, 10.0)}]
    stats = {}
    serial = make_batched_env("nav2d", tasks, seed=0, backend="serial")
    log = run_episodes(serial, FixedSelector(library, index=0), 2)  # no compaction: full batch
    assert log.executed_steps == 2 * log.policy_index.shape[1] > log.recorded_steps
    with pytest.raises(ValueError, match="compact=True"):
        next(play_episodes(make_batched_env("nav2d", tasks, seed=0, backend="serial"),
                           FixedSelector(library, index=0), 2, compact=True))
    loop = play_episodes(make_batched_env("nav2d", tasks, seed=0), FixedSelector(library, index=0),
                         2, stats=stats)
    first = next(loop)
    loop.close()  # stopping early releases the env
    assert stats["compact"] and stats["executed_steps"] == 2 * stats["iterations"]
    assert first[0].length == stats["iterations"]
    with pytest.raises(ValueError, match="model_rows"):
        next(play_episodes(make_batched_env("nav2d", tasks), FixedSelector(library, index=0), 1,
                           model_rows="some"))


def test_closing_a_batched_env_leaves_the_thread_count(monkeypatch):
    """torchrl's batched envs raise the process's thread count when they close (a float64
    reduction then splits otherwise: other numbers in what runs next)."""
    import gc

    import torchrl
    from torchrl.envs import SerialEnv

    from torchrl_bpr import envs

    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 4)  # as on a 4-core machine
    tasks = [{"goal": (3.0, 0.0)}, {"goal": (10.5, 10.0)}]
    library = toy_library(samples=20)
    torch.set_num_threads(1)
    try:
        plain = SerialEnv(2, [lambda t=t: envs.make("nav2d", **t) for t in tasks])
        plain.rollout(2)
        plain.close()
        assert torch.get_num_threads() == 3  # torchrl's own: min(4, 1 + 2 workers)
        torch.set_num_threads(1)

        ours = make_batched_env("nav2d", tasks, seed=0, backend="serial")
        ours.rollout(2)
        ours.close()
        assert torch.get_num_threads() == 1
        dropped = make_batched_env("nav2d", tasks, seed=0, backend="serial")
        dropped.rollout(2)
        del dropped  # closed by __del__
        gc.collect()
        assert torch.get_num_threads() == 1

        # A user's torchrl SerialEnv through the episode loop, which closes it at the end.
        user = SerialEnv(2, [lambda t=t: envs.make("nav2d", **t) for t in tasks])
        run_episodes(user, FixedSelector(library, index=0), 1)
        assert user.is_closed and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)


def test_vector_backend_of_every_family_compacts():
    from torchrl_bpr import envs
    from torchrl_bpr.rollout.fast import _SubEnvs

    for domain in ("nav2d", "cartpole", "lunarlander"):
        env = make_batched_env(domain, envs.get_domain(domain).sources[:2], seed=0)
        assert _SubEnvs.of(env) is not None, domain


def main(argv=None):
    p = argparse.ArgumentParser(description="record the reference runs of this test")
    p.add_argument("--root", type=Path, default=ROOT, help="the checkout whose zoo/ to use")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = {domain: fingerprint(domain, args.root, compact=False)[0] for domain in CASES}
    args.out.write_text(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1:])
