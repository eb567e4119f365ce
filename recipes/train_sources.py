"""Train the source library of one task family: a policy per source task, its transition samples,
and the observation model fitted on them, saved as a ``PolicyLibrary``.

    python recipes/train_sources.py --domain nav2d --out zoo/nav2d

For each source task of the domain (``torchrl_bpr.envs.get_domain(D).sources``):
1. train a policy: TD3 for continuous actions, DQN for CartPole (``torchrl_bpr.trainers``);
2. evaluate it deterministically in its own task (return, and the rate of reaching the goal),
   and once more on held-out episode seeds: training stops at the first evaluation that
   solves (or, with ``keep_best``, keeps the best one), so that evaluation is a selected one;
3. collect ``--samples`` transitions with exploration noise (the data a transition model is
   fitted on; the library keeps them all, the model uses the first ``--model-samples``);
4. expand the library with the task and save it (atomically) after every task, so an
   interrupted run keeps what it finished and resumes from there;
5. evaluate every source policy in every source task (the cross-task return matrix).

Writes ``OUT/`` (the library), ``OUT/results.json`` (each source policy's evaluation) and the
trainer checkpoints and CSV logs under ``--work`` (default ``OUT/../.work-<domain>``).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary, TransitionSignal
from torchrl_bpr.harness import cli
from torchrl_bpr.trainers import (
    DQNConfig,
    TD3Config,
    collect_mixed_transitions,
    evaluate_policy,
    train_until_solved,
)

# -- hyperparameters, per domain: everything a run depends on is here ---------------------------
# A policy trains for `frames`; while it does not yet solve its own task (SOLVED) training goes
# on in steps of `extend_frames` (default `frames // 2`), up to `max_frames`: TD3 and DQN runs
# of a fixed length solve these tasks at different frame counts per seed
# (shared/reference/training-notes.md).
SOLVED = {
    "nav2d": lambda ev: ev["terminated_rate"] == 1.0,  # reaches the goal in every episode
    "cartpole": lambda ev: ev["mean_return"] >= 95,  # of 100
    "lunarlander": lambda ev: ev["mean_return"] >= 200,
}
DEFAULTS = {
    # 2-D Navigation: with lr 1e-3 and 128x128 networks TD3 reached the goal (return -66) by 4k
    # frames and stayed there to 24k; with lr 3e-4 and 256x256 it found the goal at 4k frames
    # and lost it again by 8k (eval/return.csv under --work of
    #   python recipes/train_sources.py --domain nav2d --tasks 0 --out /tmp/lr --lr 3e-4
    #       --num-cells 256 256 --frames 40000 --max-frames 40000 --eval-every 4000
    # and the same with --lr 1e-3 --num-cells 128 128 --frames 24000 --max-frames 24000).
    "nav2d": dict(
        algo="td3",
        frames=8_000,
        max_frames=32_000,
        lr=1e-3,
        num_cells=(128, 128),
        eval_max_steps=100,
        likelihood="gp",
        # The paper's fixed delta = 1, l = 2, eps^2 = 0.1 make the GP overconfident where rewards
        # of magnitude ~10 are far from its zero prior mean: away from the samples every model
        # is wrong by several standard deviations and the belief wanders (ours -88 against the
        # oracle's -66.5 on the 12 targets, identification median 11 steps). Hyperparameters
        # fitted by marginal likelihood give -69.5, median 1.5 steps (docs/results.md).
        likelihood_config={"fit_hyperparameters": True, "fit_iterations": 200},
        samples=2000,
        model_samples=200,
        exploration=0.3,
        eval_episodes=10,
    ),
    "cartpole": dict(
        algo="dqn",
        frames=40_000,
        max_frames=100_000,
        num_cells=(64, 64),
        eval_max_steps=100,
        likelihood="gp",
        samples=2000,
        model_samples=200,
        exploration=0.1,
        eval_episodes=10,
    ),
    # LunarLander: the three sources train independently (seeds per task), so they can run as
    # parallel processes sharing --work, one --tasks each, and a last run without --tasks
    # assembles the library from their checkpoints (docs/results.md: commands, wall times).
    # gamma 0.98, lr 1e-3 and 10k random frames are rl-baselines3-zoo's tuned TD3 settings for
    # LunarLanderContinuous. With the TD3 paper's gamma 0.99, lr 3e-4 and 1k random frames,
    # sources 0 and 2 were unsolved at 300k frames (session 2; source 0 hovered to the 1000-step
    # limit); with these, source 0 solved at 200k and source 1 at 300k. Source 2's evaluation
    # swings between checkpoints (10 episodes: -26.7 at 300k, -20.8 at 450k, 105.5 at 500k; the
    # trainer's 5-episode one 147 at 350k, -102 at 400k, 221 at 450k), so past 200k it is
    # evaluated at every 50k checkpoint and kept at the first that solves, up to 800k (none
    # did, session 4: the recipe's evaluation was 128.2 at 800k). So source 2 is retrained from
    # seed 2001 (seed_offsets: its checkpoints go to <work>/lunarlander-2-seed2001), to 800k
    # frames in sessions 5-6: unsolved as well (the trainer's 5-episode evaluations -213 to 205,
    # the best 205 at 550k; the recipe's 10-episode one 20.1 at 800k). Only the newest
    # checkpoint is kept, so a policy that solved between evaluations is lost. keep_best
    # (session 6): a source that never solves comes back as its best-evaluated policy, not its
    # last. Source 2's task is harder than its neighbours: its +0.5 leaves no
    # command that fires the left booster, and gymnasium's hand-written controller, which lands
    # at (0, 0.45) in 20 of 20 episodes, lands at (0, 0.5) in 7 of 20, mean -104
    # (recipes/lunarlander_heuristic.py, on the results page). Third try, sessions 7-8: seed
    # 2002 with keep_best, evaluated every 25k frames past 200k, to 800k: unsolved too (best
    # and last evaluation 164.4 at 800k, 83.4 on held-out seeds); zoo/lunarlander holds it.
    # Sources 0 and 1 resume at their solving checkpoints, so the step changes nothing for them.
    "lunarlander": dict(
        seed_offsets={2: 2},
        keep_best=True,
        algo="td3",
        frames=200_000,
        max_frames=800_000,
        extend_frames=25_000,
        gamma=0.98,
        lr=1e-3,
        init_random_frames=10_000,
        num_cells=(256, 256),
        eval_max_steps=1000,
        likelihood="gp",
        samples=2000,
        model_samples=500,
        exploration=0.1,
        eval_episodes=10,
    ),
    # Ant-Navigation: a modest budget on 2 CPU cores (75-87 frames/s per process with two
    # running, ~40 with three): 100k frames per source, checkpointed every 25k. The
    # paper does not give its budget; issue 7 asks only that each source policy does better on
    # its own task than the others' policies (the cross-task matrix in results.json).
    "ant": dict(
        algo="td3",
        frames=100_000,
        max_frames=100_000,
        num_cells=(256, 256),
        eval_max_steps=100,
        likelihood="mlp",
        samples=100_000,  # the largest size of the paper's sample-size sweep (Table 4)
        model_samples=50_000,
        exploration=0.1,
        eval_episodes=10,
        likelihood_config={"variance": 0.1},
    ),
    # Humanoid-Navigation: a modest budget too, 150k frames per source (checkpoints every
    # 37.5k): ~41 min per source with two training at once (55-65 frames/s each). With the
    # goal bonus of 1000 every source reaches its goal by 150k frames (docs/results.md).
    "humanoid": dict(
        algo="td3",
        frames=150_000,
        max_frames=150_000,
        num_cells=(256, 256),
        eval_max_steps=1000,
        likelihood="mlp",
        samples=100_000,  # the largest size of the paper's sample-size sweep (Table 4)
        model_samples=50_000,
        exploration=0.1,
        eval_episodes=10,
        # Hidden 128x128 reward models: with 4 of them a belief update costs 0.047 ms, 7.6% of a
        # torchrl Humanoid step; with 256x256 it is 0.138 ms, 22% (issue 7 asks < 10%;
        # benchmarks/results/belief_update_mlp.json). The four nets' weights must fit the
        # core's 2 MB L2: at B = 1 each layer is a matrix-vector product bound by memory.
        # The goal bonus of 1000 (on ~2% of the steps, each ending its episode) is what the
        # rest of the settings are about (issue 7 closing note, session 6):
        # - Huber loss (delta 0.3 reward units), 30k updates: an MSE fit spent itself on the
        #   bonus, leaving the everyday rewards (whose distance term tells the tasks apart) off
        #   by ~1; 2000 updates left humanoid-3 underfitted (median error 0.27, against 0.03).
        # - fit_episode_ends=False: fitted on the bonus steps, a model predicts 1000 inside its
        #   own goal region, which a target with a farther goal crosses for a few steps without
        #   one; those steps pushed the belief off the right source at the end of every
        #   successful episode.
        # - Student's t noise (df 1, squared scale 0.01): the bonus step itself, which every
        #   model now misses alike, then moves the belief by ~0.001 nat instead of ~400.
        # Reuse (12 targets x 10 trials; exploratory /tmp runs but the first): 680.2 with the
        # session-5 settings (Gaussian, var 1, Huber 1, 2000 updates); 880.2 Gaussian + episode
        # ends left out; 933.3 Student's t with them in; 1026.8 both (BPR 968.4). df 1-2,
        # scale^2 0.003-0.1: 1010-1031.
        likelihood_config={"variance": 0.01, "df": 1.0, "num_cells": (128, 128),
                           "huber_delta": 0.3, "steps": 30_000, "fit_episode_ends": False},
    ),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True, choices=sorted(DEFAULTS))
    p.add_argument("--out", required=True, type=cli.output_dir, help="library directory to write")
    p.add_argument("--work", type=cli.output_dir, default=None, help="checkpoints and logs")
    p.add_argument("--frames", type=cli.positive_int, default=None,
                   help="training frames per source policy")
    p.add_argument(
        "--max-frames",
        type=cli.positive_int,
        default=None,
        help="train on (in steps of frames/2) until the policy solves its task, up to this",
    )
    p.add_argument("--samples", type=cli.positive_int, default=None,
                   help="transitions stored per task")
    p.add_argument(
        "--model-samples",
        type=cli.positive_int,
        default=None,
        help="transitions the observation model is fitted on (the first ones)",
    )
    p.add_argument("--likelihood", choices=["gp", "mlp"], default=None)
    p.add_argument("--num-cells", type=cli.positive_int, nargs="+", default=None)
    p.add_argument("--lr", type=cli.positive_float, default=None,
                   help="learning rate of the trainer")
    p.add_argument("--eval-every", type=cli.positive_int, default=None,
                   help="frames between evaluations logged during training (default frames/4)")
    p.add_argument("--eval-episodes", type=cli.positive_int, default=None)
    p.add_argument(
        "--tasks",
        type=cli.non_negative_int,
        nargs="+",
        default=None,
        help="indices of the source tasks to train (default: all)",
    )
    p.add_argument("--seed", type=cli.non_negative_int, default=0)
    p.add_argument("--threads", type=cli.positive_int, default=None, help="torch.set_num_threads")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cli.check_indices(p, "--tasks", args.tasks, len(envs.get_domain(args.domain).sources),
                      f"{args.domain} source tasks")
    cli.check_new_library_dir(p, args.domain, args.out)
    return args


def trainer_config(algo: str, cfg: dict, args, task_index: int):
    common = dict(
        total_frames=cfg["frames"],
        num_cells=tuple(cfg["num_cells"]),
        eval_max_steps=cfg["eval_max_steps"],
        seed=task_seed(cfg, args, task_index),
        num_threads=args.threads,
        **{k: cfg[k] for k in ("lr", "gamma", "init_random_frames") if k in cfg},
    )
    cls = DQNConfig if algo == "dqn" else TD3Config
    fpb = cls.frames_per_batch
    return cls(
        **common,
        eval_every=max(fpb, cfg.get("eval_every") or cfg["frames"] // 4),
        checkpoint_every=_multiple(cfg["frames"] // 4, fpb),
    )


def task_seed(cfg: dict, args, index: int) -> int:
    """The training seed of source ``index``: ``--seed + 1000 * index`` plus the domain's offset."""
    return args.seed + 1000 * index + cfg.get("seed_offsets", {}).get(index, 0)


