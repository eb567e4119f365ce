"""The likelihood test: novel when the settled source's model explains the target clearly worse
than its own task.

The likelihood test (:class:`LikelihoodNoveltyDetector`, ``novelty="likelihood"``): the
observation model's own evidence. A reused source on a task it knows should explain the
transitions about as well as it explains its own task's. Per episode e, ``l_e`` is the mean
per-step log-likelihood (nats per transition) of its transitions under model ``j_e``: the
``log P_j`` the belief's update computed at each step
(:func:`~torchrl_bpr.rollout.play_episodes`'s ``record_log_likelihood``, not computed again).
After the burn-in, a learning phase starts when::

    (1/k) sum_{e in last k} l_e  <  (1/k) sum_{e in last k} [ low_{j_e} - margin ],

from the source tasks only (:func:`own_task_log_likelihoods`: ``novelty_episodes`` episodes of
each source policy j in its own task j, every model scoring them):

- ``low_j`` = the q-quantile of the means of k consecutive own-task episodes of source j under
  model j (the test's statistic as source j's own task gives it);
- ``margin = f * min_j gap_j``, ``gap_j = L[j, j] - max_{i != j} L[j, i]``, ``L[j, i]`` the
  mean statistic of source j's own episodes under model i: the least drop that moving a known
  task to its nearest known neighbour costs, and f = :data:`LIKELIHOOD_MARGIN_FRACTION` = 0.5:
  a target the settled model explains closer to its own level than halfway to its nearest
  neighbour's is known. It is the floor where a source's own statistic has no spread (nav2d is
  deterministic). The nearest gap, not the table's range, because the log-likelihoods of far
  pairs of models lie 10^5 nats a step apart on CartPole. Half, as measured on source data
  (``benchmarks/novelty_sources.py``, :mod:`torchrl_bpr.continual.novelty`): on nav2d every
  left-out source is still detected with f up to 0.5 and one in four is missed from 0.6; a tenth
  (BPR's ``auto_eps_u`` fraction) would flag the goals half a unit off a source as new (the
  per-step log-likelihood of nav2d's GP models drops 4 to 6 nats there).

A learned entry gets its ``low`` from ``novelty_episodes`` episodes of its policy in its task
under its model (the margin stays).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import torch

from ..belief import BeliefTransform
from ..library import PolicyLibrary
from ..reuse_selector import FixedSelector
from ..rollout import make_batched_env, play_episodes
from ..trainers._common import derive_seed
from .threshold import DEFAULT_WINDOW

#: The likelihood test's margin as a fraction of the least gap between a source's own level and
#: its episodes' level under the nearest other source's model: halfway (module docstring).
LIKELIHOOD_MARGIN_FRACTION = 0.5


def episode_log_likelihood(log_likelihood: torch.Tensor | None, source: int) -> float | None:
    """The mean per-step ``log P_source`` of an episode (nats per transition) from its
    ``[L, n]`` per-step log-likelihoods (``None`` without them).

    Examples:
        >>> episode_log_likelihood(torch.tensor([[-1.0, -9.0], [-3.0, -7.0]]), 1)
        -8.0
    """
    if log_likelihood is None:
        return None
    return float(torch.as_tensor(log_likelihood, dtype=torch.float64)[:, int(source)].mean())


class _ScoredFixedSelector(FixedSelector):
    """A :class:`~torchrl_bpr.baselines.FixedSelector` whose transitions the library's models
    score as it plays (a :class:`~torchrl_bpr.BeliefTransform` that only observes: the policy
    does not read its belief)."""

    def __init__(self, policies, likelihood, *, index):
        super().__init__(policies, index=index)
        self.likelihood = likelihood

    def make_transform(self) -> BeliefTransform:
        return BeliefTransform(self.likelihood)


def own_task_log_likelihoods(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                             seed: int = 0, sources: Sequence[int] | None = None) -> dict:
    """Each source policy j on its own task j, ``episodes`` episodes, its transitions scored by
    every model of the library (the per-step ``log P_i`` the belief would use).

    Returns ``{"log_likelihood": [s, episodes, n], "returns": [s, episodes]}`` for the
    ``s`` sources (default all): entry ``[j, e, i]`` is the mean per-step log-likelihood
    (nats per transition) of episode e of source j under model i. One env per episode (env
    ``e`` of source j seeded ``derive_seed(seed, "own-likelihood", j) + e``). Source tasks
    only.
    """
    sources = list(range(len(library))) if sources is None else [int(j) for j in sources]
    if int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes}")
    if not sources or any(not 0 <= j < len(library) for j in sources):
        raise ValueError(f"sources must be library indices in [0, {len(library)}), got "
                         f"{sources}")
    out = torch.zeros(len(sources), int(episodes), len(library), dtype=torch.float64)
    returns = torch.zeros(len(sources), int(episodes), dtype=torch.float64)
    for s, j in enumerate(sources):
        seed_j = derive_seed(seed, "own-likelihood", j)
        env = make_batched_env(domain, [dict(library.tasks[j].params)] * int(episodes),
                               seed=seed_j)
        selector = _ScoredFixedSelector(library.policies, library.likelihood(), index=j)
        with contextlib.closing(play_episodes(env, selector, 1, seed=seed_j,
                                              record_log_likelihood=True)) as loop:
            for finished in loop:
                for e in finished:
                    out[s, e.env] = e.log_likelihood.mean(0)
                    returns[s, e.env] = e.ret
    return {"log_likelihood": out, "returns": returns}


def likelihood_detector(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                        seed: int = 0, quantile: float = 0.05,
                        margin_fraction: float = LIKELIHOOD_MARGIN_FRACTION,
                        window: int = DEFAULT_WINDOW, burn_in: int = 1
                        ) -> LikelihoodNoveltyDetector:
    """:meth:`LikelihoodNoveltyDetector.from_source_log_likelihoods` of the library's sources:
    each source policy in its own task, ``episodes`` episodes
    (:func:`own_task_log_likelihoods`). Source tasks only."""
    own = own_task_log_likelihoods(domain, library, episodes=episodes, seed=seed)
    n = len(library)
    statistic = torch.stack([own["log_likelihood"][j, :, j] for j in range(n)])
    table = own["log_likelihood"].mean(1)
    detector = LikelihoodNoveltyDetector.from_source_log_likelihoods(
        statistic, table, quantile=quantile, margin_fraction=margin_fraction, window=window,
        burn_in=burn_in)
    detector.derivation.update(likelihood_episodes=int(episodes),
                               log_likelihood_table=table.tolist())
    return detector


class LikelihoodNoveltyDetector:
    """Flags a task as new when the settled source's model explains its transitions clearly
    worse than it explains the source's own task.

    The observation model's evidence beside the return test (module docstring, "The likelihood
    test"): per episode, the mean per-step log-likelihood ``l_e`` (nats per transition) of its
    transitions under the model of the source the belief settled on, ``j_e``
    (:func:`episode_log_likelihood`, the numbers the belief's update used). After ``burn_in``
    episodes of a reuse phase, the mean of the last ``window`` of them is compared with the
    mean of their sources' bounds ``low[j] - margin``.

    Args:
        low: ``[n]`` per source j, the q-quantile of the statistic over windows of its own-task
            episodes (:meth:`from_source_log_likelihoods`).

    Keyword Args:
        margin: nats per transition below ``low`` that still count as known (the floor for
            deterministic sources, whose own-task statistic has no spread).
        window: k, episodes averaged per decision.
        burn_in: the first episodes of each reuse phase, not tested (the belief settles in them).
        derivation: how ``low`` and ``margin`` were set (recorded in ``results.json``).

    ``window_mean`` is the mean *return* of the tested window (the learning phase's bar starts
    from it); the test itself is on ``window_log_likelihood`` and ``threshold`` (nats per
    transition).

    Examples:
        >>> d = LikelihoodNoveltyDetector([1.0, 30.0], margin=2.0, window=2, burn_in=1)
        >>> d.bounds.tolist()
        [-1.0, 28.0]
        >>> [d.update(-50.0, source=0, log_likelihood=x) for x in (-90.0, 0.5, -0.5, -4.0)]
        [False, False, False, True]
        >>> d.window_log_likelihood, d.threshold
        (-2.25, -1.0)
        >>> d = LikelihoodNoveltyDetector.from_source_log_likelihoods(
        ...     [[1.0, 1.0, 1.0], [3.0, 3.0, 3.0]], [[1.0, -39.0], [-97.0, 3.0]], window=2)
        >>> d.low.tolist(), d.margin  # deterministic sources: half the nearest gap, 40
        ([1.0, 3.0], 20.0)
    """

    kind = "likelihood"

    def __init__(self, low, *, margin: float, window: int = DEFAULT_WINDOW, burn_in: int = 1,
                 derivation: dict | None = None):
        low = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
        if low.numel() == 0 or not torch.isfinite(low).all():
            raise ValueError(f"low must be [n] finite numbers with n >= 1, got {low.tolist()}")
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {margin}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if int(burn_in) != burn_in or burn_in < 0:
            raise ValueError(f"burn_in must be a non-negative integer, got {burn_in}")
        self.low, self.margin = low, float(margin)
        self.window, self.burn_in = int(window), int(burn_in)
        self.derivation = dict(derivation or {})
        self.returns: list[float] = []
        self.sources: list[int] = []
        self.log_likelihoods: list[float] = []

    @staticmethod
    def window_statistics(statistic: torch.Tensor, window: int) -> torch.Tensor:
        """``[n, E - window + 1]``: the means of ``window`` consecutive own-task episodes (the
        test's statistic as the sources' own tasks give it)."""
        return statistic.unfold(-1, int(window), 1).mean(-1)

    @classmethod
    def from_source_log_likelihoods(cls, own_log_likelihoods, table=None, *,
                                    quantile: float = 0.05,
                                    margin_fraction: float = LIKELIHOOD_MARGIN_FRACTION,
                                    window: int = DEFAULT_WINDOW, burn_in: int = 1
                                    ) -> LikelihoodNoveltyDetector:
        """The detector of the library's own data (module docstring, "The likelihood test").

        Args:
            own_log_likelihoods: ``[n, E]`` per source j, the mean per-step log-likelihood under
                model j of each of E episodes of policy j in its own task j (E >= ``window``).
            table: ``[n, n]`` entry ``[j, i]``: the mean of that statistic over the same
                episodes of source j under model i (its diagonal is ``own``'s mean); sets the
                margin. ``None`` (or one source): no margin.

        Keyword Args:
            quantile: q: ``low[j]`` is the q-quantile of source j's window means.
            margin_fraction: ``margin = margin_fraction * min_j gap_j``, ``gap_j`` how far
                source j's own episodes fall under the best model of another source
                (``table[j, j] - max_{i != j} table[j, i]``).

        Why the nearest other source: a known task moved to its nearest known neighbour costs
        its statistic ``gap_j``, the least drop that marks another task; the bound lies
        halfway down the smallest such drop (:data:`LIKELIHOOD_MARGIN_FRACTION`), so a target
        that the settled model explains closer to its own level than to a neighbour's is one
        the library knows. The table's full range would be set by the farthest pair of
        sources, whose models differ by 10^5 nats a step on CartPole.
        """
        own = torch.as_tensor(own_log_likelihoods, dtype=torch.float64)
        if own.ndim != 2 or own.shape[1] < max(2, int(window)):
            raise ValueError(f"own_log_likelihoods must be [n_sources, episodes >= max(2, "
                             f"window={window})], got {tuple(own.shape)}")
        n = own.shape[0]
        if not torch.isfinite(own).all():
            raise ValueError("own_log_likelihoods must be finite")
        if not 0.0 < quantile < 0.5:
            raise ValueError(f"quantile must be in (0, 0.5), got {quantile}")
        if not (math.isfinite(margin_fraction) and margin_fraction >= 0):
            raise ValueError(f"margin_fraction must be a finite number >= 0, got "
                             f"{margin_fraction}")
        gaps = None
        if table is not None:
            table = torch.as_tensor(table, dtype=torch.float64)
            if table.shape != (n, n) or not torch.isfinite(table).all():
                raise ValueError(f"table must be [{n}, {n}] finite numbers (source task x "
                                 f"model), got {tuple(table.shape)}")
            if n > 1:
                others = table.masked_fill(torch.eye(n, dtype=torch.bool), -math.inf)
                gaps = table.diagonal() - others.max(-1).values
        margin = 0.0 if gaps is None else max(0.0, margin_fraction * float(gaps.min()))
        windows = cls.window_statistics(own, window)
        low = windows.quantile(quantile, dim=-1)
        derivation = {
            "quantile": float(quantile), "margin_fraction": float(margin_fraction),
            "source_episodes": int(own.shape[1]), "own_mean": own.mean(-1).tolist(),
            "own_std": own.std(-1, unbiased=False).tolist(),
            "nearest_gaps": None if gaps is None else gaps.tolist(),
            "how": (f"bound = q{quantile:g} of the means of {int(window)} consecutive own-task "
                    "episodes of each source (mean per-step log-likelihood under its own model, "
                    f"nats per transition) - margin; margin = {margin_fraction:g} x the least "
                    "drop of a source's own episodes under another source's best model; "
                    "source data only"),
        }
        return cls(low, margin=margin, window=window, burn_in=burn_in, derivation=derivation)

    @property
    def num_sources(self) -> int:
        return self.low.numel()

    @property
    def bounds(self) -> torch.Tensor:
        """``[n]`` per source: ``low - margin`` (nats per transition)."""
        return self.low - self.margin

    def add_source(self, log_likelihoods) -> None:
        """A new library entry's own-task statistic (``[E]``: its policy in its task, under its
        model), its bound the q-quantile of its window means (``derivation["quantile"]``, or
        the lowest window mean without one) less the margin."""
        x = torch.as_tensor(log_likelihoods, dtype=torch.float64).reshape(-1)
        if x.numel() < self.window or not torch.isfinite(x).all():
            raise ValueError(f"log_likelihoods must be at least window={self.window} finite "
                             f"numbers, got {log_likelihoods}")
        windows = self.window_statistics(x[None], self.window)[0]
        q = self.derivation.get("quantile")
        low = windows.min() if q is None else windows.quantile(q)
        self.low = torch.cat([self.low, low[None]])

    def reset(self) -> None:
        """Forget the episodes (a new reuse phase; its first ``burn_in`` are skipped again)."""
        self.returns, self.sources, self.log_likelihoods = [], [], []

    def _tested(self) -> tuple[list[float], list[int], list[float]]:
        b, k = self.burn_in, self.window
        return (self.returns[b:][-k:], self.sources[b:][-k:], self.log_likelihoods[b:][-k:])

    @property
    def window_mean(self) -> float | None:
        """Mean return of the last ``window`` episodes after the burn-in (``None`` before)."""
        r, _, _ = self._tested()
        return None if len(r) < self.window else sum(r) / self.window

    @property
    def window_log_likelihood(self) -> float | None:
        """Mean of the tested window's per-episode log-likelihoods (``None`` before k)."""
        _, _, x = self._tested()
        return None if len(x) < self.window else sum(x) / self.window

    @property
    def threshold(self) -> float:
        """The bound of the current window (the mean of its sources' bounds, nats per
        transition); before the first decision, the lowest source bound."""
        _, s, _ = self._tested()
        bounds = self.bounds
        if len(s) < self.window:
            return float(bounds.min())
        return float(bounds[torch.tensor(s)].mean())

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode (its return, settled source and mean per-step log-likelihood
        under that source's model); ``True`` when the window's log-likelihood after the burn-in
        is below its sources' mean bound."""
        if source is None or not 0 <= int(source) < self.num_sources:
            raise ValueError(f"source must be a library index in [0, {self.num_sources}), "
                             f"got {source!r}")
        if log_likelihood is None or not math.isfinite(log_likelihood):
            raise ValueError("the likelihood test needs the episode's mean log-likelihood under "
                             f"its settled source's model, got {log_likelihood!r}")
        self.returns.append(float(episode_return))
        self.sources.append(int(source))
        self.log_likelihoods.append(float(log_likelihood))
        x = self.window_log_likelihood
        return x is not None and x < self.threshold

    def reason(self) -> str:
        """Why the last decision was novel, in words."""
        return (f"mean log-likelihood {self.window_log_likelihood:.2f} nats per transition of "
                f"the last episodes < bound {self.threshold:.2f}")

    def record(self) -> dict:
        """The bounds and how they were set (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "margin": self.margin, "low": self.low.tolist(), "bounds": self.bounds.tolist(),
                **self.derivation}
