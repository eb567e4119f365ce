"""Tests of the source-policy trainers (TD3, DQN) and of collect_transitions.

Tiny networks and a few hundred frames: every test runs in seconds on CPU.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint
from torchrl.envs import GymEnv

from torchrl_bpr._io import write_checksums
from torchrl_bpr.policies import make_policy, policy_from_state
from torchrl_bpr.trainers import (
    SAMPLE_KEYS,
    DQNConfig,
    TD3Config,
    collect_transitions,
    make_td3_agent,
    seal_checkpoint,
    train_dqn,
    train_td3,
    verify_checkpoint,
)

PENDULUM = functools.partial(GymEnv, "Pendulum-v1")
CARTPOLE = functools.partial(GymEnv, "CartPole-v1")

TINY_TD3 = TD3Config(
    total_frames=400,
    init_random_frames=200,
    frames_per_batch=100,
    checkpoint_every=200,
    batch_size=32,
    num_cells=(16,),
    eval_every=200,
    eval_episodes=2,
    eval_max_steps=50,
    seed=0,
    num_threads=1,
)
TINY_DQN = DQNConfig(
    total_frames=400,
    init_random_frames=200,
    frames_per_batch=100,
    checkpoint_every=200,
    batch_size=32,
    num_cells=(16,),
    eps_annealing_frames=300,
    target_update_interval=20,
    eval_every=200,
    eval_episodes=2,
    eval_max_steps=50,
    seed=0,
    num_threads=1,
)
ALGOS = {
    "td3": (train_td3, TINY_TD3, PENDULUM),
    "dqn": (train_dqn, TINY_DQN, CARTPOLE),
}


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


class _CrashAfter:
    """An env factory that raises on its ``n``-th call: simulates a run killed mid-training."""

    def __init__(self, make_env, n: int):
        self.make_env, self.n, self.calls = make_env, n, 0

    def __call__(self):
        self.calls += 1
        if self.calls >= self.n:
            raise KeyboardInterrupt("simulated interruption")
        return self.make_env()


@pytest.mark.parametrize("algo", sorted(ALGOS))
class TestTrainer:
    def test_smoke_result_and_checkpoint(self, algo, tmp_path):
        train, cfg, make_env = ALGOS[algo]
        result = train(make_env, cfg, out_dir=tmp_path, progress=False)
        assert result.frames == cfg.total_frames
        assert [h["frame"] for h in result.history] == [200, 400]
        assert set(result.history[0]) == {"frame", "eval_return", "wall"}
        assert result.eval_return == result.history[-1]["eval_return"]
        assert result.wall_seconds > 0
        # one checkpoint is kept (keep_last=1), at the last segment end
        assert result.checkpoint is not None and Checkpoint.is_checkpoint(result.checkpoint)
        manifest = Checkpoint.manifest(result.checkpoint)
        assert manifest["metadata"]["step"] == cfg.total_frames
        assert {"loss_module", "replay_buffer", "rng", "run_state", "exploration"} <= set(
            manifest["components"]
        )
        assert (tmp_path / "logs" / "scalars" / "eval" / "return.csv").is_file()

    def test_policy_rebuilds_from_config(self, algo):
        train, cfg, make_env = ALGOS[algo]
        result = train(make_env, cfg, progress=False)
        assert result.policy_config["kind"] == ("deterministic" if algo == "td3" else "qvalue")
        assert result.policy_config["num_cells"] == [16]
        rebuilt = policy_from_state(result.policy_config, result.policy.state_dict())
        plain = make_policy(result.policy_config)
        plain.load_state_dict(result.policy.state_dict(), strict=True)
        obs_dim = result.policy_config["observation_dim"]
        td = TensorDict(observation=torch.randn(64, obs_dim), batch_size=[64])
        expected = result.policy(td.clone())["action"]
        torch.testing.assert_close(rebuilt(td.clone())["action"], expected, rtol=0, atol=0)
        torch.testing.assert_close(plain(td.clone())["action"], expected, rtol=0, atol=0)

    def test_same_seed_same_weights(self, algo):
        train, cfg, make_env = ALGOS[algo]
        a = train(make_env, cfg, progress=False)
        b = train(make_env, cfg, progress=False)
        c = train(make_env, dataclasses.replace(cfg, seed=1), progress=False)
        assert _same_weights(a.policy, b.policy)
        assert [h["eval_return"] for h in a.history] == [h["eval_return"] for h in b.history]
        assert not _same_weights(a.policy, c.policy)

    def test_interrupted_run_resumes_exactly(self, algo, tmp_path):
        train, cfg, make_env = ALGOS[algo]
        uninterrupted = train(make_env, cfg, progress=False)
        # make_env calls: probe, eval env, segment [0, 200), segment [200, 400) -> dies there,
        # after the checkpoint at frame 200.
        with pytest.raises(KeyboardInterrupt):
            train(_CrashAfter(make_env, 4), cfg, out_dir=tmp_path, progress=False)
        ckpts = sorted((tmp_path / "checkpoints").glob("checkpoint-*"))
        assert [Checkpoint.manifest(p)["metadata"]["step"] for p in ckpts] == [200]
        saved_state = Checkpoint.read_component(ckpts[0], "run_state")
        assert saved_state["frames"] == 200

        resumed = train(make_env, cfg, out_dir=tmp_path, progress=False)
        assert resumed.frames == cfg.total_frames
        # the frame-200 evaluation is the restored one (same wall clock), not a re-run
        assert resumed.history[0] == saved_state["history"][0]
        assert [h["eval_return"] for h in resumed.history] == [
            h["eval_return"] for h in uninterrupted.history
        ]
        assert _same_weights(resumed.policy, uninterrupted.policy)

    def test_finished_run_resumes_without_training(self, algo, tmp_path):
        train, cfg, make_env = ALGOS[algo]
        first = train(make_env, cfg, out_dir=tmp_path, progress=False)
        again = train(_CrashAfter(make_env, 3), cfg, out_dir=tmp_path, progress=False)
        assert again.history == first.history and again.frames == first.frames
        assert _same_weights(again.policy, first.policy)

    def test_resume_past_total_frames_warns(self, algo, tmp_path, caplog):
        """A checkpoint beyond total_frames trains nothing; the log says so."""
        train, cfg, make_env = ALGOS[algo]
        first = train(make_env, cfg, out_dir=tmp_path, progress=False)
        with caplog.at_level(logging.WARNING):
            again = train(make_env, dataclasses.replace(cfg, total_frames=cfg.frames_per_batch),
                          out_dir=tmp_path, progress=False)
        assert again.frames == first.frames and _same_weights(again.policy, first.policy)
        assert any("past total_frames" in r.getMessage() for r in caplog.records)

    def test_resume_rejects_changed_config(self, algo, tmp_path):
        train, cfg, make_env = ALGOS[algo]
        train(
            make_env, dataclasses.replace(cfg, total_frames=200), out_dir=tmp_path, progress=False
        )
        with pytest.raises(ValueError, match="lr"):
            train(make_env, dataclasses.replace(cfg, lr=1e-2), out_dir=tmp_path, progress=False)
        # resume=False starts over instead
        fresh = train(make_env, cfg, out_dir=tmp_path, progress=False, resume=False)
        assert fresh.frames == cfg.total_frames


def test_replay_buffer_checkpoint_keeps_filled_rows_and_cursor(tmp_path):
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_bpr.trainers.checkpoints import FilledReplayBufferAdapter

    def make():
        return TensorDictReplayBuffer(storage=LazyTensorStorage(10))

    rb = make()
    rb.extend(TensorDict(x=torch.arange(13.0)[:, None], batch_size=[13]))  # wraps around
    Checkpoint().register("rb", rb, adapter=FilledReplayBufferAdapter()).save(tmp_path / "c")
    restored = make()
    Checkpoint().register("rb", restored, adapter=FilledReplayBufferAdapter()).load(tmp_path / "c")
    assert len(restored) == len(rb) == 10
    for buffer in (rb, restored):
        buffer.extend(TensorDict(x=torch.tensor([[100.0]]), batch_size=[1]))
    torch.testing.assert_close(restored.storage[:]["x"], rb.storage[:]["x"])
    torch.manual_seed(0)
    expected = rb.sample(8)["x"]
    torch.manual_seed(0)
    torch.testing.assert_close(restored.sample(8)["x"], expected)
    # an empty buffer round-trips too
    empty = make()
    Checkpoint().register("rb", empty, adapter=FilledReplayBufferAdapter()).save(tmp_path / "e")
    Checkpoint().register("rb", make(), adapter=FilledReplayBufferAdapter()).load(tmp_path / "e")


def test_config_validation():
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        TD3Config(total_frames=450, frames_per_batch=100, checkpoint_every=200)
    with pytest.raises(ValueError, match="checkpoint_every"):
        DQNConfig(total_frames=400, frames_per_batch=100, checkpoint_every=250)
    assert TD3Config().to_dict()["num_cells"] == [256, 256]


@pytest.mark.parametrize("config", [TINY_TD3, TINY_DQN, TD3Config(), DQNConfig()])
def test_configs_are_frozen_and_round_trip(config):
    data = json.loads(json.dumps(config.to_dict()))
    assert data["num_cells"] == list(config.num_cells)
    again = type(config).from_dict(data)
    assert again == config and again.to_dict() == config.to_dict()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.total_frames = 10
    assert dataclasses.replace(config, num_cells=[8]).num_cells == (8,)
    with pytest.raises(ValueError, match=rf"unknown {type(config).__name__} keys \['algo'\]"):
        type(config).from_dict({**data, "algo": "td3"})


def test_td3_rejects_discrete_env():
    with pytest.raises(TypeError, match="Bounded"):
        train_td3(CARTPOLE, TINY_TD3, progress=False)


@pytest.mark.parametrize(
    "make_env,config",
    [
        (
            PENDULUM,
            {
                "kind": "deterministic",
                "observation_dim": 3,
                "action_dim": 1,
                "low": [-2.0],
                "high": [2.0],
                "num_cells": [8],
            },
        ),
        (CARTPOLE, {"kind": "qvalue", "observation_dim": 4, "num_actions": 2, "num_cells": [8]}),
    ],
)
def test_collect_transitions(make_env, config):
    torch.manual_seed(123)
    policy = make_policy(config)
    rng_before = torch.random.get_rng_state()
    data = collect_transitions(make_env, policy, 250, exploration_sigma=0.1, seed=7)
    # the caller's RNG is left alone
    assert torch.equal(torch.random.get_rng_state(), rng_before)
    assert data.batch_size == torch.Size([250])
    assert set(data.keys(include_nested=True, leaves_only=True)) == set(SAMPLE_KEYS)
    obs_dim = config["observation_dim"]
    act_dim = config.get("action_dim", config.get("num_actions"))
    assert data["observation"].shape == (250, obs_dim)
    assert data["next", "observation"].shape == (250, obs_dim)
    assert data["action"].shape == (250, act_dim)
    assert data["next", "reward"].shape == (250, 1)
    assert data["next", "done"].shape == (250, 1) and data["next", "done"].dtype == torch.bool
    again = collect_transitions(make_env, policy, 250, exploration_sigma=0.1, seed=7)
    assert (data == again).all()
    other = collect_transitions(make_env, policy, 250, exploration_sigma=0.1, seed=8)
    assert not (data == other).all()
    # consecutive samples chain within an episode
    not_done = ~data["next", "done"][:-1, 0]
    torch.testing.assert_close(
        data["next", "observation"][:-1][not_done], data["observation"][1:][not_done]
    )


def test_collect_transitions_exploration():
    config = {
        "kind": "deterministic",
        "observation_dim": 3,
        "action_dim": 1,
        "low": [-2.0],
        "high": [2.0],
        "num_cells": [8],
    }
    policy = make_policy(config)
    greedy = collect_transitions(PENDULUM, policy, 100, exploration_sigma=0.0, seed=0)
    torch.testing.assert_close(
        policy(greedy.select("observation").clone())["action"], greedy["action"]
    )
    noisy = collect_transitions(PENDULUM, policy, 100, exploration_sigma=0.5, seed=0)
    assert not torch.allclose(
        policy(noisy.select("observation").clone())["action"], noisy["action"]
    )
    assert noisy["action"].abs().max() <= 2.0
    # discrete: epsilon=1 is uniform random, so both actions appear
    qconfig = {"kind": "qvalue", "observation_dim": 4, "num_actions": 2, "num_cells": [8]}
    data = collect_transitions(CARTPOLE, make_policy(qconfig), 200, exploration_sigma=1.0, seed=0)
    assert (data["action"].sum(0) > 20).all()
    with pytest.raises(ValueError, match="epsilon"):
        collect_transitions(CARTPOLE, make_policy(qconfig), 10, exploration_sigma=1.5)


def test_evaluate_policy_reads_success_from_info():
    from torchrl_bpr import envs
    from torchrl_bpr.experiments import goal_policy
    from torchrl_bpr.trainers import evaluate_policy

    make_env = functools.partial(envs.make, "nav2d", goal=(2.0, 0.0))
    key = envs.get_domain("nav2d").success_key
    towards = evaluate_policy(make_env, goal_policy((2.0, 0.0), gain=10.0), 2, success_key=key)
    away = evaluate_policy(make_env, goal_policy((-50.0, 0.0), gain=10.0), 2, success_key=key)
    assert towards["success_rate"] == 1.0 and towards["mean_length"] < 100
    assert away["success_rate"] == 0.0 and away["mean_length"] == 100
    assert "success_rate" not in evaluate_policy(make_env, goal_policy((2.0, 0.0)), 1)


def test_train_until_solved_keeps_the_best_policy(tmp_path, monkeypatch):
    # A scripted "trainer" whose policy heads for the goal at 200 and 600 frames and away from
    # it at 400 (the swings of TD3 on LunarLander): the result is the 600-frame policy if it is
    # the best, and a resumed run still knows the 200-frame one.
    import torchrl_bpr.trainers.solve as solve
    from torchrl_bpr import envs
    from torchrl_bpr.experiments import goal_policy, goal_policy_config
    from torchrl_bpr.trainers import TrainResult

    goals = {200: (1.0, 1.0), 400: (-1.0, -1.0), 600: (0.5, 0.5)}

    def scripted(make_env, config, out_dir=None, progress=False, logger=None,
                 init_policy=None):
        frames = config.total_frames
        return TrainResult(goal_policy(goals[frames]), goal_policy_config(), 0.0, frames=frames)

    monkeypatch.setattr(solve, "train_td3", scripted)
    make_env = functools.partial(envs.make, "nav2d", goal=(1.0, 1.0))
    cfg = TD3Config(total_frames=200, frames_per_batch=100)
    never = lambda ev: False  # noqa: E731
    result, ev = solve.train_until_solved(make_env, cfg, solved=never, max_frames=400,
                                          extend_frames=200, eval_episodes=1, out_dir=tmp_path,
                                          keep_best=True)
    assert result.frames == 200 and ev["frames"] == 200 and ev["solved"] is False
    obs = TensorDict(observation=torch.zeros(2))
    torch.testing.assert_close(result.policy(obs)["action"],
                               goal_policy((1.0, 1.0))(obs)["action"])
    log = [json.loads(line) for line in (tmp_path / "evaluations.jsonl").read_text().splitlines()]
    assert [e["frames"] for e in log] == [200, 400] and log[0]["mean_return"] > log[1]["mean_return"]
    # resumed to 600 frames: the saved 200-frame best is compared with the new evaluations
    result, ev = solve.train_until_solved(make_env, dataclasses.replace(cfg, total_frames=600),
                                          solved=never, max_frames=600, eval_episodes=1,
                                          out_dir=tmp_path, keep_best=True)
    assert result.frames == 200
    # without keep_best the last policy comes back
    last, ev = solve.train_until_solved(make_env, cfg, solved=never, max_frames=400,
                                        extend_frames=200, eval_episodes=1, out_dir=tmp_path)
    assert last.frames == 400
    with pytest.raises(ValueError, match="out_dir"):
        solve.train_until_solved(make_env, cfg, keep_best=True)
    (tmp_path / "best_policy.pt").write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="best-policy file"):
        solve.train_until_solved(make_env, cfg, solved=never, eval_episodes=1, out_dir=tmp_path,
                                 keep_best=True)



def test_a_resumed_train_until_solved_goes_on_from_its_checkpoints_segment(tmp_path):
    """Run again on a finished run's folder, training on until solved evaluates the newest
    checkpoint once, not once per segment the first run went through."""
    from torchrl_bpr.trainers import train_until_solved

    cfg = dataclasses.replace(TINY_TD3, total_frames=200, checkpoint_every=100)
    never = lambda ev: False  # noqa: E731
    kwargs = dict(solved=never, max_frames=400, extend_frames=100, eval_episodes=1,
                  out_dir=tmp_path, progress=False)
    first, _ = train_until_solved(PENDULUM, cfg, **kwargs)
    log = tmp_path / "evaluations.jsonl"
    assert [json.loads(x)["frames"] for x in log.read_text().splitlines()] == [200, 300, 400]
    again, ev = train_until_solved(PENDULUM, cfg, **kwargs)
    assert [json.loads(x)["frames"] for x in log.read_text().splitlines()] == [200, 300, 400, 400]
    assert again.frames == 400 and ev["trained_frames"] == 400
    assert _same_weights(again.policy, first.policy)


def test_train_until_solved_makes_a_named_logger_once_for_all_its_runs(tmp_path, monkeypatch):
    """A logger type name ("tensorboard") is made into one torchrl logger for the first run
    and every extension; None leaves each run its own CSV logger in out_dir."""
    import torchrl_bpr.trainers.solve as solve
    from torchrl_bpr import envs
    from torchrl_bpr.experiments import goal_policy, goal_policy_config
    from torchrl_bpr.trainers import TrainResult

    seen, made = [], []

    def scripted(make_env, config, out_dir=None, progress=False, logger=None,
                 init_policy=None):
        seen.append(logger)
        return TrainResult(goal_policy((1.0, 1.0)), goal_policy_config(), 0.0,
                           frames=config.total_frames)

    def make_logger(kind, out_dir, algo):
        made.append((kind, out_dir, algo))
        return object()

    monkeypatch.setattr(solve, "train_td3", scripted)
    monkeypatch.setattr(solve, "make_logger", make_logger)
    make_env = functools.partial(envs.make, "nav2d", goal=(1.0, 1.0))
    cfg = TD3Config(total_frames=200, frames_per_batch=100)
    never = lambda ev: False  # noqa: E731
    solve.train_until_solved(make_env, cfg, solved=never, max_frames=600, extend_frames=200,
                             eval_episodes=1, out_dir=tmp_path, logger="tensorboard")
    assert made == [("tensorboard", tmp_path, "td3")]
    assert len(seen) == 3 and all(logger is seen[0] for logger in seen) and seen[0] is not None
    seen.clear()
    solve.train_until_solved(make_env, cfg, solved=never, max_frames=400, extend_frames=200,
                             eval_episodes=1, out_dir=tmp_path / "csv")
    assert seen == [None, None] and len(made) == 1


def test_train_until_solved_confirms_on_other_seeds(tmp_path, monkeypatch):
    # The 200-frame policy solves on the selection seeds (0) but not on the confirmation seeds
    # (7); the 400-frame one on both: with confirm_seed training goes on to 400, without it
    # stops at 200.
    import torchrl_bpr.trainers.solve as solve
    from torchrl_bpr.experiments import goal_policy, goal_policy_config
    from torchrl_bpr.trainers import TrainResult

    def scripted(make_env, config, out_dir=None, progress=False, logger=None,
                 init_policy=None):
        policy = goal_policy((0.0, 0.0))
        policy.frames = config.total_frames
        return TrainResult(policy, goal_policy_config(), 0.0, frames=config.total_frames)

    def evaluate(make_env, policy, episodes, *, seed=0, success_key=None):
        rate = 1.0 if seed == 0 or policy.frames == 400 else 0.5
        return {"mean_return": rate, "returns": [rate], "terminated_rate": rate,
                "mean_length": 1.0}

    monkeypatch.setattr(solve, "train_td3", scripted)
    monkeypatch.setattr(solve, "evaluate_policy", evaluate)
    cfg = TD3Config(total_frames=200, frames_per_batch=100)
    kwargs = dict(solved=lambda ev: ev["terminated_rate"] >= 0.9, max_frames=600,
                  extend_frames=200, eval_episodes=1)
    result, ev = solve.train_until_solved(None, cfg, out_dir=tmp_path / "a", confirm_seed=7,
                                          **kwargs)
    assert result.frames == 400 and ev["solved"] is True
    assert ev["confirmation"]["terminated_rate"] == 1.0 and ev["confirmation"]["seed"] == 7
    log = [json.loads(line) for line in (tmp_path / "a/evaluations.jsonl").read_text().splitlines()]
    assert [(e["frames"], e.get("seed")) for e in log] == [(200, None), (200, 7), (400, None),
                                                           (400, 7)]
    result, ev = solve.train_until_solved(None, cfg, out_dir=tmp_path / "b", **kwargs)
    assert result.frames == 200 and ev["solved"] is True and "confirmation" not in ev
    # never confirmed up to the cap: not solved
    monkeypatch.setattr(solve, "evaluate_policy", lambda *a, seed=0, **k: {
        "mean_return": 0.0, "returns": [0.0], "terminated_rate": 1.0 if seed == 0 else 0.0,
        "mean_length": 1.0})
    result, ev = solve.train_until_solved(None, cfg, out_dir=tmp_path / "c", confirm_seed=7,
                                          **kwargs)
    assert result.frames == 600 and ev["solved"] is False

if __name__ == "__main__":
    pytest.main([__file__, "-q"])


class _CreatesMarker:
    """Unpickling it creates ``marker``: it stands for any code a crafted file would run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


