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
5. choose the observation model on the sources' stored transitions alone
   (``--observation-model selected``, the default: every candidate model is fitted on the first
   ``--model-samples`` of each task and scored by the log-likelihood of the next 1000, which it
   never saw; ``torchrl_bpr.likelihoods.selection``), or take the paper's (``paper``) or the
   family's fixed one (``family``), and refit every task's model with it. A complete library
   run again refits only: ``python recipes/train_sources.py --domain D --out zoo/D`` remakes the
   models of a library from its stored transitions without training anything;
6. evaluate every source policy in every source task (the cross-task return matrix).

A library's sources are trained alike: a run that would train new tasks into a library with
other settings than its tasks were trained with (each task records its own, ``training`` in its
``results.json`` entry) is refused before any work, naming the settings and their recorded
values; run the command that made the library again (the same flags) to resume it.

Writes ``OUT/`` (the library, which records ``--domain`` as given), ``OUT/results.json``
(each source policy's evaluation; ``docs/results_format.md``) and the trainer checkpoints and
logs under ``--work`` (default ``OUT/../.work-<family name>``; torchrl's CSVLogger, or with
``--logger tensorboard`` / ``wandb`` that logger).

The source policies of step 1 train independently, each from its own seed: ``--workers N``
trains N at once in processes of this machine, ``--ray`` as tasks of a local Ray and
``--ray HOST:6379`` on a Ray cluster (``--work`` on storage every node sees;
``docs/scale_out.md``); the library is the same. ``--device cuda`` trains the policies and
fits the observation models on a GPU (the environments stay on the CPU; what is saved is on
the CPU, so the library loads anywhere). A run holds a lock on ``--out`` (the file
``.OUT.lock`` beside it) until it ends: a second run into the same ``--out`` is refused.
"""

import dataclasses
import sys
from pathlib import Path
from typing import ClassVar

import torch

import torchrl_bpr.envs as envs
from torchrl_bpr import sources
from torchrl_bpr._io import InUseError, exclusive_lock
from torchrl_bpr.executor import describe
from torchrl_bpr.experiments import cli
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.presets import domain_help
from torchrl_bpr.sources import OBSERVATION_MODELS, training_settings

# The --help text of a flag that overrides the family's SourceTraining.
FAMILY = "the family's SourceTraining value"


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags; every training setting defaults to the family's ``SourceTraining``."""

    domain: str = arg(help=domain_help(), type=cli.domain)
    out: Path = arg(help="library directory to write", type=cli.output_dir)
    work: Path | None = arg(None, "checkpoints and logs", type=cli.output_dir,
                            default_text="OUT/../.work-<family name>")
    frames: int | None = arg(None, "training frames per source policy", type=cli.positive_int,
                             default_text=FAMILY)
    max_frames: int | None = arg(
        None, "train on (in steps of frames/2) until the policy solves its task, up to this",
        type=cli.positive_int, default_text=FAMILY)
    samples: int | None = arg(None, "transitions stored per task", type=cli.samples,
                              default_text=FAMILY)
    model_samples: int | None = arg(
        None, "transitions the observation model is fitted on (the first ones)",
        type=cli.samples, default_text=FAMILY)
    likelihood: str | None = arg(None, "the observation model's kind", choices=["gp", "mlp"],
                                 default_text="the family's likelihood")
    observation_model: str = arg("selected", "the observation model: chosen on the sources' "
                                 "held-out transitions, the paper's, or the family's "
                                 "likelihood_config", choices=list(OBSERVATION_MODELS))
    num_cells: list[int] | None = arg(None, "hidden layer sizes of the networks",
                                      type=cli.positive_int, nargs="+", default_text=FAMILY)
    lr: float | None = arg(None, "learning rate of the trainer", type=cli.positive_float,
                           default_text=FAMILY + " or the trainer's")
    eval_every: int | None = arg(None, "frames between evaluations logged during training",
                                 type=cli.positive_int, default_text=FAMILY + " or frames/4")
    eval_episodes: int | None = arg(None, "episodes of the evaluation that decides 'solved'",
                                    type=cli.positive_int, default_text=FAMILY)
    tasks: list[int] | None = arg(None, "indices of the source tasks to train",
                                  type=cli.non_negative_int, nargs="+", default_text="all")
    seed: int = arg(0, "base seed (source i trains from seed + 1000 i)",
                    type=cli.non_negative_int)
    threads: int | None = arg(None, "torch.set_num_threads (of each training unit, too)",
                              type=cli.threads,
                              default_text="torch's default; 1 per unit with --workers or --ray")
    device: str = cli.device_flag("the source policies' training and the observation models' "
                                  "fits")
    workers: int = cli.workers_flag("source policies trained")
    ray: str | None = cli.ray_flag()
    no_progress: bool = arg(False, "no progress bars")
    logger: str = cli.logger_flag("each source policy's training (under --work)")

    #: The flags that override the family's SourceTraining.
    TRAINING: ClassVar[tuple[str, ...]] = ("frames", "max_frames", "samples", "model_samples",
                                           "num_cells", "eval_episodes", "lr", "eval_every")

    def validate(self, parser) -> "Args":
        cli.check_executor(parser, self.workers, self.ray)
        cli.check_device(parser, self.device, self.ray)
        cli.check_logger(parser, self.logger)
        cli.check_indices(parser, "--tasks", self.tasks,
                          len(envs.get_domain(self.domain).sources),
                          f"{self.domain} source tasks")
        manifest = cli.check_new_library_dir(parser, self.domain, self.out)
        training = training_settings(self.domain, **{k: getattr(self, k) for k in Args.TRAINING})
        if manifest is not None:
            self.check_resumed_training(parser, manifest, training)
        if self.observation_model == "selected":
            if training.samples <= training.model_samples:
                parser.error(
                    f"--observation-model selected scores the candidate models on stored "
                    f"transitions they were not fitted on, but --samples {training.samples} "
                    f"leaves none after --model-samples {training.model_samples}: store more "
                    "--samples, fit on fewer --model-samples, or pass --observation-model "
                    "family (or paper)")
        return self


    def check_resumed_training(self, parser, manifest: dict, training) -> None:
        """New tasks of the library in ``--out`` train with the settings of those it holds."""
        family = envs.get_domain(self.domain)
        tasks = [t for t in manifest["tasks"] if isinstance(t, dict)]
        held = {t.get("name") for t in tasks}
        indices = range(len(family.sources)) if self.tasks is None else self.tasks
        new = [n for n in (sources.source_name(family, i) for i in indices) if n not in held]
        if not new:  # nothing to train: the run refits and completes what is recorded
            return
        config = (manifest.get("metadata") or {}).get("config")
        try:
            recorded = {t.get("name"): sources.recorded_training(
                t.get("info") if isinstance(t.get("info"), dict) else {}, config) for t in tasks}
        except ValueError as err:
            parser.error(f"--out {self.out}: {err}")
        differences = sources.training_differences(recorded, training, domain=self.domain)
        if not differences:
            return
        parts = []
        for key, (old, value) in differences.items():
            flag = "--" + key.replace("_", "-") if key in Args.TRAINING else None
            by_value: dict[str, list[str]] = {}
            for name, v in old.items():
                by_value.setdefault(_shown(v, flag), []).append(name)
            was = "; ".join(f"{v} ({', '.join(names)})" for v, names in by_value.items())
            parts.append(f"{flag or key} {_shown(value, flag)} (recorded: {was})"
                         + ("" if flag else " [no flag: the family's SourceTraining]"))
        parser.error(f"--out {self.out}: this run would train {', '.join(new)} with other "
                     f"settings than the library's tasks were trained with: {', '.join(parts)}. "
                     "A library's sources are trained alike: give the recorded values again "
                     "(the command that made the library), or train into another --out")


def _shown(value, flag: str | None) -> str:
    """A setting's value as the message shows it: a flag's as typed, ``unset`` for ``None``."""
    if value is None:
        return "unset (leave the flag out)" if flag else "unset"
    if flag and isinstance(value, (list, tuple)):
        return " ".join(map(str, value))
    return repr(value) if isinstance(value, str) else str(value)


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def lock_file(out: Path) -> Path:
    """The lock a run holds on ``out`` (a hidden sibling: a library save replaces ``out``)."""
    return out.parent / f".{out.name}.lock"


def main(argv=None) -> dict:
    args = parse_args(argv)
    # Two runs into one --out would each save the library it read, losing the other's sources.
    try:
        with exclusive_lock(lock_file(args.out), f"--out {args.out}"):
            return run(args, argv)
    except InUseError as err:
        raise SystemExit(f"train_sources.py: error: {err}") from None


def run(args: Args, argv=None) -> dict:
    if args.threads is not None:  # the model fits and the selection too, not only the trainers
        torch.set_num_threads(args.threads)
    family = envs.get_domain(args.domain)
    work = args.work or args.out.parent / f".work-{family.name}"
    command = "python recipes/train_sources.py " + " ".join(sys.argv[1:] if argv is None else argv)

    # 1. the family's training settings, with the flags' overrides
    training = sources.training_settings(
        args.domain, **{k: getattr(args, k) for k in Args.TRAINING})

    # 2. the library in OUT (a run resumes it) and the results it recorded so far
    library = sources.open_library(args.domain, args.out, training,
                                   likelihood=args.likelihood, command=command)
    results = sources.read_source_results(args.out, library)
    todo = sources.pending_sources(args.domain, library, args.tasks)
    if todo:
        cli.warn_frame_extension(training.frames, training.max_frames,
                                 training.extend_frames or training.frames // 2,
                                 "each source policy")

    # 3. a policy per new source task (trainer checkpoints make an interrupted run resume),
    # each a unit of its own (--workers, --ray: several at once)
    executor = cli.make_executor(args.workers, args.threads, args.ray)
    trained = sources.train_sources(args.domain, training, todo, seed=args.seed, work=work,
                                    threads=args.threads, progress=not args.no_progress,
                                    executor=executor, logger=cli.logger_type(args.logger),
                                    device=args.device)

    # 4. each new task's samples under every policy of the library, its model, its held-out
    # evaluation; the library and results.json are saved after every task (the device, like
    # the executor, is where the run happened: not a training setting of the tasks)
    run_config = {"executor": describe(executor), "device": args.device}
    sources.add_sources(args.domain, library, trained, training, results, seed=args.seed,
                        out=args.out, command=command, run_config=run_config,
                        device=args.device)
    # a library saved without its transitions (small enough to commit): sample them again,
    # under every policy the library now holds, as the run that made it in one go sampled
    # them (the models are refitted in step 5)
    sources.complete_transitions(args.domain, library, training, seed=args.seed)

    # 5. the observation model, chosen on the sources' stored transitions (or fixed), and
    # every task's model refitted with it
    record = sources.fit_observation_model(args.domain, library, training,
                                           args.observation_model, device=args.device)
    if record is not None:
        library.save(args.out)
        results.update(observation_model=record,
                       config={**library.metadata["config"], **run_config})
        sources.write_source_results(args.out, results)

    # 6. the held-out evaluation of tasks recorded before it existed
    sources.complete_heldout(args.domain, library, training, results, args.out)

    # 7. the cross-task return matrix: every source policy in every source task
    sources.complete_cross_task_returns(args.domain, library, training, results, args.out,
                                        remeasure=bool(todo))
    return results


if __name__ == "__main__":
    main()
