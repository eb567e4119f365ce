"""A task family as one frozen object: everything a recipe needs to know about a domain.

A :class:`TaskFamily` names a gymnasium env and the constructor keywords that make its tasks,
lists the source, near-target and far-target tasks, says what the observation model predicts,
and carries the settings the recipes use on it (how its source policies train, which
likelihood models its tasks, BPR's eps_U, the novelty margin). The five built-in families are
the modules of :mod:`torchrl_bpr.presets`; a user's own family is a module of the same shape
(``docs/task_families.md``).

Examples:
    >>> from torchrl_bpr.presets import SourceTraining, TaskFamily
    >>> family = TaskFamily(
    ...     name="pendulum-gravity", env_id="Pendulum-v1", param_names=("g",),
    ...     sources=[{"g": 2.0}, {"g": 20.0}], near_targets=[{"g": 2.5}, {"g": 18.0}],
    ...     signal=("next_observation",), training=SourceTraining(frames=2_000))
    >>> family.observation_dim, family.action_dim, family.discrete_actions, family.max_steps
    (3, 1, False, 200)
    >>> family.as_vector(family.near_targets[1]), family.display_name
    ((18.0,), 'pendulum-gravity')
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SIGNAL_TARGETS", "ModelSetting", "SourceTraining", "TaskFamily"]

#: The parts of a transition an observation model can predict (``TransitionSignal.targets``).
SIGNAL_TARGETS = ("reward", "next_observation")
#: The TD3 update steps a source may train with (:attr:`torchrl_bpr.trainers.TD3Config.update`):
#: torchrl's ``TD3Loss`` and the plain step that computes the same update in fewer calls.
TD3_UPDATES = ("torchrl", "plain")


@dataclass(frozen=True)
class SourceTraining:
    """How a family's source policies (and the continual agent's new ones) are trained and sampled.

    A policy trains for ``frames``; while it does not solve its task (``TaskFamily.solved``)
    training goes on in steps of ``extend_frames`` up to ``max_frames``. Then ``samples``
    transitions of its task are collected under every library policy with ``exploration``
    noise, and the task's model is fitted on the first ``model_samples``.

    Attributes:
        algo: ``"td3"`` (continuous actions) or ``"dqn"`` (discrete actions).
        frames: training frames of a first run.
        max_frames: the most frames of a policy that does not solve its task (``None``:
            ``frames``; never below ``frames``).
        extend_frames: frames added per extension (``None``: ``frames // 2``).
        lr, gamma, init_random_frames, batch_size: the trainer's settings (``None``: the
            defaults of :class:`~torchrl_bpr.trainers.TD3Config` / ``DQNConfig``).
        num_cells: hidden layers of the policy (and critic) networks.
        eval_max_steps: step limit of the trainer's evaluation episodes (``None``: the family's
            ``max_steps``).
        eval_every: frames between the trainer's logged evaluations (``None``: ``frames // 4``).
        trainer_eval_episodes: episodes of those logged evaluations (``None``: the trainer's).
        eval_episodes: deterministic episodes of the evaluation that decides "solved".
        samples: transitions stored per task (the data its model is fitted on).
        model_samples: how many of them (the first) the model is fitted on (at most
            ``samples``).
        exploration: noise while collecting them (Gaussian std in action units, or epsilon for
            discrete actions).
        keep_best: an unsolved policy is its best-evaluated checkpoint, not its last.
        confirm_heldout: training stops only when the policy also solves its task on the
            held-out episode seeds (``train_until_solved``'s ``confirm_seed``), so that every
            source passes the ``solved`` rule on seeds its stopping did not select.
        seed_offsets: ``{source index: offset}`` added to that source's training seed (a
            reseeded source trains in its own checkpoint folder).
        td3_update: the TD3 gradient step, :attr:`~torchrl_bpr.trainers.TD3Config.update`
            (``None``: the trainer's default, ``"plain"``); a family whose committed library
            was trained with ``"torchrl"`` keeps it, so its command rebuilds it bit for bit.

    Examples:
        >>> t = SourceTraining(frames=8_000, max_frames=4_000, samples=100)
        >>> t.max_frames, t.model_samples
        (8000, 100)
    """

    algo: str = "td3"
    frames: int = 100_000
    max_frames: int | None = None
    extend_frames: int | None = None
    lr: float | None = None
    gamma: float | None = None
    init_random_frames: int | None = None
    batch_size: int | None = None
    num_cells: tuple[int, ...] = (256, 256)
    eval_max_steps: int | None = None
    eval_every: int | None = None
    trainer_eval_episodes: int | None = None
    eval_episodes: int = 10
    samples: int = 2000
    model_samples: int = 200
    exploration: float = 0.1
    keep_best: bool = False
    confirm_heldout: bool = False
    seed_offsets: Mapping[int, int] = field(default_factory=dict)
    td3_update: str | None = None

    def __post_init__(self):
        if self.algo not in ("td3", "dqn"):
            raise ValueError(f"SourceTraining.algo must be 'td3' or 'dqn', got {self.algo!r}")
        if self.td3_update is not None:
            if self.algo != "td3":
                raise ValueError(f"SourceTraining.td3_update is for algo='td3', not "
                                 f"{self.algo!r}")
            if self.td3_update not in TD3_UPDATES:
                raise ValueError(f"SourceTraining.td3_update is one of {TD3_UPDATES} or None, "
                                 f"got {self.td3_update!r}")
        for name in ("frames", "eval_episodes", "samples", "model_samples"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"SourceTraining.{name} must be an integer >= 1, got {value!r}")
        max_frames = self.frames if self.max_frames is None else max(self.max_frames, self.frames)
        object.__setattr__(self, "max_frames", max_frames)
        object.__setattr__(self, "model_samples", min(self.model_samples, self.samples))
        object.__setattr__(self, "num_cells", tuple(int(c) for c in self.num_cells))
        object.__setattr__(self, "seed_offsets",
                           {int(k): int(v) for k, v in dict(self.seed_offsets).items()})

    def to_dict(self) -> dict:
        """The settings as JSON-friendly values (the ``config`` that results files record);
        unset trainer settings (``None``) are left out."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


@dataclass(frozen=True)
class ModelSetting:
    """An observation model fixed in advance: its kind, settings and samples per task.

    A family's ``paper_model`` is the paper's setting for it (the GP's delta = 1, l = 2,
    eps_GP^2 = 0.1 on N = 2000 samples; the NN's xi^2 with an MSE fit), run beside the model
    chosen on source data (``recipes/reuse.py --observation-model paper``).

    Attributes:
        likelihood: ``"gp"`` or ``"mlp"``.
        config: its keyword settings (``GPConfig`` / ``MLPConfig`` fields).
        samples: transitions per source task the models are fitted on (``None``: the
            family's ``SourceTraining.model_samples``).

    Examples:
        >>> ModelSetting("gp", {}, samples=2000).to_dict()
        {'likelihood': 'gp', 'config': {}, 'samples': 2000}
    """

    likelihood: str = "gp"
    config: Mapping[str, Any] = field(default_factory=dict)
    samples: int | None = None

    def __post_init__(self):
        if self.likelihood not in ("gp", "mlp"):
            raise ValueError(f"ModelSetting.likelihood must be 'gp' or 'mlp', got "
                             f"{self.likelihood!r}")
        if self.samples is not None and (not isinstance(self.samples, int)
                                         or isinstance(self.samples, bool) or self.samples < 1):
            raise ValueError(f"ModelSetting.samples must be an integer >= 1 or None, got "
                             f"{self.samples!r}")
        object.__setattr__(self, "config", dict(self.config))

    def to_dict(self) -> dict:
        return {"likelihood": self.likelihood,
                "config": {k: list(v) if isinstance(v, tuple) else v
                           for k, v in self.config.items()},
                "samples": self.samples}


@dataclass(frozen=True)
class TaskFamily:
    """One task family (domain): its env, its tasks, and the settings the recipes use on it.

    Required: ``name``, ``env_id``, ``param_names``, ``sources``, ``signal``. Everything else
    has a default; ``observation_dim``, ``action_dim`` and ``discrete_actions`` are read from the
    gymnasium spaces of the first source task when not given (which builds that env once), and
    ``max_steps`` from the id's registered ``TimeLimit``.

    Attributes:
        name: short name, the key of the registry (``"nav2d"``) and the prefix of task names.
        env_id: the gymnasium id.
        param_names: the constructor keywords that define a task, in a fixed order.
        sources: the source tasks, each ``{param_name: value}`` (a number, or a tuple of them).
        near_targets: the policy-reuse targets (default: none; ``recipes/reuse.py --targets``).
        far_targets: the continual-learning targets (default: none).
        signal: what the observation model predicts from (s, a), as TorchRL ``"next"``
            entries: ``("reward",)``, ``("next_observation",)`` or both.
        entry_point: ``"module:Class"`` to register ``env_id`` with gymnasium (``None``: the id
            is registered already, as gymnasium's own ``Pendulum-v1``).
        max_steps: the episode limit (gymnasium ``TimeLimit``), the paper's ``M``; required
            with ``entry_point``, else ``None`` reads the registered id's.
        observation_dim: size of the flat observation.
        action_dim: size of the action (the number of actions of a discrete one).
        discrete_actions: the action space is ``Discrete`` (TorchRL makes it one-hot).
        success_key: the gymnasium ``info`` entry saying a step reached the goal, or ``None``.
        display_name: how tables name the family (default ``name``).
        likelihood: the observation model's kind, ``"gp"`` or ``"mlp"``.
        likelihood_config: its keyword settings (``GPTransitionLikelihood`` /
            ``MLPTransitionLikelihood``) when the model is not selected
            (``recipes/train_sources.py --observation-model family``), and the settings each
            task is first fitted with while the library grows; they hold for this
            ``likelihood`` kind only.
        paper_model: the paper's observation model for this family (:class:`ModelSetting`),
            or ``None`` where the paper has none (a family of your own).
        model_candidates: the models the selection on source data chooses from
            (``torchrl_bpr.likelihoods.ModelCandidate``; ``None``: the default candidates of
            ``likelihood`` over the settings of ``paper_model``, if of that kind).
        training: how the source policies train (:class:`SourceTraining`).
        solved: ``evaluation dict -> bool`` (keys of
            :func:`~torchrl_bpr.trainers.evaluate_policy`): when a policy solves its task;
            ``None``: no such rule (training runs to ``max_frames``; a continual learning
            phase trains until the novelty threshold is cleared). A module-level function or
            a rule of :mod:`torchrl_bpr.presets.rules` (not a lambda) lets the family go to
            worker processes (``--workers``).
        eps_u: BPR's eps_U in return units (``None``: 10% of the spread of its mu_U table).
        novelty_margin: the continual agent's threshold margin below ``U_min`` in return
            units (``None``: a quarter of the largest own-task return's size, at least 1).
        param_ranges: ``{param_name: (low, high)}``, the values a parameter's every component
            may take (closed; ``-math.inf`` / ``math.inf`` leave a side open). A finite value
            far outside what the env's dynamics handle (a goal at 1e308, a force of 1e30)
            builds an env that runs until a reward overflows, so every task the family lists
            and every task that reaches :meth:`check_task` or :func:`torchrl_bpr.envs.make`
            is checked against them. A parameter without a range is not checked (default:
            none); the env constructor's own checks (finite, ``> 0``) hold as well.
    """

    name: str
    env_id: str
    param_names: tuple[str, ...]
    sources: list[dict[str, Any]]
    signal: tuple[str, ...]
    near_targets: list[dict[str, Any]] = field(default_factory=list)
    far_targets: list[dict[str, Any]] = field(default_factory=list)
    entry_point: str | None = None
    max_steps: int | None = None
    observation_dim: int | None = None
    action_dim: int | None = None
    discrete_actions: bool | None = None
    success_key: str | None = None
    display_name: str | None = None
    likelihood: str = "gp"
    likelihood_config: Mapping[str, Any] = field(default_factory=dict)
    paper_model: ModelSetting | None = None
    model_candidates: tuple | None = None
    training: SourceTraining = field(default_factory=SourceTraining)
    solved: Callable[[dict], bool] | None = None
    eps_u: float | None = None
    novelty_margin: float | None = None
    param_ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or ":" in self.name:
            raise ValueError(f"a TaskFamily name is a non-empty string without ':', got "
                             f"{self.name!r}")
        set_ = _setter(self)
        set_("param_names", tuple(self.param_names))
        set_("signal", tuple(self.signal))
        if not self.param_names:
            raise ValueError(f"{self.name}: param_names is empty")
        set_("param_ranges", self._ranges(self.param_ranges))
        if not self.signal or any(t not in SIGNAL_TARGETS for t in self.signal):
            raise ValueError(f"{self.name}: signal must name some of {SIGNAL_TARGETS}, got "
                             f"{self.signal}")
        if self.likelihood not in ("gp", "mlp"):
            raise ValueError(f"{self.name}: likelihood must be 'gp' or 'mlp', got "
                             f"{self.likelihood!r}")
        if not isinstance(self.training, SourceTraining):
            raise TypeError(f"{self.name}: training must be a SourceTraining, got "
                            f"{type(self.training).__name__}")
        if not self.sources:
            raise ValueError(f"{self.name}: a family needs at least one source task")
        set_("sources", [self._task(t, "source") for t in self.sources])
        set_("near_targets", [self.check_task(t) for t in self.near_targets])
        set_("far_targets", [self.check_task(t) for t in self.far_targets])
        set_("likelihood_config", dict(self.likelihood_config))
        if self.paper_model is not None and not isinstance(self.paper_model, ModelSetting):
            raise TypeError(f"{self.name}: paper_model must be a ModelSetting, got "
                            f"{type(self.paper_model).__name__}")
        if self.model_candidates is not None:
            set_("model_candidates", tuple(self.model_candidates))
            if not self.model_candidates:
                raise ValueError(f"{self.name}: model_candidates is empty (None: the "
                                 "defaults)")
            kinds = {getattr(c, "likelihood", None) for c in self.model_candidates}
            if kinds != {self.likelihood}:
                raise ValueError(f"{self.name}: every model candidate must be a "
                                 f"ModelCandidate of the family's likelihood "
                                 f"{self.likelihood!r}, got kinds {sorted(map(str, kinds))}")
        if self.display_name is None:
            set_("display_name", self.name)
        if self.max_steps is None:
            if self.entry_point is not None:
                raise ValueError(f"{self.name}: a family with an entry_point needs max_steps "
                                 "(its TimeLimit)")
            set_("max_steps", self._registered_max_steps())
        if None in (self.observation_dim, self.action_dim, self.discrete_actions):
            obs_dim, act_dim, discrete = self._space_dims()
            for key, value in (("observation_dim", obs_dim), ("action_dim", act_dim),
                               ("discrete_actions", discrete)):
                if getattr(self, key) is None:
                    set_(key, value)

    # -- tasks ---------------------------------------------------------------------------------
    def check_task(self, task: Any) -> dict[str, Any]:
        """``task`` as a task dict of this family: exactly the keys of ``param_names``, each
        value shaped as in the first source task. Lists become tuples.

        A key the family does not have (a typo such as ``"gaol"``, or a constructor option such
        as ``"goal_tolerance"``) would reach the env constructor, or be dropped from the
        recorded target, so it is refused.

        Each value must lie in its ``param_ranges`` (:meth:`check_ranges`).

        Raises:
            ValueError: naming the missing and the unknown keys, the misshapen value, or the
                value outside its range.

        Examples:
            >>> from torchrl_bpr.presets import get_family
            >>> get_family("nav2d").check_task({"goal": [1, 2]})
            {'goal': (1, 2)}
            >>> get_family("nav2d").check_task({"goal": [1e308, 2]})
            Traceback (most recent call last):
                ...
            ValueError: nav2d task parameter 'goal' must lie in [-100, 100] (each component), got [1e+308, 2]
        """
        return self._task(task, "task", like=self.sources[0])

    def check_ranges(self, task: Mapping[str, Any]) -> None:
        """Every parameter of ``task`` that has a ``param_ranges`` entry lies in it, component
        by component. Values that are not numbers, or not finite, are left to the shape checks
        of :meth:`check_task` and the env constructor, which name them so.

        Raises:
            ValueError: naming the parameter, the value and the range.

        Examples:
            >>> from torchrl_bpr.presets import get_family
            >>> get_family("cartpole").check_ranges({"force": 1e30})
            Traceback (most recent call last):
                ...
            ValueError: cartpole task parameter 'force' must lie in [-20, 20], got 1e+30
        """
        for name, (low, high) in self.param_ranges.items():
            if name not in task:
                continue
            value = task[name]
            try:
                components = np.asarray(value, dtype=np.float64).ravel()
            except (TypeError, ValueError, OverflowError):
                continue
            if np.any((components < low) | (components > high)):  # NaN compares False
                each = " (each component)" if np.ndim(value) else ""
                shown = (f"[{', '.join(f'{v:g}' for v in components)}]" if np.ndim(value)
                         else f"{float(components[0]):g}")
                raise ValueError(f"{self.name} task parameter {name!r} must lie in "
                                 f"[{low:g}, {high:g}]{each}, got {shown}")

    def _task(self, task: Any, what: str, like: dict | None = None) -> dict[str, Any]:
        if not isinstance(task, Mapping):
            raise ValueError(f"a {self.name} {what} is a dict of {self.param_names}, got {task!r}")
        missing = [n for n in self.param_names if n not in task]
        unknown = [k for k in task if k not in self.param_names]
        if missing or unknown:
            parts = ([f"missing {missing}"] if missing else []) + (
                [f"unknown {unknown}"] if unknown else [])
            raise ValueError(f"a {self.name} {what} has the parameters {self.param_names}; "
                             f"{', '.join(parts)} in {dict(task)!r}")
        for name in self.param_names:
            value = task[name]
            ref = value if like is None else like[name]
            if isinstance(ref, (tuple, list)):
                ok = isinstance(value, (tuple, list)) and len(value) == len(ref) and all(
                    _is_finite_number(v) for v in value)
                shape = f"{len(ref)} finite numbers"
            else:
                ok, shape = _is_finite_number(value), "a finite number"
            if not ok:
                raise ValueError(f"{self.name} task parameter {name!r} must be {shape}, got "
                                 f"{value!r}")
        self.check_ranges(task)
        return {k: tuple(v) if isinstance(v, list) else v for k, v in task.items()}

    def _ranges(self, ranges: Any) -> dict[str, tuple[float, float]]:
        if not isinstance(ranges, Mapping):
            raise ValueError(f"{self.name}: param_ranges is a dict of {{param_name: (low, "
                             f"high)}}, got {ranges!r}")
        out = {}
        for name, bounds in ranges.items():
            if name not in self.param_names:
                raise ValueError(f"{self.name}: param_ranges names {name!r}, which is not one "
                                 f"of the parameters {self.param_names}")
            ok = (isinstance(bounds, (tuple, list)) and len(bounds) == 2
                  and all(isinstance(b, numbers.Real) and not isinstance(b, bool)
                          and not math.isnan(b) for b in bounds) and bounds[0] < bounds[1])
            if not ok:
                raise ValueError(f"{self.name}: param_ranges[{name!r}] must be (low, high) "
                                 f"numbers with low < high, got {bounds!r}")
            out[name] = (float(bounds[0]), float(bounds[1]))
        return out

    def as_vector(self, task: dict[str, Any]) -> tuple[float, ...]:
        """A task dict flattened to floats in ``param_names`` order (results files, plots).

        Examples:
            >>> from torchrl_bpr.presets import get_family
            >>> get_family("ant").as_vector({"goal": (1.0, 1.0), "gear": 50.0})
            (1.0, 1.0, 50.0)
        """
        out: list[float] = []
        for name in self.param_names:
            value = task[name]
            if isinstance(value, (tuple, list)):
                out.extend(float(v) for v in value)
            else:
                out.append(float(value))
        return tuple(out)

    # -- the env ---------------------------------------------------------------------------
    def register_env(self) -> None:
        """Registers ``env_id`` with gymnasium from ``entry_point`` (with a ``TimeLimit`` of
        ``max_steps``); a no-op when there is no entry point or the id is registered."""
        import gymnasium as gym

        if self.entry_point is not None and self.env_id not in gym.registry:
            gym.register(id=self.env_id, entry_point=self.entry_point,
                         max_episode_steps=self.max_steps)

    def gym_kwargs(self) -> dict[str, Any]:
        """Keywords ``gymnasium.make`` gets besides the task's: the family's episode limit where
        the id was registered by someone else (gymnasium keeps its own otherwise)."""
        return {"max_episode_steps": self.max_steps} if self.entry_point is None else {}

    def _registered_max_steps(self) -> int:
        import gymnasium as gym

        try:
            steps = gym.spec(self.env_id).max_episode_steps
        except gym.error.Error as err:
            raise ValueError(f"{self.name}: {self.env_id!r} is not a registered gymnasium id "
                             f"({err}); give entry_point and max_steps") from None
        if steps is None:
            raise ValueError(f"{self.name}: {self.env_id!r} has no TimeLimit; give max_steps")
        return int(steps)

    def _space_dims(self) -> tuple[int, int, bool]:
        import gymnasium as gym

        self.register_env()
        env = gym.make(self.env_id, **self.sources[0])
        try:
            obs, act = env.observation_space, env.action_space
        finally:
            env.close()
        if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
            raise ValueError(f"{self.name}: the observation space {obs} is not a flat Box; give "
                             "observation_dim")
        if isinstance(act, gym.spaces.Discrete):
            return int(obs.shape[0]), int(act.n), True
        if isinstance(act, gym.spaces.Box) and len(act.shape) == 1:
            return int(obs.shape[0]), int(act.shape[0]), False
        raise ValueError(f"{self.name}: the action space {act} is neither Discrete nor a flat "
                         "Box; give action_dim and discrete_actions")


def _setter(obj):
    """``setattr`` on a frozen dataclass, for its own ``__post_init__`` normalisation."""
    return lambda name, value: object.__setattr__(obj, name, value)


def _is_finite_number(value: Any) -> bool:
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int past float's range (a 400-digit JSON number)
        return False