TINIEST_TD3 = dataclasses.replace(TINY_TD3, total_frames=200, init_random_frames=100,
                                  eval_episodes=1, eval_max_steps=20)


@pytest.fixture(scope="module")
def sealed_checkpoint(tmp_path_factory):
    """A finished 200-frame TD3 run: its out_dir and its checkpoint."""
    out = tmp_path_factory.mktemp("run")
    result = train_td3(PENDULUM, TINIEST_TD3, out_dir=out, progress=False)
    return out, result


def _copy_run(src, dst):
    shutil.copytree(src, dst)
    return dst, next((dst / "checkpoints").glob("checkpoint-*"))


def test_every_checkpoint_file_is_checked_and_none_runs_code(sealed_checkpoint, tmp_path):
    out, result = sealed_checkpoint
    files = sorted(p.relative_to(result.checkpoint).as_posix()
                   for p in result.checkpoint.rglob("*") if p.is_file())
    assert "checksums.json" in files and len(files) > 50
    marker = tmp_path / "marker"
    ckpt = tmp_path / "ckpt"
    shutil.copytree(result.checkpoint, ckpt)
    record = (ckpt / "checksums.json").read_bytes()
    for reseal in (False, True):
        for rel in files:
            original = (ckpt / rel).read_bytes()
            torch.save(_CreatesMarker(marker), ckpt / rel)
            if reseal and rel != "checksums.json":  # only the loaders stand in the way
                write_checksums(ckpt, "checksums.json")
            with pytest.raises((ValueError, FileNotFoundError)) as err:
                verify_checkpoint(ckpt)
            assert str(ckpt / rel) in str(err.value), (rel, reseal, str(err.value))
            assert not marker.exists(), rel
            (ckpt / rel).write_bytes(original)
            (ckpt / "checksums.json").write_bytes(record)
    verify_checkpoint(ckpt)  # the loop put every file back