def run_dir(work: Path, cfg: dict, args, name: str, index: int) -> Path:
    """Checkpoints of source ``index``; a reseeded source gets its own (its seed is in the name)."""
    seed = task_seed(cfg, args, index)
    return work / name if seed == args.seed + 1000 * index else work / f"{name}-seed{seed}"


def _multiple(value: int, base: int) -> int:
    return max(base, value // base * base)


def heldout_evaluation(make_env, policy, cfg: dict, args, index: int) -> dict:
    """The policy's evaluation on episode seeds that chose nothing (``20_000 + index``): the
    selection evaluation (seeds ``10_000 + index``) decided when training stopped and, with
    ``keep_best``, which policy was kept, so its return is biased upwards."""
    ev = evaluate_policy(make_env, policy, cfg["eval_episodes"], seed=20_000 + index,
                         success_key=envs.get_domain(args.domain).success_key)
    solved = SOLVED.get(args.domain)
    ev["solved"] = None if solved is None else bool(solved(ev))
    return {k: ev[k] for k in ("mean_return", "returns", "terminated_rate", "mean_length",
                               "success_rate", "solved") if k in ev}


def train_source(make_env, cfg: dict, args, index: int, out_dir: Path):
    """Train for ``frames``, then on in steps of ``frames / 2`` until solved or ``max_frames``
    (with ``keep_best``, an unsolved source is its best-evaluated policy)."""
    return train_until_solved(
        make_env, trainer_config(cfg["algo"], cfg, args, index),
        solved=SOLVED.get(args.domain), max_frames=cfg["max_frames"],
        extend_frames=cfg.get("extend_frames", cfg["frames"] // 2),
        eval_episodes=cfg["eval_episodes"],
        eval_seed=10_000 + index, out_dir=out_dir, progress=not args.no_progress,
        success_key=envs.get_domain(args.domain).success_key, keep_best=cfg.get("keep_best", False),
    )


def main(argv=None) -> dict:
    args = parse_args(argv)
    info = envs.get_domain(args.domain)
    cfg = dict(DEFAULTS[args.domain])
    for key in (
        "frames",
        "max_frames",
        "samples",
        "model_samples",
        "likelihood",
        "num_cells",
        "eval_episodes",
        "lr",
        "eval_every",
    ):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    cfg["model_samples"] = min(cfg["model_samples"], cfg["samples"])
    cfg["max_frames"] = max(cfg["max_frames"], cfg["frames"])
    work = args.work or args.out.parent / f".work-{args.domain}"
    signal = TransitionSignal(
        info.observation_dim, info.action_dim, targets=info.signal, discrete=info.discrete_actions
    )
    # The domain's likelihood settings hold only for its default likelihood kind.
    likelihood_config = dict(cfg.get("likelihood_config", {}))
    if cfg["likelihood"] != DEFAULTS[args.domain]["likelihood"]:
        likelihood_config = {}
    command = "python recipes/train_sources.py " + " ".join(sys.argv[1:] if argv is None else argv)

    if (args.out / "manifest.json").exists():  # resume: keep the tasks already trained
        library = PolicyLibrary.load(args.out)
        if library.domain != args.domain or library.signal != signal:
            raise ValueError(f"{args.out} holds a library of another domain or signal: {library}")
    else:
        library = PolicyLibrary(
            signal,
            likelihood=cfg["likelihood"],
            likelihood_config=likelihood_config,
            domain=args.domain,
        )
    library.metadata.update(
        command=command, config={k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}
    )
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {"sources": []}
    # A run stopped between a library save (which carries results.json over) and the results
    # write leaves results.json without the newest task: its entry is in the task's info.
    recorded = {s["name"] for s in results["sources"]}
    results["sources"] += [{"name": t.name, "params": t.params, **t.info}
                           for t in library.tasks if t.name not in recorded]

    indices = args.tasks if args.tasks is not None else range(len(info.sources))
    todo = [i for i in indices if f"{args.domain}-{i}" not in library.names]
    for i in sorted(set(indices) - set(todo)):
        print(f"[{args.domain}-{i}] already in the library, skipped")

    # 1. a policy per new source task (trainer checkpoints make an interrupted run resume)
    trained = {}
    for i in todo:
        name, params = f"{args.domain}-{i}", info.sources[i]
        make_env = functools.partial(envs.make, args.domain, **params)
        t0 = time.time()
        out_dir = run_dir(work, cfg, args, name, i)
        result, evaluation = train_source(make_env, cfg, args, i, out_dir)
        trained[i] = (result, evaluation, time.time() - t0)
        print(
            f"[{name}] {params}: eval return {evaluation['mean_return']:.1f}, terminated "
            f"{evaluation['terminated_rate']:.1f}, solved {evaluation['solved']}, "
            f"{result.frames} frames, {result.wall_seconds:.0f} s"
        )

    # 2. each new task's samples under every policy of the library, its model, and the library
    policies = library.policies + [trained[i][0].policy for i in todo]
    for i in todo:
        name, params = f"{args.domain}-{i}", info.sources[i]
        result, evaluation, seconds = trained[i]
        make_env = functools.partial(envs.make, args.domain, **params)
        data = collect_mixed_transitions(
            make_env,
            policies,
            cfg["samples"],
            exploration_sigma=cfg["exploration"],
            seed=args.seed + i,
        )
        model = library.fit_model(data[: cfg["model_samples"]])
        entry = {
            "name": name,
            "params": params,
            "seed": task_seed(cfg, args, i),
            "frames": result.frames,
            "train_wall_seconds": round(result.wall_seconds, 1),
            "total_wall_seconds": round(seconds, 1),
            **evaluation,
            "heldout": heldout_evaluation(make_env, result.policy, cfg, args, i),
        }
        library.expand(
            name,
            params,
            result.policy,
            result.policy_config,
            data,
            model=model,
            info={k: v for k, v in entry.items() if k != "returns"},
        )
        library.save(args.out)  # after every task: a crash loses no finished task
        results["sources"] = [s for s in results["sources"] if s["name"] != name] + [entry]
        results.update(
            domain=args.domain,
            recipe="train_sources",
            command=command,
            config=library.metadata["config"],
        )
        _write_json(results_path, results)

    # A library made before the held-out evaluation existed gets it now (a few episodes).
    missing = [j for j, t in enumerate(library.tasks)
               if not any(s["name"] == t.name and "heldout" in s for s in results["sources"])]
    for j in missing:
        task = library.tasks[j]
        make_env = functools.partial(envs.make, args.domain, **task.params)
        index = int(task.name.rsplit("-", 1)[1])  # "<domain>-<source index>"
        heldout = heldout_evaluation(make_env, task.policy, cfg, args, index)
        for s in results["sources"]:
            if s["name"] == task.name:
                s["heldout"] = heldout
        print(f"[{task.name}] held-out evaluation: mean return {heldout['mean_return']:.1f}")
    if missing:
        _write_json(results_path, results)

    # 3. the cross-task return matrix: every source policy in every source task, so that "each
    # policy solves its own task better than the others' policies do" is measured, not assumed
    if todo or "cross_task_returns" not in results:
        results["cross_task_returns"] = cross_task_returns(args.domain, library, cfg["eval_episodes"])
        _write_json(results_path, results)
    return results


def cross_task_returns(domain: str, library: PolicyLibrary, episodes: int) -> dict:
    """Mean deterministic return (and, in the goal domains, the share of episodes reaching the
    goal) of policy i (rows) in task j (columns), same seeds as step 1."""
    success_key = envs.get_domain(domain).success_key
    returns, success = [], []
    for policy in library.policies:
        returns.append([])
        success.append([])
        for j, task in enumerate(library.tasks):
            make_env = functools.partial(envs.make, domain, **task.params)
            ev = evaluate_policy(make_env, policy, episodes, seed=10_000 + j, success_key=success_key)
            returns[-1].append(ev["mean_return"])
            success[-1].append(ev.get("success_rate"))
    out = {"policies": library.names, "tasks": library.names, "episodes": episodes,
           "mean_return": returns}
    if success_key is not None:
        out["success_rate"] = success
    return out


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


if __name__ == "__main__":
    main()
