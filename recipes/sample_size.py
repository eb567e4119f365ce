"""How many transition samples the observation model needs (the paper's Table 2 and Fig. 2 for
the GP, Table 4 for the NN).

    python recipes/sample_size.py --domain nav2d --sizes 100 200 500 1000 2000 --out runs/size-nav2d

For each sample size N, the library's observation model is refitted on the first N stored
transitions of every source task (same likelihood kind and settings as the library's) and the
method runs the reuse protocol of ``recipes/reuse.py`` on the target tasks: ``--episodes``
episodes per target, ``--trials`` trials. The oracle runs once, as the reference and to define
each target's correct source.

Writes ``OUT/results.json`` (``docs/results_format.md``; methods ``ours_n<N>`` and
``oracle``, plus ``sample_sizes``), ``OUT/returns.png`` (mean return per episode per N, 95%
bootstrap band over the runs; ``python recipes/replot.py OUT`` redraws it) and prints a table like Table 2. The library (default ``zoo/<domain>``) must store at
least max(N) transitions per task (``recipes/train_sources.py --samples``).

The oracle (its evaluation and runs) and each N (the fit and the method's runs) are independent
units, each seeded on its own: ``--workers N`` runs N at once in processes of this machine,
``--ray`` as tasks of a local Ray and ``--ray HOST:6379`` on a Ray cluster
(``docs/scale_out.md``); ``results.json`` is the same but for the timings.
"""

import dataclasses
import time
from pathlib import Path

import torch

from torchrl_bpr.executor import describe
from torchrl_bpr.experiments import (
    RUN_MODELS,
    ReuseProtocol,
    cli,
    run_observation_model,
    sample_size_experiment,
)
from torchrl_bpr.experiments.cli import arg
from torchrl_bpr.experiments.plots import sample_size_figures, wrote_line
from torchrl_bpr.experiments.results import (
    format_sample_size_tables,
    load_library,
    load_targets,
    sample_size_results,
    write_results,
)
from torchrl_bpr.presets import domain_help


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags, with the paper's protocol as defaults."""

    domain: str = arg(help=domain_help(), type=cli.domain)
    out: Path = arg(help="output directory", type=cli.results_dir)
    sizes: list[int] = arg([100, 200, 500, 1000, 2000], "sample sizes N (Table 2's GP sizes; "
                           "the NN's, Table 4: 1k to 100k)", type=cli.samples, nargs="+")
    library: Path | None = arg(None, "library directory", type=Path, default_text="zoo/DOMAIN")
    targets: str | None = arg(None, "target tasks: a JSON file or inline JSON, a list of task "
                              "dicts or flat vectors", default_text="the family's near targets")
    episodes: int = arg(10, "K, episodes per target task", type=cli.positive_int)
    trials: int = arg(10, "trials per target task", type=cli.trials)
    seed: int = arg(0, "seed of the envs and the method's draws", type=cli.non_negative_int)
    gamma: float = arg(0.99, "discount of the returns", type=cli.discount)
    oracle_episodes: int = arg(5, "episodes per (target, source policy) for the oracle's choice",
                               type=cli.positive_int)
    correct_source: str = arg("oracle", "the correct source of a target: the oracle's choice or "
                              "the nearest source task", choices=["oracle", "nearest"])
    observation_model: str = arg("library", "the library's observation model kind and "
                                 "settings (as train_sources chose them), or the paper's",
                                 choices=list(RUN_MODELS))
    threads: int = arg(1, "torch threads (of each unit with --workers or --ray)",
                       type=cli.threads)
    workers: int = cli.workers_flag("units (the oracle, each N)")
    ray: str | None = cli.ray_flag()
    no_plots: bool = arg(False, "write no figures")
    quiet: bool = arg(False, "print nothing")

    def validate(self, parser) -> "Args":
        cli.check_executor(parser, self.workers, self.ray)
        manifest = cli.check_library(parser, self.domain, self.library)
        # Fail now, not after the smaller sizes have run.
        cli.check_stored_transitions(
            parser, manifest, "--sizes", max(self.sizes), f"N = {max(self.sizes)}",
            "retrain the library with more --samples or pass smaller --sizes")
        cli.check_targets(parser, self.domain, self.targets)
        return dataclasses.replace(self, library=self.library or Path("zoo") / self.domain,
                                   sizes=sorted(set(self.sizes)))


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    say = (lambda *_: None) if args.quiet else print

    # 1. the library (with its stored transitions) and the target tasks
    library = load_library(args.domain, args.library)
    targets = load_targets(args.domain, args.targets)
    say(f"library {args.library}: {library.names}; {len(targets)} target tasks; "
        f"sizes {args.sizes}")

    # 2. per sample size: refit the observation model (the library's settings, or the
    # paper's), run the method (the oracle once)
    _, model_record = run_observation_model(args.domain, library, args.observation_model)
    model_record["samples"] = list(args.sizes)
    say(f"observation model: {model_record['setting']} ({model_record['likelihood']}, "
        f"{model_record['config']})")
    executor = cli.make_executor(args.workers, args.threads, args.ray)
    protocol = ReuseProtocol(episodes=args.episodes, trials=args.trials, seed=args.seed,
                             gamma=args.gamma, oracle_episodes=args.oracle_episodes,
                             correct_source=args.correct_source)
    methods, info, run_config = sample_size_experiment(
        args.domain, library, targets, args.sizes, protocol=protocol,
        likelihood=model_record["likelihood"], likelihood_config=model_record["config"],
        progress=say, executor=executor, library_dir=args.library)

    # 3. results.json and the plot
    results = sample_size_results(
        run_config, methods, info, library, domain=args.domain, targets=targets,
        sizes=args.sizes, library_path=args.library, threads=args.threads,
        command=cli.command_line("recipes/sample_size.py", argv),
        observation_model=model_record)
    results["config"]["executor"] = describe(executor)
    figures = {} if args.no_plots else sample_size_figures(results, args.out)
    results["figures"] = {k: v.name for k, v in figures.items() if v is not None}
    results["wall_seconds"] = time.perf_counter() - start
    path = write_results(results, args.out,
                         required_methods=[f"ours_n{n}" for n in args.sizes])

    # 4. the paper's table
    say(format_sample_size_tables(args.domain, methods, args.sizes))
    say(wrote_line(path, results["wall_seconds"], plots=not args.no_plots))
    return results


if __name__ == "__main__":
    main()