def test_a_corrupt_checkpoint_is_not_resumed(sealed_checkpoint, tmp_path):
    out, _ = sealed_checkpoint
    for damage in ("zeroed", "truncated"):
        run, ckpt = _copy_run(out, tmp_path / damage)
        weights = ckpt / "components/0002-loss_module/state/tensor_00000000.memmap"
        size = weights.stat().st_size
        data = b"\0" * size if damage == "zeroed" else weights.read_bytes()[: size // 2]
        weights.write_bytes(data)
        with pytest.raises(ValueError, match=f"{weights}.*corrupt"):
            train_td3(PENDULUM, TINIEST_TD3, out_dir=run, progress=False)


def test_a_checkpoint_without_checksums_needs_an_explicit_seal(sealed_checkpoint, tmp_path):
    out, result = sealed_checkpoint
    run, ckpt = _copy_run(out, tmp_path / "legacy")
    (ckpt / "checksums.json").unlink()  # as written before checkpoints were sealed
    with pytest.raises(FileNotFoundError, match="seal_checkpoint"):
        train_td3(PENDULUM, TINIEST_TD3, out_dir=run, progress=False)
    seal_checkpoint(ckpt)
    resumed = train_td3(PENDULUM, TINIEST_TD3, out_dir=run, progress=False)
    assert _same_weights(resumed.policy, result.policy)


def test_the_adapters_refuse_pickled_payloads(sealed_checkpoint, tmp_path):
    # Defence behind verify_checkpoint: the loaders themselves never unpickle.
    from tensordict import NonTensorData

    from torchrl_bpr.trainers.checkpoints import (
        FilledReplayBufferAdapter,
        NoPickleStateDictAdapter,
    )
    from torchrl_bpr.trainers.loop import build_replay_buffer

    _, result = sealed_checkpoint
    marker = tmp_path / "marker"
    ckpt = tmp_path / "ckpt"
    shutil.copytree(result.checkpoint, ckpt)
    for payload in ("0001-exploration/state", "0005-replay_buffer/data"):
        TensorDict(evil=NonTensorData(_CreatesMarker(marker))).memmap(tmp_path / "evil")
        folder = ckpt / "components" / payload
        meta = json.loads((folder / "meta.json").read_text())
        meta["evil"] = {"type": "NonTensorData"}
        (folder / "meta.json").write_text(json.dumps(meta))
        shutil.move(tmp_path / "evil" / "evil", folder / "evil")
        shutil.rmtree(tmp_path / "evil")
    exploration = make_td3_agent(PENDULUM, TINIEST_TD3).components["exploration"]
    with pytest.raises(Exception, match="pickle"):
        Checkpoint(exploration=exploration).register_adapter(
            torch.nn.Module, NoPickleStateDictAdapter()).load(ckpt, components={"exploration"})
    buffer = Checkpoint()
    buffer.register("replay_buffer", build_replay_buffer(TINIEST_TD3),
                    adapter=FilledReplayBufferAdapter())
    with pytest.raises(Exception, match="pickle"):
        buffer.load(ckpt)
    assert not marker.exists()


def test_a_run_stopped_before_sealing_resumes_from_the_previous_checkpoint(tmp_path, monkeypatch):
    import torchrl_bpr.trainers.checkpoints as checkpoints

    full = train_td3(PENDULUM, TINY_TD3, progress=False)
    real_seal, calls = checkpoints.seal_checkpoint, []

    def killed_at_second_seal(path):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real_seal(path)

    monkeypatch.setattr(checkpoints, "seal_checkpoint", killed_at_second_seal)
    with pytest.raises(KeyboardInterrupt):
        train_td3(PENDULUM, TINY_TD3, out_dir=tmp_path, progress=False)
    monkeypatch.undo()
    assert len(list((tmp_path / "checkpoints").glob("checkpoint-*"))) == 2
    resumed = train_td3(PENDULUM, TINY_TD3, out_dir=tmp_path, progress=False)
    assert _same_weights(resumed.policy, full.policy)
    assert [p.name for p in (tmp_path / "checkpoints").glob("checkpoint-*")] == [
        "checkpoint-000000000400"]


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_run_in_a_relative_folder_keeps_its_newest_checkpoint(algo, tmp_path, monkeypatch):
    # recipes take --out runs/x: the checkpoint torchrl reports is absolute, the folder the
    # run lists is not, and a save must still remove only the older checkpoints
    train, cfg, make_env = ALGOS[algo]
    monkeypatch.chdir(tmp_path)
    result = train(make_env, cfg, out_dir=Path("runs") / "x", progress=False)
    kept = sorted(p.name for p in (tmp_path / "runs" / "x" / "checkpoints").glob("checkpoint-*"))
    assert kept == [f"checkpoint-{cfg.total_frames:012d}"]
    assert result.checkpoint is not None and Checkpoint.is_checkpoint(result.checkpoint)


def test_best_policy_file_runs_no_code(tmp_path):
    from torchrl_bpr.trainers.solve import _load_best

    marker = tmp_path / "marker"
    torch.save({"state_dict": {}, "policy_config": _CreatesMarker(marker), "evaluation": {}},
               tmp_path / "best_policy.pt")
    with pytest.raises(ValueError, match="best_policy.pt"):
        _load_best(tmp_path / "best_policy.pt")
    assert not marker.exists()


def _td3_batch(n: int = 64, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(n, 3, generator=g),
        "action": torch.rand(n, 1, generator=g) * 4 - 2,
        "next": TensorDict({
            "observation": torch.randn(n, 3, generator=g),
            "reward": -torch.rand(n, 1, generator=g) * 10,
            "terminated": torch.rand(n, 1, generator=g) < 0.2,
            "done": torch.zeros(n, 1, dtype=torch.bool),
        }, batch_size=[n]),
    }, batch_size=[n])


