"""The continual agent's loop: reuse the library on each target, learn and add a new entry when
the target is unknown (:mod:`torchrl_bpr.continual` describes it)."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import json
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.record.loggers import CSVLogger, Logger

from .. import envs
from ..library import PolicyLibrary, SourceTask
from ..reuse_selector import BeliefSelector, ReuseSelector
from ..rollout import evaluate_policies, identification_steps, make_batched_env, play_episodes
from ..trainers import collect_mixed_transitions
from ..trainers._common import derive_seed
from .config import ContinualConfig
from .learner import Learner, _takes
from .likelihood import LikelihoodNoveltyDetector, episode_log_likelihood, own_task_log_likelihoods
from .novelty import CombinedNoveltyDetector, Detector, settled_source, source_detector
from .performance import PerformanceNoveltyDetector
from .records import EpisodeRecord, TargetRun, _jsonable
from .threshold import NoveltyDetector, default_margin, novelty_threshold, own_task_returns


def _setting(name: str) -> property:
    """A read-only attribute of the agent that reads its config (``agent.gamma``)."""
    return property(lambda self: getattr(self._config, name), doc=f"``config().{name}``")


class ContinualAgent:
    """Reuse the library on each target, learn and add a new entry when the target is unknown.

    :mod:`torchrl_bpr.continual` describes the loop. The library is expanded **in place** (load a
    fresh copy per independent run).

    Args:
        domain: the task family (:mod:`torchrl_bpr.envs`).
        library: the :class:`~torchrl_bpr.PolicyLibrary` to reuse and grow.
        learner: ``learner(make_env, *, seed, out_dir) -> LearnedPolicy`` (a
            :class:`~torchrl_bpr.continual.TrainerLearner`, or any callable with that signature;
            one that also takes ``beat`` and ``init_policy`` gets the library's bar and best
            policy on the target).

    Keyword Args:
        config: the settings (:class:`ContinualConfig`). Its fields are also accepted as
            keywords instead (``window=3``), which build it.
        library_dir: where the library is saved after every expansion (``None``: not saved).
        work_dir: trainer checkpoints (``work_dir/learn-<target>-<m>``; ``None``: none kept).
        logger: a torchrl :class:`~torchrl.record.loggers.Logger`; ``None``: a
            :class:`~torchrl.record.loggers.CSVLogger` in ``log_dir`` if given.
        log_dir: folder of the default CSV logger and of ``events.jsonl``.
        progress: called with a line of text at each event (the recipe prints it).
    """

    def __init__(
        self,
        domain: str,
        library: PolicyLibrary,
        learner: Learner,
        *,
        config: ContinualConfig | None = None,
        library_dir: str | Path | None = None,
        work_dir: str | Path | None = None,
        logger: Logger | None = None,
        log_dir: str | Path | None = None,
        progress: Callable[[str], Any] | None = None,
        detector: Detector | None = None,
        **settings,
    ):
        config = ContinualConfig.resolve(config, settings)
        envs.get_domain(domain)  # a clear error for an unknown domain
        if len(library) == 0:
            raise ValueError("the continual agent needs a library with at least one task")
        if library.domain not in (None, domain):
            raise ValueError(f"the library is a {library.domain!r} library, not {domain!r}")
        self.domain = domain
        self.library = library
        self.learner = learner
        self.own_returns: torch.Tensor | None = None
        if detector is not None:  # built once for several agents (a copy: it grows)
            if detector.kind != config.novelty or detector.window != config.window:
                raise ValueError(f"the detector is a {detector.kind!r} one with window "
                                 f"{detector.window}, the config asks for {config.novelty!r} "
                                 f"with window {config.window}")
            if detector.num_sources not in (None, len(library)):
                raise ValueError(f"the detector knows {detector.num_sources} sources, the "
                                 f"library has {len(library)}")
            self.detector = copy.deepcopy(detector)
            self.detector.reset()
            self._config = (config if config.novelty != "threshold" else dataclasses.replace(
                config, threshold=self.detector.threshold))
        elif config.novelty == "threshold":
            threshold, margin = config.threshold, config.margin
            if threshold is None:
                self.own_returns = own_task_returns(
                    domain, library, episodes=config.threshold_episodes,
                    seed=derive_seed(config.seed, "threshold"))
                margin = default_margin(domain, self.own_returns, margin)
                threshold = novelty_threshold(self.own_returns, margin)
            self.detector = NoveltyDetector(threshold, config.window)
            # The config as the agent runs it: the derived threshold and margin filled in.
            self._config = dataclasses.replace(config, threshold=self.detector.threshold,
                                               margin=margin)
        else:
            self.detector = source_detector(domain, library, config)
            self._config = config
        self.library_dir = None if library_dir is None else Path(library_dir)
        self.work_dir = None if work_dir is None else Path(work_dir)
        self.log_dir = None if log_dir is None else Path(log_dir)
        if logger is None and self.log_dir is not None:
            logger = CSVLogger(exp_name="continual", log_dir=str(self.log_dir), video_format="pt")
        self.logger = logger
        self.say = progress or (lambda _msg: None)
        self.events: list[dict] = []
        self.runs: list[TargetRun] = []
        self.episode_count = 0  # reuse episodes over all targets: the loggers' step
        self._phases = 0  # learning phases so far (admitted or not): seeds, work dirs, names
        if self.logger is not None:  # flat scalars and strings: what every logger accepts
            self.logger.log_hparams({
                k: v if isinstance(v, (int, float, str, bool)) else json.dumps(_jsonable(v))
                for k, v in self.hparams().items()})

    @property
    def threshold(self) -> float:
        return self.detector.threshold

    @property
    def window(self) -> int:
        return self.detector.window

    margin = _setting("margin")
    samples = _setting("samples")
    model_samples = _setting("model_samples")
    exploration_sigma = _setting("exploration_sigma")
    max_learning_phases = _setting("max_learning_phases")
    admit_worse = _setting("admit_worse")
    gamma = _setting("gamma")
    seed = _setting("seed")
    belief = _setting("belief")
    hindsight_episodes = _setting("hindsight_episodes")

    def config(self) -> ContinualConfig:
        """The settings as the agent runs them (the threshold and margin it derived filled in):
        ``ContinualAgent(domain, library, learner, config=agent.config())`` runs the same."""
        return self._config

    def hparams(self) -> dict:
        """:meth:`config` as a dict, with the domain, the library and the learner (JSON-friendly;
        what the logger records)."""
        learner_cfg = getattr(self.learner, "config", None)
        return {
            "domain": self.domain, **self._config.to_dict(),
            "library_tasks": len(self.library),
            "own_task_returns": None if self.own_returns is None else self.own_returns.tolist(),
            "novelty_detector": self.detector.record(),
            "learner": type(self.learner).__name__,
            "learner_config": learner_cfg.to_dict() if hasattr(learner_cfg, "to_dict") else None,
        }

    # -- the loop ------------------------------------------------------------------------
    def run(self, targets: Sequence[dict], episodes: int | None = None) -> list[TargetRun]:
        """:meth:`run_target` on each target in turn, the library growing along the way
        (``episodes``: default ``config().episodes``)."""
        start = len(self.runs)
        info = envs.get_domain(self.domain)
        targets = [info.check_task(dict(t)) for t in targets]  # all of them, before the first runs
        return [self.run_target(t, episodes, target_index=start + i) for i, t in enumerate(targets)]

    def run_target(self, task: dict, episodes: int | None = None, *,
                   target_index: int | None = None) -> TargetRun:
        """Play ``episodes`` (default ``config().episodes``) reuse episodes on ``task``, with a
        learning phase if it is unknown."""
        episodes = self._config.episodes if episodes is None else episodes
        if episodes < 1:
            raise ValueError(f"episodes must be positive, got {episodes}")
        i = len(self.runs) if target_index is None else int(target_index)
        t0 = time.perf_counter()
        run = TargetRun(target_index=i, params=dict(task), library_size_before=len(self.library))
        self._event("target_start", target=i, params=_jsonable(task),
                    library_size=len(self.library))
        segment = 0
        while len(run.episodes) < episodes:
            self.detector.reset()
            novel = False
            selector = BeliefSelector(self.library, belief=self.belief)
            seed = derive_seed(self.seed, "reuse", i, segment)
            self._event("reuse_phase", target=i, segment=segment, library_size=len(self.library),
                        episode=len(run.episodes))
            with contextlib.closing(self._play(task, selector, seed=seed,
                                               max_episodes=episodes - len(run.episodes))) as eps:
                for ret, disc, length, index, belief, log_lik in eps:
                    source = settled_source(belief, index)
                    flagged = self.detector.update(
                        ret, source=source, log_likelihood=episode_log_likelihood(log_lik, source))
                    record = EpisodeRecord(
                        episode=len(run.episodes), segment=segment, library_size=len(self.library),
                        ret=ret, discounted=disc, length=length, policy_index=index,
                        belief=belief, window_mean=self.detector.window_mean,
                        log_likelihood=log_lik)
                    run.episodes.append(record)
                    self._log_episode(i, record)
                    if flagged and len(run.learning) < self.max_learning_phases:
                        novel = True
                        break
            if not novel:
                break
            if run.detected_after is None:
                run.detected_after = len(run.episodes)
            self._event("phase_switch", to="learning", target=i, episode=len(run.episodes),
                        window_mean=self.detector.window_mean, threshold=self.threshold,
                        reason=self.detector.reason())
            run.learning.append(self.learn(task, target_index=i,
                                           window_mean=self.detector.window_mean,
                                           detected_after=len(run.episodes)))
            self._event("phase_switch", to="reuse", target=i, episode=len(run.episodes),
                        library_size=len(self.library))
            segment += 1
        self._finish(run, task)
        run.library_size_after = len(self.library)
        run.seconds = time.perf_counter() - t0
        self.runs.append(run)
        self._event("target_end", target=i, learned=run.learned,
                    final_return=run.episodes[-1].ret, library_size=len(self.library),
                    identification_steps=run.summary()["identification_steps"])
        return run

    def library_best(self, task: dict, *, target_index: int, phase: int = 0
                     ) -> tuple[float, int] | None:
        """``(mean return, policy index)`` of the library policy that does best on ``task``
        over ``beat_episodes`` episodes each (seeded by target and phase); ``None`` with
        ``beat_episodes=0``."""
        episodes = self._config.beat_episodes
        if episodes == 0:
            return None
        returns = evaluate_policies(self.domain, [dict(task)], self.library, episodes=episodes,
                                    gamma=self.gamma,
                                    seed=derive_seed(self.seed, "beat", target_index, phase)
                                    )["returns"][0].mean(-1)  # [n policies]
        best = int(returns.argmax())
        return float(returns[best]), best

    def _learner_options(self, bar: float | None, best: tuple[float, int] | None) -> dict:
        """The bar and the library's best policy (a warm start's weights), for a learner that
        takes them."""
        options = {} if bar is None or not _takes(self.learner, "beat") else {"beat": bar}
        if best is not None and _takes(self.learner, "init_policy"):
            options["init_policy"] = self.library.policies[best[1]]
        return options

    def learn(self, task: dict, *, target_index: int, window_mean: float | None = None,
              detected_after: int | None = None) -> dict:
        """The learning phase on ``task``: measure the bar, train, collect, fit, expand, save.
        Returns its record.

        The bar is the higher of ``window_mean`` and :meth:`library_best`. The learner trains
        until its policy beats it (when the learner takes ``beat``, as
        :class:`~torchrl_bpr.continual.TrainerLearner` does), from the library's best policy's
        weights when the learner takes ``init_policy`` and warm-starts (``TrainerLearner``'s
        ``warm_start``); a policy that does not beat it is discarded
        unless ``admit_worse`` (the record then has ``"learned": False, "rejected": True`` and no
        ``index``).
        """
        t0 = time.perf_counter()
        m = self._phases
        self._phases += 1
        make_env = functools.partial(envs.make, self.domain, **task)
        out_dir = None if self.work_dir is None else self.work_dir / f"learn-{target_index}-{m}"
        best = self.library_best(task, target_index=target_index, phase=m)
        candidates = [v for v in (window_mean, None if best is None else best[0]) if v is not None]
        bar = max(candidates) if candidates else None
        learned = self.learner(make_env, seed=derive_seed(self.seed, "learn", target_index, m),
                               out_dir=out_dir, **self._learner_options(bar, best))
        t_train = time.perf_counter() - t0
        info = {
            "learned": True, "target_index": target_index, "detected_after": detected_after,
            "window_mean": window_mean, "threshold": self.threshold,
            "library_best_return": None if best is None else best[0],
            "library_best_policy": None if best is None else best[1],
            "bar": bar, "beats_bar": None if bar is None else bool(learned.eval_return > bar),
            "frames": learned.frames,
            "trained_frames": learned.evaluation.get("trained_frames", learned.frames),
            "eval_return": learned.eval_return,
            "solved": learned.solved, "train_wall_seconds": round(learned.wall_seconds, 2),
            "warm_started": learned.warm_started,
        }
        if (not self.admit_worse and bar is not None
                and learned.eval_return <= bar):  # False for a NaN eval_return
            record = {**info, "learned": False, "rejected": True, "name": None, "index": None,
                      "library_size": len(self.library), "seconds": time.perf_counter() - t0,
                      "train_seconds": t_train, "saved_to": None,
                      "evaluation": learned.evaluation}
            self._event("rejected_entry", target=target_index,
                        **{k: v for k, v in record.items() if k != "evaluation"})
            if self.logger is not None:
                self.logger.log_scalar("continual/rejected_policy_eval_return",
                                       learned.eval_return, step=self.episode_count)
            return record
        data = collect_mixed_transitions(
            make_env, [*self.library.policies, learned.policy], self.samples,
            exploration_sigma=self.exploration_sigma,
            seed=derive_seed(self.seed, "samples", target_index, m))
        fit_on = data if self.model_samples is None else data[: self.model_samples]
        model = self.library.fit_model(fit_on)
        name = self._new_name(m)
        info.update(samples=self.samples, model_samples=int(fit_on.shape[0]))
        entry: SourceTask = self.library.expand(
            name, dict(task), learned.policy, learned.policy_config, data, model=model,
            info=_jsonable(info))
        index = len(self.library) - 1
        self._grow_detector(task, index, target_index=target_index, phase=m)
        saved = None
        if self.library_dir is not None:
            saved = str(self.library.save(self.library_dir))
        record = {**info, "name": entry.name, "index": index, "library_size": len(self.library),
                  "seconds": time.perf_counter() - t0, "train_seconds": t_train,
                  "saved_to": saved, "evaluation": learned.evaluation}
        self._event("new_entry", target=target_index,
                    **{k: v for k, v in record.items() if k != "evaluation"})
        if self.logger is not None:
            step = self.episode_count
            self.logger.log_scalar("continual/learning_phase", float(target_index), step=step)
            self.logger.log_scalar("continual/new_entry", float(index), step=step)
            self.logger.log_scalar("continual/new_policy_eval_return", learned.eval_return,
                                   step=step)
            self.logger.log_scalar("continual/learning_frames", float(learned.frames), step=step)
            self.logger.log_scalar("continual/learning_seconds", record["seconds"], step=step)
        return record

    # -- internals -----------------------------------------------------------------------
    def _grow_detector(self, task: dict, index: int, *, target_index: int, phase: int) -> None:
        """The new entry's own-task statistics, for the tests whose bounds are per source: its
        policy's returns in its task (the return test), and its episodes there under its model
        (the likelihood test)."""
        detector = self.detector
        parts = ((detector.performance, detector.likelihood)
                 if isinstance(detector, CombinedNoveltyDetector) else (detector,))
        for part in parts:
            if isinstance(part, PerformanceNoveltyDetector):
                own = evaluate_policies(self.domain, [dict(task)], [self.library.policies[index]],
                                        episodes=self._config.novelty_episodes,
                                        seed=derive_seed(self.seed, "novelty", target_index, phase))
                part.add_source(own["returns"][0, 0])
            elif isinstance(part, LikelihoodNoveltyDetector):
                own = own_task_log_likelihoods(
                    self.domain, self.library, episodes=self._config.novelty_episodes,
                    seed=derive_seed(self.seed, "novelty-likelihood", target_index, phase),
                    sources=[index])
                part.add_source(own["log_likelihood"][0, :, index])

    def _play(self, task: dict, selector: ReuseSelector, *, seed: int, max_episodes: int
              ) -> Iterator[tuple]:
        """Episodes of ``selector`` on ``task`` (:func:`~torchrl_bpr.rollout.play_episodes`,
        one env), one at a time.

        Yields ``(return, discounted return, length, policy_index [L], belief [L, n],
        log-likelihood [L, n])`` after each episode (the last two ``None`` without a belief):
        the per-step log-likelihoods are those the belief's update computed. The belief
        transform keeps the belief across episode ends.
        """
        env = make_batched_env(self.domain, [dict(task)], seed=seed)
        loop = play_episodes(env, selector, max_episodes, gamma=self.gamma, seed=seed,
                             max_iterations=1_000_000,
                             record_log_likelihood=isinstance(selector, BeliefSelector))
        with contextlib.closing(loop):
            for finished in loop:
                for e in finished:
                    yield (e.ret, e.discounted, e.length, e.policy_index, e.belief,
                           e.log_likelihood)

    def _finish(self, run: TargetRun, task: dict) -> None:
        """The correct source of the last reuse phase and its identification steps."""
        if run.new_entry is not None:
            correct = run.new_entry
        elif self.hindsight_episodes > 0:
            returns = evaluate_policies(self.domain, [dict(task)], self.library,
                                        episodes=self.hindsight_episodes,
                                        seed=derive_seed(self.seed, "hindsight", run.target_index)
                                        )["returns"]
            correct = int(returns.mean(-1).argmax(-1)[0])
        else:
            return
        run.correct_source = int(correct)
        last = run.segment(-1)
        beliefs = [e.belief for e in last if e.belief is not None]
        if not beliefs or beliefs[0].shape[-1] <= correct:
            return
        belief = torch.cat(beliefs)[None]
        steps = identification_steps(belief, torch.ones(belief.shape[:2], dtype=torch.bool),
                                     torch.tensor([correct]))
        run.identification_steps = float(steps[0])

    def _new_name(self, k: int) -> str:
        prefix = envs.get_domain(self.domain).name  # the family's name, not a module:ATTR spec
        while f"{prefix}-learned-{k}" in self.library.names:
            k += 1
        return f"{prefix}-learned-{k}"

    def _log_episode(self, target_index: int, record: EpisodeRecord) -> None:
        self.episode_count += 1
        if self.logger is None:
            return
        step = self.episode_count
        scalars = {
            "continual/return": record.ret, "continual/discounted_return": record.discounted,
            "continual/length": record.length, "continual/library_size": record.library_size,
            "continual/target": target_index, "continual/segment": record.segment,
            "continual/threshold": self.threshold,
        }
        if record.window_mean is not None:
            scalars["continual/window_mean"] = record.window_mean
        for name, value in scalars.items():
            self.logger.log_scalar(name, float(value), step=step)

    def _event(self, kind: str, **data) -> None:
        event = {"event": kind, "episode_count": self.episode_count, "time": time.time(),
                 **_jsonable(data)}
        self.events.append(event)
        line = json.dumps(event, allow_nan=False, default=str)
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            with open(self.log_dir / "events.jsonl", "a") as f:
                f.write(line + "\n")
        experiment = getattr(self.logger, "experiment", None) if self.logger is not None else None
        if kind in _LIBRARY_EVENTS and hasattr(experiment, "add_text"):
            experiment.add_text("continual_events", line + "\n", global_step=len(self.events))
        if kind in (*_LIBRARY_EVENTS, "target_end"):
            self.say(_describe(event))


#: the events that the TensorBoard text log gets and the progress line reports
_LIBRARY_EVENTS = ("phase_switch", "new_entry", "rejected_entry")


def _describe(event: dict) -> str:
    kind, t = event["event"], event.get("target")
    if kind == "phase_switch" and event["to"] == "learning":
        return f"[target {t}] episode {event['episode']}: {event['reason']}: learning phase"
    if kind == "phase_switch":
        return f"[target {t}] back to reuse with {event['library_size']} library tasks"
    if kind == "new_entry":
        saved = f", saved to {event['saved_to']}" if event.get("saved_to") else ""
        return (f"[target {t}] new entry {event['name']} (index {event['index']}): "
                f"{event['frames']} frames, eval return {_number(event['eval_return'])} "
                f"(the library's best on this target: {_number(event['bar'])}), "
                f"{event['train_wall_seconds']:.1f}s of training{saved}")
    if kind == "rejected_entry":
        return (f"[target {t}] new policy discarded: eval return {event['eval_return']:.2f} "
                f"does not beat the library's {_number(event['bar'])} on this target "
                f"({event['frames']} frames, {event['train_wall_seconds']:.1f}s of training)")
    return (f"[target {t}] done: learned {event['learned']}, final return "
            f"{event['final_return']:.2f}, identification steps {event['identification_steps']}")


def _number(value) -> str:
    """A logged float (``None`` where it was NaN: :func:`_jsonable`)."""
    return "nan" if value is None else f"{value:.2f}"
