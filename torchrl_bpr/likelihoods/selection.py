"""Choosing the observation model from source-task data alone.

The observation model's free choices (standardising the data, fitting the GP's hyperparameters
or keeping the paper's, the noise model and the loss) decide how fast the belief finds the
right source. They are chosen here without a target task: every candidate is fitted on the first
``fit_samples`` stored transitions of every source task, exactly as the library fits its
models, and tested on the task's later stored transitions, which no model saw. Two measures:

- **identification**: windows of ``window`` held-out transitions of task j (the stored
  transitions are a shuffled mix of every library policy's steps) are filtered from the uniform
  prior with :func:`~torchrl_bpr.bayes.bayes_update` (with the belief's evidence cap), as a
  target task would be if it were task j: the share of windows that end on j
  (``correct_rate``), and the median step from which the belief's argmax stays on j;
- **calibration**: the held-out log predictive density of each task's own model,

      score(candidate) = 1/n sum_j mean_{(x, y) held out of task j} log P_j(y | x),

  the cross-validated log-likelihood, a proper scoring rule: a model that claims more confidence
  than its errors warrant loses on the held-out steps it misses.

The rule: the candidates whose ``correct_rate`` is within ``rate_tolerance`` of the best
candidate's are *eligible* (a model must first tell its own task from the others on data it has
not seen: a sharp model whose rare large errors (a leg touching the ground) hand the belief to
another task fails here however high its average density); among them the highest score wins
(the first listed on a tie). Identification alone does not choose, because on the library's own
tasks an overconfident model identifies as well as a calibrated one, which is not so on a
target near a source but not equal to it.

An eligible candidate must also rank each task's own model first on that task's held-out
transitions, by their mean log-likelihood without the belief's cap (``own_task_first``):
identification filters through the evidence cap, so a model that gives a few steps (the ones
that end an episode, say) a density thousands of nats too low can identify well while its
own task's data are likelier under another task's model. When no candidate within
``rate_tolerance`` of the best passes, the rule is applied among those that do (and, when none
does, among all).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_bpr.likelihoods import TransitionSignal
    >>> from torchrl_bpr.likelihoods.selection import ModelCandidate, select_model
    >>> sig = TransitionSignal(1, 1, targets=("next_observation",))
    >>> def data(slope, n=120):
    ...     g = torch.Generator().manual_seed(int(10 * slope) + 50)
    ...     s, a = torch.randn(n, 1, generator=g), torch.randn(n, 1, generator=g)
    ...     ns = s + 0.01 * slope * a + 0.001 * torch.randn(n, 1, generator=g)
    ...     return TensorDict(observation=s, action=a,
    ...                       next=TensorDict(observation=ns, batch_size=[n]), batch_size=[n])
    >>> candidates = [ModelCandidate("paper", "gp", {}),
    ...               ModelCandidate("standardised", "gp", {"standardise": True})]
    >>> choice = select_model(sig, [data(1.0), data(-1.0)], candidates, fit_samples=60)
    >>> choice.chosen.name, choice.scores[0]["name"]
    ('standardised', 'paper')
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase

from .._config import _plain
from ..bayes import DEFAULT_EVIDENCE_CAP, bayes_update
from .kinds import LIKELIHOODS
from .signal import TransitionSignal

__all__ = [
    "DEFAULT_CANDIDATES",
    "ModelCandidate",
    "ModelSelection",
    "candidate_summaries",
    "default_candidates",
    "select_model",
]

#: The rule of :func:`select_model` (module docstring).
CRITERION = ("heldout_log_likelihood among the candidates that identify held-out windows best "
             "and rank each task's own model first on its held-out transitions")


@dataclass(frozen=True)
class ModelCandidate:
    """One observation model to consider: a name, a likelihood kind and its settings
    (keywords of :class:`~torchrl_bpr.likelihoods.GPConfig` or ``MLPConfig``)."""

    name: str
    likelihood: str
    config: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.likelihood not in ("gp", "mlp"):
            raise ValueError(f"a candidate's likelihood is 'gp' or 'mlp', got "
                             f"{self.likelihood!r}")
        object.__setattr__(self, "config", dict(self.config))

    def with_base(self, base: Mapping[str, Any]) -> ModelCandidate:
        """The candidate with ``base``'s settings under its own (a family's architecture)."""
        return ModelCandidate(self.name, self.likelihood, {**base, **self.config})

    def to_dict(self) -> dict:
        return {"name": self.name, "likelihood": self.likelihood,
                "config": _plain(self.config)}


#: Student's t degrees of freedom of the heavy-tailed candidates, a common robust choice
#: (Lange, Little and Taylor 1989), not tuned.
ROBUST_DF = 4.0
_FIT = {"fit_hyperparameters": True, "fit_iterations": 200}

#: The candidates of each likelihood kind, simplest first (the first wins a tie). The GP's:
#: the paper's fixed hyperparameters, the same fitted by marginal likelihood per output, both on
#: standardised data too, and each scored under Student's t (``-t``; the same fit).
#: The MLP's: the paper's fixed variance (the family's base settings give it), the same as
#: Student's t squared scale, its maximum-likelihood value, the same fitted without the steps
#: that end an episode (where a goal bonus or a fall comes), both again as Student's t with its
#: maximum-likelihood scale (the rare steps every model misses then neither set the scale nor,
#: on held-out data, cost thousands of nats), a learned input-dependent variance (Gaussian NLL)
#: and an ensemble of five such networks (the moment-matched mixture).
DEFAULT_CANDIDATES: dict[str, tuple[ModelCandidate, ...]] = {
    "gp": tuple(
        ModelCandidate(name + suffix, "gp", {**config, **extra})
        for name, config in (("paper", {}), ("fitted", _FIT),
                             ("standardised", {"standardise": True}),
                             ("standardised-fitted", {"standardise": True, **_FIT}))
        for suffix, extra in (("", {}), ("-t", {"df": ROBUST_DF}))
    ),
    "mlp": (
        ModelCandidate("fixed-variance", "mlp", {}),
        ModelCandidate("fixed-variance-t", "mlp", {"df": ROBUST_DF}),
        ModelCandidate("learned-variance", "mlp", {"variance": "learned"}),
        ModelCandidate("learned-variance-without-episode-ends", "mlp",
                       {"variance": "learned", "fit_episode_ends": False}),
        ModelCandidate("learned-scale-t", "mlp", {"variance": "learned", "df": ROBUST_DF}),
        ModelCandidate("learned-scale-t-without-episode-ends", "mlp",
                       {"variance": "learned", "df": ROBUST_DF, "fit_episode_ends": False}),
        ModelCandidate("heteroscedastic", "mlp", {"variance": "heteroscedastic"}),
        ModelCandidate("heteroscedastic-ensemble", "mlp",
                       {"variance": "heteroscedastic", "ensemble": 5}),
    ),
}


def default_candidates(likelihood: str, base: Mapping[str, Any] | None = None
                       ) -> tuple[ModelCandidate, ...]:
    """The :data:`DEFAULT_CANDIDATES` of ``likelihood``, each over the settings ``base``."""
    if likelihood not in DEFAULT_CANDIDATES:
        raise ValueError(f"no default candidates for likelihood {likelihood!r}")
    return tuple(c.with_base(base or {}) for c in DEFAULT_CANDIDATES[likelihood])


@dataclass
class ModelSelection:
    """What :func:`select_model` chose and why: the chosen candidate and every candidate's
    scores (``name``, ``likelihood``, ``config``, ``score``, ``heldout_log_likelihood`` per
    task, ``own_task_first``, ``identification`` on held-out windows, ``fit_seconds``; or
    ``error`` when it could not be fitted)."""

    chosen: ModelCandidate
    scores: list[dict]
    fit_samples: int
    heldout_samples: int
    window: int
    rate_tolerance: float = 0.01
    tasks: list[str] = field(default_factory=list)
    criterion: str = CRITERION
    #: The chosen candidate's module, fitted on the first ``fit_samples`` of every task (what
    #: the library installs; not part of the record).
    model: Any = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """A JSON-friendly record (the library manifest's and results.json's)."""
        return {
            "setting": "selected",
            "criterion": self.criterion,
            "chosen": self.chosen.to_dict(),
            "fit_samples": self.fit_samples,
            "heldout_samples": self.heldout_samples,
            "window": self.window,
            "rate_tolerance": self.rate_tolerance,
            "tasks": list(self.tasks),
            "candidates": self.scores,
            "reason": self.reason(),
        }

    def reason(self) -> str:
        """One sentence: why the chosen candidate won, against the runner-up and the
        candidates left out for identifying less."""
        best = next(s for s in self.scores if s["name"] == self.chosen.name)
        rate = best["identification"]["correct_rate"]
        text = (f"{best['name']} identifies {rate:.1%} of the {self.window}-step held-out "
                f"windows and has the highest held-out log-likelihood of each task's own model "
                f"among the candidates within {self.rate_tolerance:.0%} of the best "
                f"identification ({best['score']:.3f} nats per transition on "
                f"{self.heldout_samples} held-out transitions per task")
        others = sorted((s for s in self.scores if s.get("eligible") and s is not best),
                        key=lambda s: -s["score"])
        if others:
            text += f"; next {others[0]['name']} with {others[0]['score']:.3f}"
        out = [s for s in self.scores if s.get("score") is not None and not s["eligible"]]
        unranked = [s for s in out if not s.get("own_task_first", True)]
        if unranked:
            text += ("; left out for ranking another task's model first on a task's held-out "
                     "transitions: " + ", ".join(
                         f"{s['name']} ({s['identification']['correct_rate']:.1%}, "
                         f"{s['score']:.3f})" for s in unranked))
        less = [s for s in out if s.get("own_task_first", True)]
        if less:
            text += "; left out for identifying less: " + ", ".join(
                f"{s['name']} ({s['identification']['correct_rate']:.1%}, "
                f"{s['score']:.3f})" for s in less)
        return text + ")"


def select_model(
    signal: TransitionSignal,
    datasets: Sequence[TensorDictBase],
    candidates: Sequence[ModelCandidate],
    *,
    fit_samples: int,
    heldout_samples: int | None = 1000,
    window: int = 10,
    rate_tolerance: float = 0.01,
    evidence_cap: float | None = DEFAULT_EVIDENCE_CAP,
    task_names: Sequence[str] | None = None,
    progress=None,
) -> ModelSelection:
    """Choose among ``candidates`` on the source tasks' stored transitions (module docstring).

    Args:
        signal: what the models predict.
        datasets: each source task's stored transitions (shuffled, as the library stores them);
            the candidates are fitted and scored on their device, and the chosen ``model`` is
            there.
        candidates: the models to consider (at least one).
        fit_samples: the first ``fit_samples`` transitions of each task fit its model.
        heldout_samples: how many of the following ones score it (``None``: all the rest).
        window: transitions per identification window.
        rate_tolerance: how far below the best ``correct_rate`` a candidate stays eligible.
        evidence_cap: the belief's cap in those windows (``BeliefTransform``'s default).
        task_names: the tasks' names, for the record.
        progress: ``print``-like callable for one line per candidate.

    Raises:
        ValueError: no candidates, no datasets, or a task without held-out transitions.
    """
    fit, heldout = _split_transitions(candidates, datasets, fit_samples, heldout_samples)
    scores, built = [], {}
    fitted: dict = {}  # candidates that differ only in how y is scored share one fit
    for candidate in candidates:
        scores.append(_score_candidate(candidate, signal, fit, heldout, fitted, built,
                                       window=window, evidence_cap=evidence_cap,
                                       progress=progress))
    chosen = candidates[_choose(scores, rate_tolerance)]
    # Rebuilt from the stored fit (a factorisation, no refit) rather than keeping every
    # candidate's module alive.
    cls, key, config = built[chosen.name]
    return ModelSelection(chosen=chosen, scores=scores, fit_samples=fit_samples,
                          model=cls.from_task_states(signal, fitted[key], config=config),
                          heldout_samples=min(h.shape[0] for h in heldout), window=window,
                          rate_tolerance=rate_tolerance,
                          tasks=list(task_names or [f"task-{j}" for j in range(len(datasets))]))


def _split_transitions(candidates, datasets, fit_samples: int, heldout_samples: int | None
                       ) -> tuple[list, list]:
    """Each task's first ``fit_samples`` transitions and its held-out ones after them; raises
    when there is nothing to choose from or a task has nothing left to hold out."""
    if not candidates:
        raise ValueError("select_model needs at least one candidate")
    if not datasets:
        raise ValueError("select_model needs the transitions of at least one source task")
    short = [j for j, d in enumerate(datasets) if d.shape[0] <= fit_samples]
    if short:
        raise ValueError(
            f"source tasks {short} store {[datasets[j].shape[0] for j in short]} transitions: "
            f"none left after the {fit_samples} that fit the model to score it on; store more "
            "(--samples) or fit on fewer (--model-samples)")
    stop = None if heldout_samples is None else fit_samples + heldout_samples
    return [d[:fit_samples] for d in datasets], [d[fit_samples:stop] for d in datasets]


def _score_candidate(candidate: ModelCandidate, signal: TransitionSignal, fit, heldout,
                     fitted: dict, built: dict, *, window: int, evidence_cap, progress) -> dict:
    """A candidate's record: fitted on ``fit`` (or rebuilt from the fit of a candidate it
    differs from only in how y is scored, kept in ``fitted``), scored on ``heldout``; the
    error instead when it could not be fitted. ``built`` keeps how to rebuild it."""
    t0 = time.perf_counter()
    record = candidate.to_dict()
    try:
        cls = LIKELIHOODS[candidate.likelihood]
        config = cls.config_class.from_dict(candidate.config)
        key = (candidate.likelihood, repr({k: v for k, v in config.to_dict().items()
                                           if k not in cls.scoring_fields}))
        if key in fitted:
            model = cls.from_task_states(signal, fitted[key], config=config)
        else:
            model = cls.from_datasets(signal, fit, config=config)
            fitted[key] = [model.task_state(j) for j in range(model.num_tasks)]
        built[candidate.name] = (cls, key, config)
        fit_seconds = time.perf_counter() - t0
        with torch.no_grad():
            # [m_j, n] each, on the CPU whatever device the model scored on
            lls = [model.log_likelihood(h).double().cpu() for h in heldout]
    except (ValueError, RuntimeError, torch.linalg.LinAlgError) as err:
        record.update(score=None, error=f"{type(err).__name__}: {err}")
        if progress:
            progress(f"  {candidate.name}: could not be fitted ({err})")
        return record
    own = [ll[:, j] for j, ll in enumerate(lls)]
    per_task = [_mean(o) for o in own]
    score = None if any(v is None for v in per_task) else sum(per_task) / len(per_task)
    record.update(
        score=score,
        heldout_log_likelihood=per_task,
        own_task_first=_own_task_first(lls),
        identification=_identification(lls, window, evidence_cap),
        fit_seconds=round(fit_seconds, 2),
    )
    if progress:
        ident = record["identification"]
        progress(f"  {candidate.name}: held-out log-likelihood "
                 f"{'-' if score is None else f'{score:.3f}'} nats/transition, identifies "
                 f"{ident['correct_rate']:.0%} of {window}-step windows (median step "
                 f"{ident['median_steps']}), fit {fit_seconds:.1f} s")
    return record


def _choose(scores: list[dict], rate_tolerance: float) -> int:
    """The index of the chosen candidate (module docstring's rule), each record marked
    ``eligible`` or not on the way; raises when no candidate could be fitted."""
    scored = [i for i, s in enumerate(scores) if s.get("score") is not None]
    if not scored:
        raise ValueError("no candidate observation model could be fitted: "
                         + "; ".join(f"{s['name']}: {s.get('error')}" for s in scores))
    ranking = [i for i in scored if scores[i].get("own_task_first", True)]
    eligible = [i for i in _identify_best(scores, scored, rate_tolerance) if i in ranking]
    if not eligible:  # the rule among the candidates that rank the tasks (or, none: all)
        eligible = _identify_best(scores, ranking or scored, rate_tolerance)
    for i, s in enumerate(scores):
        s["eligible"] = i in eligible
    return max(eligible, key=lambda i: (scores[i]["score"], -i))


def _identify_best(scores: list[dict], pool: list[int], rate_tolerance: float) -> list[int]:
    """The candidates of ``pool`` within ``rate_tolerance`` of its best ``correct_rate``."""
    best_rate = max(scores[i]["identification"]["correct_rate"] for i in pool)
    return [i for i in pool
            if scores[i]["identification"]["correct_rate"] >= best_rate - rate_tolerance]


def _own_task_first(lls: Sequence[torch.Tensor]) -> bool:
    """Whether every task's held-out transitions (``lls[j]``: ``[m_j, n]``) have their highest
    mean log-likelihood under the task's own model (non-finite means count as lowest)."""
    for j, ll in enumerate(lls):
        means = torch.nan_to_num(ll.mean(0), nan=-math.inf)
        if int(means.argmax()) != j or not math.isfinite(float(means[j])):
            return False
    return True


def candidate_summaries(record: dict) -> list[dict]:
    """Each candidate of a selection record (:meth:`ModelSelection.to_dict`) in brief: its
    ``name``, ``score``, ``eligible`` and identification ``correct_rate``."""
    return [{"name": c["name"], "score": c.get("score"), "eligible": c.get("eligible"),
             "correct_rate": (c.get("identification") or {}).get("correct_rate")}
            for c in record.get("candidates", [])]


def _mean(values: torch.Tensor) -> float | None:
    value = float(values.mean())
    return value if math.isfinite(value) else None


def _identification(lls: Sequence[torch.Tensor], window: int, evidence_cap) -> dict:
    """Filter windows of each task's held-out log-likelihoods from the uniform prior: the share
    ending on the task, and the median step (1-based) from which the argmax stays on it
    (``window + 1`` for a window that does not end on it)."""
    n = lls[0].shape[-1]
    steps, correct = [], []
    for j, ll in enumerate(lls):
        w = ll.shape[0] // window
        if w == 0:
            continue
        chunks = ll[: w * window].reshape(w, window, n)
        belief = torch.full((w, n), 1.0 / n, dtype=torch.float64)
        on_task = torch.empty(w, window, dtype=torch.bool)
        for t in range(window):
            belief = bayes_update(belief, chunks[:, t], evidence_cap=evidence_cap)
            on_task[:, t] = belief.argmax(-1) == j
        # The first step of the final run of steps on task j.
        stays = on_task.flip(-1).long().cumprod(-1).sum(-1)  # trailing steps on j
        steps.append(window - stays + 1)
        correct.append(on_task[:, -1])
    if not steps:
        return {"windows": 0, "correct_rate": 0.0, "median_steps": None}
    steps_t, correct_t = torch.cat(steps), torch.cat(correct)
    return {"windows": int(steps_t.numel()), "correct_rate": float(correct_t.double().mean()),
            "median_steps": float(steps_t.double().median())}