@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
def test_plain_td3_update_is_torchrls_update(loss_function):
    """``TD3Config(update="plain")`` takes the same gradient steps as ``TD3Loss`` +
    ``SoftUpdate`` on the same parameters, random draws included."""
    from torchrl_bpr.trainers.td3 import make_td3_agent

    agents = {}
    for update in ("torchrl", "plain"):
        torch.manual_seed(3)
        agents[update] = make_td3_agent(
            lambda: GymEnv("Pendulum-v1"),
            TD3Config(num_cells=(16, 16), update=update, loss_function=loss_function,
                      fused_adam=False))
    outs = {}
    for update, agent in agents.items():
        torch.manual_seed(11)
        outs[update] = [agent.update(_td3_batch(seed=i), i) for i in range(6)]
    for a, b in zip(outs["torchrl"], outs["plain"]):
        assert set(a) == set(b)
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    state = {u: agents[u].components["loss_module"].state_dict() for u in agents}
    assert set(state["torchrl"]) == set(state["plain"])
    for k, v in state["torchrl"].items():
        torch.testing.assert_close(v, state["plain"][k], rtol=1e-5, atol=1e-6, msg=k)
    # the actor module is the loss module's actor: it saw every step
    obs = torch.randn(5, 3)
    torch.testing.assert_close(agents["plain"].policy(TensorDict(observation=obs))["action"],
                               agents["torchrl"].policy(TensorDict(observation=obs))["action"],
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="TD3Config.update is one of"):
        TD3Config(update="fast")


