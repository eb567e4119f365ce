"""Where a TD3 training frame's time goes: the project's trainer against stable-baselines3, stage
by stage, in one run (the profile behind ``td3_throughput.py``'s frames per second).

    python benchmarks/td3_step_profile.py --out benchmarks/results/td3_step_profile.json

A training frame costs one collection step plus one gradient step (utd 1). This times, per
frame and per gradient step, with the settings of ``td3_throughput.py`` (batch 256, 256x256,
policy delay 2):

- ``collect``: frames of the project's collector (torchrl ``Collector``, exploration policy,
  batches of 200) against stable-baselines3's ``learn`` with ``gradient_steps=0`` (its env step,
  policy ``predict``, noise and buffer ``add``);
- ``sample``: drawing the update batches from the replay buffer, all the steps of a collector
  batch in one call as the trainer does, against stable-baselines3's ``ReplayBuffer.sample``;
- ``update``: one gradient step. For ours it is ``make_td3_agent(...).update``, the function the
  trainer calls, with its stages timed by wrapping the loss and optimiser methods it calls
  (``value_loss``, ``actor_loss``, the two ``Adam.step``, ``SoftUpdate.step``; the rest is
  backward and ``zero_grad``); for stable-baselines3 it is ``TD3.train(gradient_steps=1)`` minus
  its sampling;
- the top operators of a ``torch.profiler`` trace of ours' updates, by self CPU time;
- ``ours_plain``: the same for ``TD3Config(update="plain")`` (the gradient step in plain torch;
  same collector and buffer, so its collection time is ours').

The buffers hold the same ``frames`` random transitions of the env. Times are medians of
``repeats`` rounds; read the ratios, which come from one process.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torchrl
from torch.profiler import ProfilerActivity, profile

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.trainers import TD3Config, make_td3_agent
from torchrl_bpr.trainers.loop import TRANSITION_KEYS, _collector, build_replay_buffer

# The settings of td3_throughput.py, from that file: one definition of the shared TD3 setup.
_spec = importlib.util.spec_from_file_location(
    "td3_throughput", Path(__file__).resolve().with_name("td3_throughput.py"))
_throughput = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_throughput)
HYPER = _throughput.HYPER
_torchrl_env = _throughput._torchrl_env
sb3_available = _throughput.sb3_available
FULL = dict(frames=5000, updates=400, collect_frames=2000, batch_size=256, num_cells=(256, 256),
            repeats=5)
QUICK = dict(frames=300, updates=8, collect_frames=200, batch_size=32, num_cells=(16,),
             repeats=1)
FRAMES_PER_BATCH = 200


def _random_transitions(env_id: str, frames: int, seed: int):
    """``frames`` transitions of uniformly random actions, as numpy arrays."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    data = {k: [] for k in ("obs", "action", "reward", "next_obs", "terminated", "truncated")}
    for _ in range(frames):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k, v in zip(data, (obs, action, reward, next_obs, terminated, truncated)):
            data[k].append(v)
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return {k: np.asarray(v, dtype=np.float32) for k, v in data.items()}


def _td3_config(cfg: dict, seed: int) -> TD3Config:
    return TD3Config(
        batch_size=cfg["batch_size"], num_cells=tuple(cfg["num_cells"]), lr=HYPER["lr"],
        gamma=HYPER["gamma"], tau=HYPER["tau"], policy_update_delay=HYPER["policy_delay"],
        policy_noise=HYPER["policy_noise"], noise_clip=HYPER["noise_clip"],
        exploration_sigma=HYPER["exploration_sigma"], buffer_size=cfg["frames"], seed=seed,
        frames_per_batch=FRAMES_PER_BATCH,
    )


