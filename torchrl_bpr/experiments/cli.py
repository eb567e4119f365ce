"""Flag checks the recipes share: a bad value is a usage error naming the flag (argparse's exit
code 2, no traceback), raised while the arguments are parsed, before any training or
evaluation. A recipe that found ``--trials 0`` only after its oracle evaluation, or an ``--out``
that is a file only when it writes its results, would have spent that work for nothing.

The ``type=`` converters check one value; the ``check_*`` functions check a value against the
domain, the library or the other flags, through ``parser.error``.

Each recipe declares its flags once, as a frozen dataclass whose fields are :func:`arg` (the
default, the help text, the converter); :func:`parse` builds the ``argparse`` parser from it
(:func:`build_parser`: a ``--flag-name`` per field, the defaults shown in ``--help``), parses
the command line into an instance and runs the dataclass's ``validate(parser)`` hook, which
checks the flags against the domain and the library and fills the defaults that depend on
other flags.

Examples:
    >>> import argparse
    >>> from torchrl_bpr.experiments.cli import discount, positive_int
    >>> p = argparse.ArgumentParser(prog="recipe", exit_on_error=False)
    >>> _ = p.add_argument("--trials", type=positive_int)
    >>> _ = p.add_argument("--gamma", type=discount)
    >>> p.parse_args(["--trials", "3", "--gamma", "1"])
    Namespace(trials=3, gamma=1.0)
    >>> p.parse_args(["--trials", "0"])
    Traceback (most recent call last):
        ...
    argparse.ArgumentError: argument --trials: must be an integer >= 1, got '0'

    >>> import dataclasses
    >>> from torchrl_bpr.experiments.cli import arg, parse
    >>> @dataclasses.dataclass(frozen=True)
    ... class Args:
    ...     out: str = arg(help="output directory")
    ...     trials: int = arg(10, "T, independent trials", type=positive_int)
    ...     quiet: bool = arg(False, "print nothing")
    >>> parse(Args, ["--out", "runs", "--trials", "3"])
    Args(out='runs', trials=3, quiet=False)
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

from .. import envs
from ..executor import _check_reachable
from ..executor import make_executor as _make_executor
from ..presets import domain_help, get_family, recorded_family
from ..trainers.devices import check_device as _torch_device
from .results import load_targets, read_manifest

__all__ = [
    "HelpFormatter",
    "LOGGERS",
    "MAX_INT",
    "MAX_SAMPLES",
    "MAX_THREADS",
    "MAX_TRIALS",
    "REQUIRED",
    "arg",
    "build_parser",
    "check_device",
    "check_executor",
    "check_indices",
    "check_library",
    "check_library_domain",
    "check_logger",
    "check_new_library_dir",
    "check_stored_transitions",
    "check_targets",
    "command_line",
    "device",
    "device_flag",
    "discount",
    "domain",
    "domain_help",
    "finite_float",
    "fraction",
    "logger_flag",
    "logger_type",
    "make_executor",
    "non_negative_int",
    "output_dir",
    "output_file",
    "positive_float",
    "positive_float_or_auto",
    "positive_float_or_none",
    "positive_int",
    "parse",
    "results_dir",
    "samples",
    "threads",
    "trials",
    "ray_flag",
    "warn_frame_extension",
    "workers_flag",
]

T = TypeVar("T")

#: The default of a flag that must be given.
REQUIRED = dataclasses.MISSING


def arg(default: Any = REQUIRED, help: str = "", *, type: Callable[[str], Any] | None = None,
        choices: Sequence[Any] | None = None, nargs: str | int | None = None,
        const: Any = None, metavar: str | None = None,
        default_text: str | None = None) -> Any:
    """A recipe flag, as a dataclass field: its ``default`` (:data:`REQUIRED`: the flag must be
    given; a ``bool`` default ``False``: an on/off switch), its ``help`` text and the
    ``argparse`` settings (``const``: the value of a ``nargs="?"`` flag given without one;
    ``metavar``: the value's name in ``--help``).
    ``default_text`` says in words what a ``None`` default stands for (``"the family's
    frames"``): ``--help`` shows it instead of ``None``."""
    if not help:
        raise ValueError("every recipe flag needs a help text")
    metadata = {"help": help, "type": type, "choices": choices, "nargs": nargs, "const": const,
                "metavar": metavar, "default_text": default_text}
    if default is REQUIRED:
        return dataclasses.field(metadata=metadata)
    if isinstance(default, (list, tuple)):
        # argparse hands back lists; a list default keeps the parsed and default values alike.
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every optional flag's default in its help text; a ``None`` default as the words its
    :func:`arg` gave (``default_text``), required flags without one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.required or action.default is argparse.SUPPRESS or "%(default)" in text:
            return text
        shown = getattr(action, "default_text", None)
        if shown is not None:
            return f"{text} (default: {shown.replace('%', '%%')})"
        if isinstance(action.default, list):
            return f"{text} (default: {' '.join(map(str, action.default)).replace('%', '%%')})"
        return f"{text} (default: %(default)s)"


def build_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    """The ``argparse`` parser of the flags dataclass ``cls``: ``--name-with-dashes`` per field,
    in field order; ``description``: the first paragraph is shown (the recipe's docstring)."""
    parser = argparse.ArgumentParser(
        description=None if description is None else description.split("\n\n")[0],
        formatter_class=HelpFormatter)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        flag = "--" + f.name.replace("_", "-")
        if f.default is False:
            action = parser.add_argument(flag, action="store_true", help=meta["help"])
        else:
            kwargs = {k: meta[k] for k in ("type", "choices", "nargs", "const", "metavar")
                      if meta.get(k) is not None}
            if f.default is REQUIRED and f.default_factory is REQUIRED:
                kwargs["required"] = True
            else:
                kwargs["default"] = (f.default_factory() if f.default is REQUIRED
                                     else f.default)
            action = parser.add_argument(flag, help=meta["help"], **kwargs)
        action.default_text = meta.get("default_text")
    return parser


def parse(cls: type[T], argv: Sequence[str] | None = None,
          description: str | None = None) -> T:
    """The flags of ``argv`` (default ``sys.argv[1:]``) as an instance of the dataclass ``cls``,
    after its ``validate(parser)`` hook (when it has one: it checks the flags through
    ``parser.error`` and returns the instance, its derived defaults filled in)."""
    parser = build_parser(cls, description)
    args = cls(**vars(parser.parse_args(argv)))
    validate = getattr(args, "validate", None)
    return args if validate is None else validate(parser)


def ray_flag() -> Any:
    """The ``--ray [ADDRESS]`` flag of a recipe whose units can run as Ray tasks (a field of its
    flags dataclass, ``ray: str | None = cli.ray_flag()``): absent, ``None`` (this machine's
    processes); alone, ``"local"`` (start a local Ray); with a value, the address of the cluster
    to join (``HOST:6379``; ``auto``: the one ``RAY_ADDRESS`` names, else the one ``ray start``
    runs on this machine)."""
    return arg(None, "run the units as Ray tasks: --ray alone starts a new local Ray, --ray "
               "ADDRESS joins that cluster (HOST:6379; auto: RAY_ADDRESS's, else the one ray "
               "start runs here); each task "
               "asks for --threads CPUs; the results do not depend on it (needs the ray extra; "
               "docs/scale_out.md)", nargs="?", const="local", metavar="ADDRESS",
               default_text="no Ray: this machine's processes")


def workers_flag(units: str = "units") -> Any:
    """The ``--workers N`` flag: how many ``units`` run at once in worker processes of this
    machine (with ``--ray`` alone: the local Ray's size)."""
    return arg(1, f"{units} run at once, each in its own process with --threads torch threads "
               "(the results do not depend on it); with --ray alone, the local Ray's size",
               type=positive_int)


def device_flag(what: str) -> Any:
    """The ``--device`` flag: the torch device ``what`` runs on (the environments stay on the
    CPU)."""
    return arg("cpu", f"the torch device of {what}: cpu, cuda or cuda:<index> (the "
               "environments stay on the CPU, and what is saved is moved there; a GPU's "
               "numbers differ from the CPU's in their last bits)", type=device)


def check_device(parser: argparse.ArgumentParser, device: str, ray: str | None) -> None:
    """``--device`` other than the CPU runs in this machine's processes only: the recipes' Ray
    tasks ask for no GPU, so Ray would hide the GPUs from them."""
    if ray is not None and device != "cpu":
        parser.error(f"--device {device} with --ray: the Ray tasks ask for CPUs only, and Ray "
                     "hides the GPUs from tasks that ask for none; train on a GPU in this "
                     "machine's processes (leave out --ray; --workers N shares the GPU)")


def check_executor(parser: argparse.ArgumentParser, workers: int, ray: str | None) -> None:
    """``--workers`` and ``--ray`` agree (a cluster's size is its own), and a ``--ray
    HOST:PORT`` accepts connections (within ``CONNECT_TIMEOUT_S``)."""
    if ray is not None and ray != "local" and workers > 1:
        parser.error(f"--workers {workers} with --ray {ray}: --workers sizes this machine's "
                     "processes or a local Ray; a cluster runs as many units at once as its "
                     "nodes' CPUs allow (ray start --num-cpus)")
    if ray not in (None, "local", "auto"):
        try:
            _check_reachable(ray)
        except ConnectionError as err:
            parser.error(f"--ray {ray}: {err}")


#: The recipes' ``--logger`` choices, torchrl's loggers, each with the package it needs beyond
#: torchrl (``None`` where it needs none).
LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb"}


def logger_flag(what: str) -> Any:
    """The ``--logger {csv,tensorboard,wandb}`` flag: the torchrl logger of ``what``."""
    return arg("csv", f"the torchrl logger of {what}: csv (a CSVLogger beside the checkpoints), "
               "tensorboard or wandb (TensorboardLogger, WandbLogger: need their package); the "
               "results do not depend on it", choices=list(LOGGERS))


def check_logger(parser: argparse.ArgumentParser, kind: str) -> None:
    """The package ``--logger kind`` needs is installed (else the run would fail at its first
    training, minutes in)."""
    package = LOGGERS[kind]
    if package is not None and importlib.util.find_spec(package) is None:
        parser.error(f"--logger {kind} needs the {package} package, which is not installed "
                     f"(pip install {package})")


def logger_type(kind: str) -> str | None:
    """The trainers' ``logger`` argument of ``--logger kind``: ``None`` for csv (their own
    CSVLogger, where they always wrote), else the torchrl ``get_logger`` type.

    Examples:
        >>> logger_type("csv") is None, logger_type("tensorboard")
        (True, 'tensorboard')
    """
    return None if kind == "csv" else kind


def make_executor(workers: int, threads: int | None, ray: str | None):
    """The executor of a recipe's ``--workers``, ``--threads`` (``None``: 1 per unit) and
    ``--ray`` (:func:`torchrl_bpr.executor.make_executor`; Ray is not imported here)."""
    return _make_executor(workers, threads or 1, ray)


def command_line(recipe: str, argv: Sequence[str] | None = None) -> str:
    """The command a recipe's ``results.json`` records: ``python RECIPE ARGS``, the arguments
    being ``argv`` or, when it is empty or ``None``, the process's own."""
    return " ".join(["python", recipe, *(argv or sys.argv[1:])])


def warn_frame_extension(frames: int, max_frames: int, extend_frames: int,
                         what: str = "a policy") -> bool:
    """Print once, on stderr, that ``what`` trains past ``--frames`` (in steps of
    ``extend_frames``, while it does not solve its task) up to ``--max-frames``; returns
    whether it did. A budget read as ``--frames`` alone can otherwise be four times longer."""
    if max_frames <= frames:
        return False
    print(f"warning: {what} trains --frames {frames}, then on in steps of {extend_frames} "
          f"frames while it does not solve its task, up to --max-frames {max_frames} (pass "
          f"--max-frames {frames} to stop at {frames})", file=sys.stderr, flush=True)
    return True


def domain(text: str) -> str:
    """A task family spec (a registered name or ``module:ATTR``, see
    :func:`torchrl_bpr.presets.get_family`), checked to resolve; returned as given, since that
    string is what a library records and a later recipe call resolves again."""
    try:
        get_family(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


#: The largest value of any integer flag (``2**31 - 1``): seeds, counts and sizes past it are
#: typing slips, which torch, numpy or the memory would otherwise refuse minutes into a run.
MAX_INT = 2**31 - 1
#: The most torch threads a unit may ask for.
MAX_THREADS = 1024
#: The most trials per target, and transitions stored per task, a run may ask for (every
#: (target, trial) run and every stored transition is held in memory at once).
MAX_TRIALS = 10_000
MAX_SAMPLES = 10_000_000


def _int(text: str, low: int, high: int = MAX_INT) -> int:
    try:
        # int() of a 5000-digit string is slow and refused past sys's digit limit.
        value = int(text) if len(text.strip()) <= 30 else None
    except ValueError:
        value = None
    if value is None or value < low:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r:.60}")
    if value > high:
        raise argparse.ArgumentTypeError(f"must be an integer from {low} to {high}, got "
                                         f"{text!r:.60}")
    return value


def positive_int(text: str) -> int:
    """An integer from 1 to :data:`MAX_INT` (counts of episodes, frames, ...)."""
    return _int(text, 1)


def non_negative_int(text: str) -> int:
    """An integer from 0 to :data:`MAX_INT` (seeds, indices, counts where 0 means none)."""
    return _int(text, 0)


def device(text: str) -> str:
    """A torch device this process can compute on
    (:func:`~torchrl_bpr.trainers.devices.check_device`): ``cpu``, or ``cuda`` /
    ``cuda:<index>`` where ``torch.cuda.is_available()``.

    Examples:
        >>> device("cpu")
        'cpu'
    """
    try:
        return str(_torch_device(text.strip()))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def threads(text: str) -> int:
    """A torch thread count: an integer from 1 to :data:`MAX_THREADS`."""
    return _int(text, 1, MAX_THREADS)


def trials(text: str) -> int:
    """A number of trials per target: an integer from 1 to :data:`MAX_TRIALS`."""
    return _int(text, 1, MAX_TRIALS)


def samples(text: str) -> int:
    """A number of transitions per task: an integer from 1 to :data:`MAX_SAMPLES`."""
    return _int(text, 1, MAX_SAMPLES)


def _float(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def finite_float(text: str) -> float:
    """A finite number (not ``nan`` or ``inf``)."""
    value = _float(text)
    if value is None:
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number ``> 0`` (learning rates, noise scales)."""
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def positive_float_or_auto(text: str) -> float | str:
    """``"auto"`` or a finite number ``> 0`` (BPR's eps_U, a standard deviation)."""
    if text == "auto":
        return text
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a finite number > 0, got {text!r}")
    return value


def positive_float_or_none(text: str) -> float | None:
    """A finite number ``> 0``, or ``"none"`` (no bound)."""
    if text.lower() == "none":
        return None
    value = _float(text)
    if value is None or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0 or 'none', got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number in ``[0, 1)``."""
    value = _float(text)
    if value is None or not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1), got {text!r}")
    return value


def discount(text: str) -> float:
    """A discount factor in ``(0, 1]``: 0 would make every return its first reward alone."""
    value = _float(text)
    if value is None or not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1], got {text!r}")
    return value


def _blocking_file(path: Path) -> Path | None:
    """The existing non-directory that ``path`` would have to be inside, if any."""
    for parent in path.absolute().parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def output_dir(text: str) -> Path:
    """A directory to write into: it may not exist yet, but it is not a file or inside one."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is an existing file, not a directory")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} is inside {str(blocking)!r}, which is a file")
    return path


def results_dir(text: str) -> Path:
    """An experiment's output directory (:func:`output_dir`) that is not a policy library:
    the experiment's ``results.json`` would replace the library's own."""
    path = output_dir(text)
    if (path / "manifest.json").is_file():
        raise argparse.ArgumentTypeError(
            f"{text!r} holds a policy library (manifest.json): an experiment writes its "
            "results.json there, replacing the library's; pass another directory")
    return path


def output_file(text: str) -> Path:
    """A file to write: not an existing directory, and not inside a file."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is an existing directory, not a file")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} is inside {str(blocking)!r}, which is a file")
    return path


def check_indices(parser: argparse.ArgumentParser, flag: str, values: int | Sequence[int] | None,
                  count: int, what: str) -> None:
    """Every index in ``values`` is below ``count`` (``what``: what they index, in words)."""
    if values is None:
        return
    for value in [values] if isinstance(values, int) else values:
        if not 0 <= value < count:
            parser.error(f"{flag} {value}: there are {count} {what} (indices 0 to {count - 1})")


def check_library(parser: argparse.ArgumentParser, domain: str | None,
                  path: str | os.PathLike | None, flag: str = "--library") -> dict:
    """The manifest of the library at ``path`` (default ``zoo/<domain>``) of ``domain``."""
    try:
        return read_manifest(domain, path)
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"{flag}: {err}")


def check_library_domain(parser: argparse.ArgumentParser, domain: str | None,
                         path: str | os.PathLike | None,
                         flag: str = "--library") -> tuple[str, dict]:
    """The task family and the manifest of a recipe's ``--domain`` and ``--library``.

    Without ``domain`` (``--domain`` left out), the family is the one the manifest of the
    library at ``path`` records, when that is a registered family name
    (:func:`~torchrl_bpr.presets.recorded_family`): a domain read from a file is never imported,
    so a library of a ``MODULE:ATTR`` family needs its ``--domain``, and so does a recipe given
    neither flag (the library's default, ``zoo/DOMAIN``, needs the domain).
    """
    if domain is not None:
        return domain, check_library(parser, domain, path, flag)
    if path is None:
        parser.error(f"--domain is required without {flag} (a library whose manifest records a "
                     "registered family name gives its domain)")
    manifest = check_library(parser, None, path, flag)
    recorded = manifest.get("domain")
    if recorded_family(recorded) is None:
        what = ("records no domain" if recorded is None
                else f"records the domain {recorded!r}, which is not a registered family name")
        parser.error(f"{flag} {path} {what}: pass --domain (a domain read from a file is never "
                     "imported)")
    return recorded, manifest


def check_new_library_dir(parser: argparse.ArgumentParser, domain: str, path: Path,
                          flag: str = "--out") -> dict | None:
    """``path`` can receive a library of ``domain``: new, empty, or a library of ``domain`` to
    resume (``PolicyLibrary.save`` would refuse anything else, but only after the training).
    Returns the manifest of the library to resume, ``None`` for a new one."""
    if not path.is_dir():
        return None
    if (path / "manifest.json").exists():
        return check_library(parser, domain, path, flag)
    if any(path.iterdir()):
        parser.error(f"{flag} {path}: the directory exists, is not empty and holds no policy "
                     "library; not overwriting it")


def check_stored_transitions(parser: argparse.ArgumentParser, manifest: dict, flag: str,
                             needed: int, what: str, hint: str = "") -> None:
    """Every task of the library stores at least ``needed`` transitions (``what``: why;
    ``hint``: what to do instead)."""
    stored = {t.get("name"): t.get("num_transitions") or 0 for t in manifest["tasks"]}
    short = {name: n for name, n in stored.items() if n < needed}
    if short:
        parser.error(f"{flag}: {what} needs {needed} stored transitions per task, but the library "
                     f"stores {short}" + (f"; {hint}" if hint else ""))


def check_targets(parser: argparse.ArgumentParser, domain: str,
                  path: str | os.PathLike | None, flag: str = "--targets",
                  default: Sequence[dict[str, Any]] | None = None) -> list[dict]:
    """The target tasks of ``path`` (``default``, or the paper's near targets, without it), each
    built once, so that a value its env refuses (a gear of 0) fails here."""
    if path is None:
        return load_targets(domain, None, default)
    try:
        targets = load_targets(domain, path)
        for task in targets:
            envs.make_gym(domain, **task).close()
    except ValueError as err:
        parser.error(f"{flag}: {err}")
    return targets