def test_loop_summed_episode_returns_are_reward_sums():
    """Without a ``RewardSum`` on the training env, the loop's episode returns are the ones the
    transform reports (episodes spanning collector batches included)."""
    from torchrl.collectors import Collector
    from torchrl.envs.transforms import RewardSum

    from torchrl_bpr.trainers.loop import _EpisodeReturns, _sums_own_returns

    env = GymEnv("Pendulum-v1")
    assert _sums_own_returns(env)
    env = env.append_transform(RewardSum())
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=150, total_frames=900)
    tracker, n_episodes = _EpisodeReturns(), 0
    try:
        for batch in collector:
            done = batch["next", "done"].squeeze(-1)
            ended = tracker(batch["next", "reward"], done)
            if done.any():
                expected = batch["next", "episode_reward"][done].reshape(-1)
                assert torch.equal(ended, expected)
                n_episodes += expected.numel()
            else:
                assert ended is None
    finally:
        collector.shutdown()
    assert n_episodes == 4  # 200-step episodes over 150-frame batches


def test_gaussian_exploration_is_additive_gaussian_module():
    """The trainers' exploration module draws and projects as ``AdditiveGaussianModule`` does."""
    from torchrl.data import Bounded
    from torchrl.modules import AdditiveGaussianModule

    from torchrl_bpr.trainers.exploration import GaussianExploration

    spec = Bounded(low=-torch.tensor([2.0, 1.0]), high=torch.tensor([2.0, 1.0]), shape=(2,))
    kwargs = dict(spec=spec, sigma_init=1.0, sigma_end=0.5, annealing_num_steps=10, std=0.7)
    ours, torchrl = GaussianExploration(**kwargs), AdditiveGaussianModule(**kwargs)
    assert ours.state_dict().keys() == torchrl.state_dict().keys()
    for frames in (1, 3, 20):
        ours.step(frames)
        torchrl.step(frames)
        assert torch.equal(ours.sigma, torchrl.sigma)
        action = torch.rand(16, 2) * 4 - 2
        out = {}
        for name, module in (("ours", ours), ("torchrl", torchrl)):
            torch.manual_seed(frames)
            out[name] = module(TensorDict(action=action.clone(), batch_size=[16]))["action"]
        assert torch.equal(out["ours"], out["torchrl"])
        assert spec.is_in(out["ours"])
    constant = GaussianExploration(spec=spec, sigma_init=1.0, sigma_end=1.0)
    constant.step(1000)
    assert constant.sigma == 1.0