class _StageTimer:
    """Accumulates wall time of wrapped callables by stage name."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def wrap(self, obj, attr: str, stage: str) -> None:
        fn = getattr(obj, attr)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t

        setattr(obj, attr, timed)


def profile_ours(env_id: str, cfg: dict, data: dict, seed: int, update: str = "torchrl",
                 collect: bool = True) -> dict:
    import dataclasses

    from tensordict import TensorDict

    torch.manual_seed(seed)
    make_env = functools.partial(_torchrl_env, env_id)
    config = dataclasses.replace(_td3_config(cfg, seed), update=update)
    agent = make_td3_agent(make_env, config)
    n = len(data["reward"])
    batch = TensorDict(
        {
            "observation": torch.from_numpy(data["obs"]),
            "action": torch.from_numpy(data["action"]),
            ("next", "observation"): torch.from_numpy(data["next_obs"]),
            ("next", "reward"): torch.from_numpy(data["reward"]).unsqueeze(-1),
            ("next", "terminated"): torch.from_numpy(data["terminated"]).bool().unsqueeze(-1),
            ("next", "truncated"): torch.from_numpy(data["truncated"]).bool().unsqueeze(-1),
        },
        batch_size=[n],
    )
    batch["next", "done"] = batch["next", "terminated"] | batch["next", "truncated"]
    replay_buffer = build_replay_buffer(config)
    replay_buffer.extend(batch.select(*TRANSITION_KEYS, strict=False))

    loss = agent.components["loss_module"]
    timer = _StageTimer()
    timer.wrap(agent.components["optimizer_critic"], "step", "critic_adam_step")
    timer.wrap(agent.components["optimizer_actor"], "step", "actor_adam_step")
    if update == "torchrl":  # the plain update calls neither the loss methods nor SoftUpdate
        timer.wrap(loss, "value_loss", "critic_loss_forward")
        timer.wrap(loss, "actor_loss", "actor_loss_forward")
        timer.wrap(agent.components["target_updater"], "step", "target_update")

    updates = cfg["updates"]
    sample_s, update_s, stages = [], [], []
    index = 0
    for _ in range(cfg["repeats"] + 1):  # the first round warms up
        timer.seconds.clear()
        t = time.perf_counter()
        samples = replay_buffer.sample(updates * config.batch_size).reshape(
            updates, config.batch_size)
        t_sampled = time.perf_counter()
        for step_batch in samples.unbind(0):  # views, as the trainer hands them
            agent.update(step_batch, index)
            index += 1
        t_done = time.perf_counter()
        sample_s.append((t_sampled - t) / updates)
        update_s.append((t_done - t_sampled) / updates)
        stages.append({k: v / updates for k, v in timer.seconds.items()})
    sample_s, update_s, stages = sample_s[1:], update_s[1:], stages[1:]
    update_ms = 1e3 * statistics.median(update_s)
    stage_ms = {k: 1e3 * statistics.median(s[k] for s in stages) for k in stages[0]}
    rest = "backward_and_zero_grad" if update == "torchrl" else "forward_backward_and_polyak"
    stage_ms[rest] = update_ms - sum(stage_ms.values())

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        samples = replay_buffer.sample(updates * config.batch_size).reshape(
            updates, config.batch_size)
        for step_batch in samples.unbind(0):  # views, as the trainer hands them
            agent.update(step_batch, index)
            index += 1
    top = [
        {"op": e.key, "self_cpu_ms_per_update": round(e.self_cpu_time_total / 1e3 / updates, 4),
         "calls_per_update": round(e.count / updates, 2)}
        for e in sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:20]
    ]

    timings = {"sample_ms_per_update": 1e3 * statistics.median(sample_s),
               "update_ms": update_ms, "update_stages_ms": stage_ms, "profile_top_ops": top}
    if not collect:
        return timings
    collector = _collector(make_env, agent.exploration_policy, seed=seed,
                           frames_per_batch=FRAMES_PER_BATCH,
                           total_frames=cfg["collect_frames"] * (cfg["repeats"] + 1))
    per_frame, t = [], time.perf_counter()
    collected = 0
    try:
        for b in collector:
            replay_buffer.extend(b.reshape(-1).select(*TRANSITION_KEYS))
            collected += b.numel()
            if collected % cfg["collect_frames"] == 0:
                now = time.perf_counter()
                per_frame.append((now - t) / cfg["collect_frames"])
                t = now
    finally:
        collector.shutdown()
    return {"collect_ms_per_frame": 1e3 * statistics.median(per_frame[1:] or per_frame),
            **timings}


def profile_sb3(env_id: str, cfg: dict, data: dict, seed: int) -> dict:
    import stable_baselines3
    from stable_baselines3.common.logger import configure

    env = gym.make(env_id)
    # A buffer with room for the collection rounds, no random warm-up, no updates in learn().
    model = _throughput.make_sb3_td3(
        env, {**cfg, "frames": cfg["frames"] * 4, "init_random_frames": 0}, seed,
        gradient_steps=0)
    model.set_logger(configure(None, []))  # train() logs; learn() would set this up
    rb = model.replay_buffer
    for i in range(len(data["reward"])):
        rb.add(data["obs"][i : i + 1], data["next_obs"][i : i + 1], data["action"][i : i + 1],
               data["reward"][i : i + 1], data["terminated"][i : i + 1],
               [{"TimeLimit.truncated": bool(data["truncated"][i])}])
    updates = cfg["updates"]
    sample_s, train_s = [], []
    for _ in range(cfg["repeats"] + 1):
        t = time.perf_counter()
        for _ in range(updates):
            rb.sample(cfg["batch_size"], env=model._vec_normalize_env)
        t_sampled = time.perf_counter()
        model.train(gradient_steps=updates, batch_size=cfg["batch_size"])
        t_done = time.perf_counter()
        sample_s.append((t_sampled - t) / updates)
        train_s.append((t_done - t_sampled) / updates)
    sample_ms = 1e3 * statistics.median(sample_s[1:])
    train_ms = 1e3 * statistics.median(train_s[1:])
    per_frame = []
    model.learn(total_timesteps=cfg["collect_frames"], reset_num_timesteps=False)  # warm-up
    for _ in range(cfg["repeats"]):
        t = time.perf_counter()
        model.learn(total_timesteps=cfg["collect_frames"], reset_num_timesteps=False)
        per_frame.append((time.perf_counter() - t) / cfg["collect_frames"])
    env.close()
    return {
        "sb3": stable_baselines3.__version__,
        "collect_ms_per_frame": 1e3 * statistics.median(per_frame),
        "sample_ms_per_update": sample_ms,
        "update_ms": train_ms - sample_ms,  # train() samples its own batches
        "train_ms_per_gradient_step": train_ms,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--note", default=None, help="conditions of the run, kept in the JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(QUICK if args.quick else FULL)
    t0 = time.perf_counter()
    data = _random_transitions(args.env, cfg["frames"], args.seed)
    rows = {"ours": profile_ours(args.env, cfg, data, args.seed)}
    # TD3Config(update="plain"): the same collector and buffer, so only the update is timed
    rows["ours_plain"] = {
        "collect_ms_per_frame": rows["ours"]["collect_ms_per_frame"],
        **profile_ours(args.env, cfg, data, args.seed, update="plain", collect=False)}
    rows["sb3"] = (profile_sb3(args.env, cfg, data, args.seed) if sb3_available()
                   else {"skipped": "stable_baselines3 is not installed"})
    ratios, plain_ratios = {}, {}
    if "skipped" not in rows["sb3"]:
        for key in ("collect_ms_per_frame", "sample_ms_per_update", "update_ms"):
            ratios[key] = rows["ours"][key] / rows["sb3"][key]
            plain_ratios[key] = rows["ours_plain"][key] / rows["sb3"][key]
        frame = {m: rows[m]["collect_ms_per_frame"] + rows[m]["sample_ms_per_update"]
                 + rows[m]["update_ms"] for m in rows}
        ratios["frame_ms_estimate"] = frame["ours"] / frame["sb3"]
        plain_ratios["frame_ms_estimate"] = frame["ours_plain"] / frame["sb3"]
        for m in rows:
            rows[m]["frame_ms_estimate"] = frame[m]
    result = benchmark_record(
        "td3_step_profile", argv, started=t0, quick=args.quick, threads=args.threads,
        env=args.env, config={**{k: list(v) if isinstance(v, tuple) else v
                                 for k, v in cfg.items()}, **HYPER},
        torchrl=torchrl.__version__, **({"note": args.note} if args.note else {}),
        rows=rows, ours_over_sb3_time=ratios, ours_plain_over_sb3_time=plain_ratios)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
