"""Train the source library of one task family: a policy per source task, its transition samples,
and the observation model fitted on them, saved as a ``PolicyLibrary``.

    python recipes/train_sources.py --domain nav2d --out zoo/nav2d
    python recipes/train_sources.py --domain my_families:PENDULUM --out zoo/pendulum

For each source task of the family (``torchrl_bpr.presets.get_family(D).sources``), with the
family's training settings (``TaskFamily.training``, a ``SourceTraining``; the flags below
override them):
1. train a policy: TD3 for continuous actions, DQN for discrete ones (``torchrl_bpr.sources``);
2. evaluate it deterministically in its own task (return, and the rate of reaching the goal),
   and once more on held-out episode seeds: training stops at the first evaluation that
   solves (the family's ``solved`` rule; or, with ``keep_best``, keeps the best one), so that
   evaluation is a selected one;
3. collect ``--samples`` transitions of its task under every policy of the library, with
   exploration noise (the data a transition model is fitted on: a target task is scored under
   every task's model while any library policy acts, so each model must have seen them all; the
   library keeps them all, the model uses the first ``--model-samples``);
4. expand the library with the task and save it (atomically) after every task, so an
   interrupted run keeps what it finished and resumes from there;
5. evaluate every source policy in every source task (the cross-task return matrix).

Writes ``OUT/`` (the library, which records ``--domain`` as given), ``OUT/results.json``
(each source policy's evaluation; ``docs/results_format.md``) and the trainer checkpoints and
CSV logs under ``--work`` (default ``OUT/../.work-<family name>``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary
from torchrl_bpr.harness import cli
from torchrl_bpr.presets import domain_help, same_family
from torchrl_bpr.sources import (
    cross_task_returns,
    heldout_evaluation,
    run_dir,
    source_name,
    task_seed,
    train_source,
    transition_signal,
)
from torchrl_bpr.trainers import collect_mixed_transitions

#: The flags that override the family's SourceTraining.
TRAINING_FLAGS = ("frames", "max_frames", "samples", "model_samples", "num_cells",
                  "eval_episodes", "lr", "eval_every")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domain", required=True, type=cli.domain, help=domain_help())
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


def main(argv=None) -> dict:
    args = parse_args(argv)
    family = envs.get_domain(args.domain)
    training = dataclasses.replace(family.training, **{
        k: getattr(args, k) for k in TRAINING_FLAGS if getattr(args, k) is not None})
    # The family's likelihood settings hold only for its own likelihood kind.
    likelihood = args.likelihood or family.likelihood
    likelihood_config = dict(family.likelihood_config) if likelihood == family.likelihood else {}
    work = args.work or args.out.parent / f".work-{family.name}"
    signal = transition_signal(args.domain)
    command = "python recipes/train_sources.py " + " ".join(sys.argv[1:] if argv is None else argv)

    if (args.out / "manifest.json").exists():  # resume: keep the tasks already trained
        library = PolicyLibrary.load(args.out)
        if not same_family(library.domain, args.domain) or library.signal != signal:
            raise ValueError(f"{args.out} holds a library of another domain or signal: {library}")
    else:
        library = PolicyLibrary(signal, likelihood=likelihood,
                                likelihood_config=likelihood_config, domain=args.domain)
    config = {**training.to_dict(), "likelihood": likelihood,
              "likelihood_config": likelihood_config}
    library.metadata.update(command=command, config=config)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {"sources": []}
    # A run stopped between a library save (which carries results.json over) and the results
    # write leaves results.json without the newest task: its entry is in the task's info.
    recorded = {s["name"] for s in results["sources"]}
    results["sources"] += [{"name": t.name, "params": t.params, **t.info}
                           for t in library.tasks if t.name not in recorded]

    indices = args.tasks if args.tasks is not None else range(len(family.sources))
    todo = [i for i in indices if source_name(family, i) not in library.names]
    for i in sorted(set(indices) - set(todo)):
        print(f"[{source_name(family, i)}] already in the library, skipped")

    # 1. a policy per new source task (trainer checkpoints make an interrupted run resume)
    trained = {}
    for i in todo:
        name, params = source_name(family, i), family.sources[i]
        t0 = time.time()
        result, evaluation = train_source(
            args.domain, training, i, seed=args.seed,
            out_dir=run_dir(work, training, args.seed, name, i), threads=args.threads,
            progress=not args.no_progress)
        trained[i] = (result, evaluation, time.time() - t0)
        print(
            f"[{name}] {params}: eval return {evaluation['mean_return']:.1f}, terminated "
            f"{evaluation['terminated_rate']:.1f}, solved {evaluation['solved']}, "
            f"{result.frames} frames, {result.wall_seconds:.0f} s"
        )

    # 2. each new task's samples under every policy of the library, its model, and the library
    policies = library.policies + [trained[i][0].policy for i in todo]
    for i in todo:
        name, params = source_name(family, i), family.sources[i]
        result, evaluation, seconds = trained[i]
        make_env = functools.partial(envs.make, args.domain, **params)
        data = collect_mixed_transitions(
            make_env,
            policies,
            training.samples,
            exploration_sigma=training.exploration,
            seed=args.seed + i,
        )
        model = library.fit_model(data[: training.model_samples])
        entry = {
            "name": name,
            "params": params,
            "seed": task_seed(training, args.seed, i),
            "frames": result.frames,
            "train_wall_seconds": round(result.wall_seconds, 1),
            "total_wall_seconds": round(seconds, 1),
            **evaluation,
            "heldout": heldout_evaluation(args.domain, params, result.policy, training, i),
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
        index = int(task.name.rsplit("-", 1)[1])  # "<family>-<source index>"
        heldout = heldout_evaluation(args.domain, task.params, task.policy, training, index)
        for s in results["sources"]:
            if s["name"] == task.name:
                s["heldout"] = heldout
        print(f"[{task.name}] held-out evaluation: mean return {heldout['mean_return']:.1f}")
    if missing:
        _write_json(results_path, results)

    # 3. the cross-task return matrix: every source policy in every source task, so that "each
    # policy solves its own task better than the others' policies do" is measured, not assumed
    if todo or "cross_task_returns" not in results:
        results["cross_task_returns"] = cross_task_returns(args.domain, library,
                                                           training.eval_episodes)
        _write_json(results_path, results)
    return results


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


if __name__ == "__main__":
    main()