def test_td3_exploration_policy_is_actor_then_noise():
    """The TD3 collector policy acts as ``TensorDictSequential(actor, noise)``: noisy and
    projected when exploring, the actor's action when deterministic."""
    from tensordict.nn import TensorDictSequential
    from torchrl.envs import ExplorationType, set_exploration_type

    from torchrl_bpr.trainers.td3 import _NoisyActor, make_td3_agent

    torch.manual_seed(0)
    agent = make_td3_agent(lambda: GymEnv("Pendulum-v1"), TD3Config(num_cells=(16, 16)))
    assert isinstance(agent.exploration_policy, _NoisyActor)
    reference = TensorDictSequential(agent.policy, agent.components["exploration"])
    obs = torch.randn(32, 3) * 3
    for kind in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        out = {}
        for name, module in (("ours", agent.exploration_policy), ("reference", reference)):
            torch.manual_seed(1)
            with torch.no_grad(), set_exploration_type(kind):
                out[name] = module(TensorDict(observation=obs, batch_size=[32]))["action"]
        assert torch.equal(out["ours"], out["reference"])
        assert out["ours"].abs().max() <= 2.0


# -- devices --------------------------------------------------------------------------------------
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("cls", [TD3Config, DQNConfig])
def test_a_device_that_is_not_one_is_refused_when_the_config_is_made(cls):
    for bad in ("gpu", "cuda:x", "", 3):
        with pytest.raises(ValueError, match="is not a torch device"):
            cls(device=bad)
    assert cls(device="cpu") == cls() and cls().to_dict()["device"] == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_cuda_without_cuda_is_refused_before_any_work(algo):
    train, cfg, make_env = ALGOS[algo]
    for device in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=r"torch\.cuda\.is_available\(\) is False"):
            dataclasses.replace(cfg, device=device)
    # a config that skipped the check (unpickled elsewhere) fails before the first env exists
    unchecked = dataclasses.replace(cfg)
    object.__setattr__(unchecked, "device", "cuda")
    with pytest.raises(ValueError, match=r"torch\.cuda\.is_available\(\) is False"):
        train(_CrashAfter(make_env, 1), unchecked, progress=False)


def test_an_explicit_cpu_device_is_the_default_bit_for_bit(tmp_path):
    default = train_td3(PENDULUM, TINY_TD3, out_dir=tmp_path / "default", progress=False)
    cpu = train_td3(PENDULUM, dataclasses.replace(TINY_TD3, device="cpu"),
                    out_dir=tmp_path / "cpu", progress=False)
    assert _same_weights(cpu.policy, default.policy)
    assert [h["eval_return"] for h in cpu.history] == [h["eval_return"] for h in default.history]
    assert all(p.device.type == "cpu" for p in cpu.policy.parameters())
    assert not cpu.policy.training


def test_a_checkpoint_resumes_without_the_cuda_rng_state_of_a_gpu_machine():
    """The RNG state a CUDA machine saved restores on one with fewer (or no) GPUs."""
    from torchrl.checkpoint import GlobalRNGState

    from torchrl_bpr.trainers.checkpoints import DeviceRNGState

    state = GlobalRNGState().state_dict()
    extra = torch.cuda.device_count() + 1
    gpu_state = {**state, "torch_cuda": [torch.zeros(16, dtype=torch.uint8)] * extra}
    if torch.cuda.is_available():
        gpu_state["torch_cuda"][:-1] = torch.cuda.get_rng_state_all()
    expected = torch.rand(3)
    DeviceRNGState().load_state_dict(gpu_state)
    assert torch.equal(torch.rand(3), expected)


@CUDA
@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_cuda_run_returns_cpu_weights_and_checkpoints(algo, tmp_path):
    from torchrl_bpr import PolicyLibrary, TransitionSignal

    train, cfg, make_env = ALGOS[algo]
    on_gpu = dataclasses.replace(cfg, device="cuda")
    half = dataclasses.replace(on_gpu, total_frames=200)
    train(make_env, half, out_dir=tmp_path / "run", progress=False)
    # every tensor of its checkpoint is on the CPU: the run resumes on the CPU too
    resumed_on_cpu = train(make_env, dataclasses.replace(cfg), out_dir=tmp_path / "run",
                           progress=False)
    assert resumed_on_cpu.frames == cfg.total_frames
    result = train(make_env, on_gpu, out_dir=tmp_path / "gpu", progress=False)
    assert result.frames == cfg.total_frames and len(result.history) == 2
    assert all(t.device.type == "cpu" for t in result.policy.state_dict().values())
    assert not result.policy.training
    pc = result.policy_config
    signal = TransitionSignal(pc["observation_dim"], pc.get("action_dim", pc.get("num_actions")),
                              discrete=algo == "dqn")
    library = PolicyLibrary(signal, likelihood="gp")
    data = collect_transitions(make_env, result.policy, 30)
    library.expand("task", {}, result.policy, result.policy_config, data)
    loaded = PolicyLibrary.load(library.save(tmp_path / "lib"))
    assert _same_weights(loaded.policies[0], result.policy)


def test_an_env_of_no_device_is_put_on_the_cpu_for_a_policy_elsewhere():
    from torchrl_bpr.trainers.devices import placed_env

    env = PENDULUM()
    assert env.device is None
    assert placed_env(env, torch.device("cpu")) is env and env.device is None  # unchanged
    assert placed_env(env, torch.device("meta")).device == torch.device("cpu")


def test_the_devices_module_examples_hold():
    import doctest

    from torchrl_bpr.trainers import devices

    result = doctest.testmod(devices, optionflags=doctest.ELLIPSIS)
    assert result.attempted and not result.failed


def _warm_start_source(config: dict) -> torch.nn.Module:
    torch.manual_seed(123)
    return make_policy(config)


def test_a_warm_started_dqn_begins_from_the_given_q_network(tmp_path):
    from torchrl_bpr.trainers.dqn import dqn_policy_config, make_dqn_agent
    probe = CARTPOLE()
    source = _warm_start_source(dqn_policy_config(probe, TINY_DQN))
    probe.close()
    before = [p.detach().clone() for p in source.parameters()]
    agent = make_dqn_agent(CARTPOLE, TINY_DQN, init_policy=source)
    assert _same_weights(agent.policy, source)
    # the loss's target network is a copy of the same weights, not of the fresh init
    loss = agent.components["loss_module"]
    targets = list(loss.target_value_network_params.flatten_keys().values())
    assert all(torch.equal(t, s) for t, s in zip(targets, before))
    # training changes the trained copy, never the library's policy
    warm = train_dqn(CARTPOLE, TINY_DQN, out_dir=tmp_path / "warm", progress=False,
                     init_policy=source)
    cold = train_dqn(CARTPOLE, TINY_DQN, out_dir=tmp_path / "cold", progress=False)
    assert all(torch.equal(p, b) for p, b in zip(source.parameters(), before))
    assert not _same_weights(warm.policy, cold.policy)


def test_a_warm_started_td3_actor_begins_from_the_given_policy_and_its_critics_fresh():
    from torchrl_bpr.trainers.td3 import td3_policy_config
    probe = PENDULUM()
    source = _warm_start_source(td3_policy_config(probe, TINY_TD3))
    probe.close()
    torch.manual_seed(TINY_TD3.seed)
    warm = make_td3_agent(PENDULUM, TINY_TD3, init_policy=source)
    torch.manual_seed(TINY_TD3.seed)
    cold = make_td3_agent(PENDULUM, TINY_TD3)
    assert _same_weights(warm.policy, source) and not _same_weights(cold.policy, source)
    critic = [c.components["loss_module"].qvalue_network_params.flatten_keys().values()
              for c in (warm, cold)]
    assert all(torch.equal(a, b) for a, b in zip(*critic))  # the seeded draws are kept


def test_a_warm_start_from_another_architecture_is_refused():
    from torchrl_bpr.trainers.dqn import make_dqn_agent
    other = make_policy({"kind": "qvalue", "observation_dim": 4, "num_actions": 2,
                         "num_cells": [8], "activation": "relu"})
    with pytest.raises(ValueError, match="architecture.*shape"):
        make_dqn_agent(CARTPOLE, TINY_DQN, init_policy=other)
    broken = _warm_start_source({"kind": "qvalue", "observation_dim": 4, "num_actions": 2,
                                 "num_cells": [16], "activation": "relu"})
    with torch.no_grad():
        next(broken.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="non-finite"):
        make_dqn_agent(CARTPOLE, TINY_DQN, init_policy=broken)
