"""The performance test: novel when the reused source policy does clearly worse than at home.

The performance test (:class:`PerformanceNoveltyDetector`, ``novelty="performance"``, the
default), in the spirit of BPR+ (Hernandez-Leal et al. 2016): a reused policy on a task it knows
should do about as well as at home, where the library measured it. For source j let ``m_j`` and
``s_j`` be the mean and standard deviation of policy j's undiscounted return in its own task j
(the diagonal of BPR's performance model, :func:`torchrl_bpr.experiments.performance_model`,
``novelty_episodes`` episodes per pair), ``j_e`` the source the belief settled on in episode e
(its argmax at the episode's last step, :func:`~torchrl_bpr.continual.settled_source`) and
``U_e`` the episode's return. The first ``burn_in`` (b = 1) episodes of each reuse phase are not
tested: the belief settles in them, and a near target's first episode can be poor. After them, a
learning phase starts when::

    (1/k) sum_{e in last k} U_e  <  (1/k) sum_{e in last k} [ m_{j_e} - z * sigma_{j_e} ],
    sigma_j = sqrt(s_j^2 + c^2),

with, from the source tasks only (no target return enters):

- ``c = novelty_spread * (max - min of the [n, n] table of mean returns of every source policy
  in every source task)`` (``novelty_spread`` = 0.1: BPR's ``auto_eps_u``): how far returns move
  when the task changes, so that the bound stays below ``m_j`` where the env is deterministic
  and ``s_j = 0`` (nav2d);
- ``z = max(-Q_q({(U - m_j) / sigma_j : U an own-task episode of source j, all j}),
  Phi^{-1}(1 - q))``, ``q = novelty_quantile`` = 0.05: at most a share q of the sources' own
  episodes lies below its bound, and never fewer standard deviations than a Gaussian's q-point.

A learned entry gets its ``m`` and ``s`` from ``novelty_episodes`` episodes of its policy in its
task. ``PerformanceNoveltyDetector.record()`` (``results.json``'s ``novelty``) holds the bounds,
z, c and how they were set.
"""

from __future__ import annotations

import math

import torch

from ..baselines.bpr import auto_eps_u, performance_model
from ..library import PolicyLibrary
from .threshold import DEFAULT_WINDOW, NoveltyDetector


def gaussian_quantile(quantile: float) -> float:
    """``Phi^{-1}(1 - quantile)``, the standard normal's upper ``quantile`` point (1.645 for 5%).

    Examples:
        >>> round(gaussian_quantile(0.05), 3)
        1.645
    """
    if not 0.0 < quantile < 0.5:
        raise ValueError(f"quantile must be in (0, 0.5), got {quantile}")
    return math.sqrt(2.0) * float(torch.special.erfinv(torch.tensor(1.0 - 2.0 * quantile,
                                                                     dtype=torch.float64)))


def performance_detector(domain: str, library: PolicyLibrary, *, episodes: int = 20,
                         seed: int = 0, gamma: float = 0.99, quantile: float = 0.05,
                         spread_fraction: float = 0.1, window: int = DEFAULT_WINDOW,
                         burn_in: int = 1) -> PerformanceNoveltyDetector:
    """:meth:`PerformanceNoveltyDetector.from_source_returns` of the library's sources: BPR's
    performance model (:func:`torchrl_bpr.experiments.performance_model`, ``episodes`` per source
    task and policy), its undiscounted returns' diagonal and mean table. Source tasks only."""
    perf = performance_model(domain, library, episodes=episodes, gamma=gamma, seed=seed)
    own = torch.stack([perf["returns"][j, j] for j in range(len(library))])
    detector = PerformanceNoveltyDetector.from_source_returns(
        own, perf["undiscounted_mean"], quantile=quantile, spread_fraction=spread_fraction,
        window=window, burn_in=burn_in)
    detector.derivation.update(performance_episodes=int(episodes),
                               performance_table=perf["undiscounted_mean"].tolist())
    return detector


class PerformanceNoveltyDetector:
    """Flags a task as new when the reused source policy does clearly worse than at home.

    The test of the module docstring ("The performance test"): after ``burn_in`` episodes of a
    reuse phase, the mean return of the last ``window`` episodes is compared with the mean of
    their settled sources' bounds ``mean[j] - z * sqrt(std[j]^2 + spread^2)``.

    Args:
        mean: ``[n]`` mean undiscounted return of source policy j on its own task j.
        std: ``[n]`` its standard deviation over those episodes.

    Keyword Args:
        z: how many (floored) standard deviations below the mean the bound lies.
        spread: the floor of the spread, in return units (:meth:`from_source_returns`).
        window: k, episodes averaged per decision.
        burn_in: the first episodes of each reuse phase, not tested (the belief settles in them).
        derivation: how ``z`` and ``spread`` were set (recorded in ``results.json``).

    Examples:
        >>> d = PerformanceNoveltyDetector([-60.0, -40.0], [0.0, 0.0], z=2.0, spread=10.0)
        >>> d.bounds.tolist()
        [-80.0, -60.0]
        >>> [d.update(r, source=0) for r in (-500.0, -70.0, -90.0, -95.0)]
        [False, False, False, True]
    """

    kind = "performance"

    def __init__(self, mean, std, *, z: float, spread: float = 0.0,
                 window: int = DEFAULT_WINDOW, burn_in: int = 1,
                 derivation: dict | None = None):
        mean = torch.as_tensor(mean, dtype=torch.float64).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float64).reshape(-1)
        if mean.numel() == 0 or mean.shape != std.shape:
            raise ValueError(f"mean and std must be [n] with n >= 1 and the same n, got "
                             f"{tuple(mean.shape)} and {tuple(std.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()) or (std < 0).any():
            raise ValueError(f"mean and std must be finite, std >= 0: got {mean.tolist()}, "
                             f"{std.tolist()}")
        if not (math.isfinite(z) and z >= 0):
            raise ValueError(f"z must be a finite number >= 0, got {z}")
        if not (math.isfinite(spread) and spread >= 0):
            raise ValueError(f"spread must be a finite number >= 0, got {spread}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window}")
        if int(burn_in) != burn_in or burn_in < 0:
            raise ValueError(f"burn_in must be a non-negative integer, got {burn_in}")
        self.mean, self.std = mean, std
        self.z, self.spread = float(z), float(spread)
        self.window, self.burn_in = int(window), int(burn_in)
        self.derivation = dict(derivation or {})
        self.returns: list[float] = []
        self.sources: list[int] = []

    @classmethod
    def from_source_returns(cls, own_returns, performance, *, quantile: float = 0.05,
                            spread_fraction: float = 0.1, window: int = DEFAULT_WINDOW,
                            burn_in: int = 1) -> PerformanceNoveltyDetector:
        """The detector of the library's own data (module docstring, "The performance test").

        Args:
            own_returns: ``[n, E]`` undiscounted return of source policy j in its own task j,
                E episodes each (the diagonal of BPR's performance model).
            performance: ``[n, n]`` mean undiscounted return of every source policy in every
                source task (BPR's performance model); sets ``spread``.

        Keyword Args:
            quantile: q, the share of own-task episodes allowed below the bound.
            spread_fraction: ``spread = spread_fraction * (max - min of performance)``
                (:func:`~torchrl_bpr.baselines.auto_eps_u`, BPR's eps_U of source data).
        """
        own = torch.as_tensor(own_returns, dtype=torch.float64)
        table = torch.as_tensor(performance, dtype=torch.float64)
        if own.ndim != 2 or own.shape[1] < 2:
            raise ValueError(f"own_returns must be [n_sources, episodes >= 2], got "
                             f"{tuple(own.shape)}")
        n = own.shape[0]
        if table.shape != (n, n):
            raise ValueError(f"performance must be [{n}, {n}] (source task x source policy), "
                             f"got {tuple(table.shape)}")
        if not (torch.isfinite(own).all() and torch.isfinite(table).all()):
            raise ValueError("own_returns and performance must be finite")
        spread = auto_eps_u(table, spread_fraction) if n > 1 else 0.0
        mean, std = own.mean(-1), own.std(-1, unbiased=False)
        scale = (std.square() + spread ** 2).sqrt().clamp_min(1e-12)[:, None]
        standardised = ((own - mean[:, None]) / scale).reshape(-1)
        z_empirical = -float(standardised.quantile(quantile))
        z_gaussian = gaussian_quantile(quantile)
        z = max(z_empirical, z_gaussian)
        derivation = {
            "quantile": float(quantile), "spread_fraction": float(spread_fraction),
            "source_episodes": int(own.shape[1]), "z_empirical": z_empirical,
            "z_gaussian": z_gaussian,
            "z_from": "empirical" if z_empirical >= z_gaussian else "gaussian",
            "how": (f"z = max(-q{quantile:g} of the sources' own-task returns standardised by "
                    "sqrt(std^2 + spread^2), Phi^-1(1 - q)); spread = "
                    f"{spread_fraction:g} x (max - min) of the source performance table; "
                    "source data only"),
        }
        return cls(mean, std, z=z, spread=spread, window=window, burn_in=burn_in,
                   derivation=derivation)

    @property
    def bounds(self) -> torch.Tensor:
        """``[n]`` per source: ``mean - z * sqrt(std^2 + spread^2)``."""
        return self.mean - self.z * (self.std.square() + self.spread ** 2).sqrt()

    def add_source(self, returns) -> None:
        """A new library entry's own-task returns (``[E]``, its policy in its task)."""
        r = torch.as_tensor(returns, dtype=torch.float64).reshape(-1)
        if r.numel() == 0 or not torch.isfinite(r).all():
            raise ValueError(f"returns must be finite numbers, got {returns}")
        self.mean = torch.cat([self.mean, r.mean()[None]])
        self.std = torch.cat([self.std, r.std(unbiased=False)[None]])

    def reset(self) -> None:
        """Forget the returns (a new reuse phase; its first ``burn_in`` are skipped again)."""
        self.returns, self.sources = [], []

    def _tested(self) -> tuple[list[float], list[int]]:
        r, s = self.returns[self.burn_in:], self.sources[self.burn_in:]
        return r[-self.window:], s[-self.window:]

    @property
    def window_mean(self) -> float | None:
        """Mean of the last ``window`` returns after the burn-in (``None`` before)."""
        r, _ = self._tested()
        return None if len(r) < self.window else sum(r) / self.window

    @property
    def threshold(self) -> float:
        """The bound of the current window (the mean of its sources' bounds); before the first
        decision, the lowest source bound (the weakest source, as ``U_min - margin``)."""
        _, s = self._tested()
        bounds = self.bounds
        if len(s) < self.window:
            return float(bounds.min())
        return float(bounds[torch.tensor(s)].mean())

    @property
    def num_sources(self) -> int:
        return self.mean.numel()

    reason = NoveltyDetector.reason

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Record one episode (its return and the source the belief settled on); ``True`` when
        the window mean after the burn-in is below its sources' mean bound (``log_likelihood``
        is not used)."""
        if source is None or not 0 <= int(source) < self.mean.numel():
            raise ValueError(f"source must be a library index in [0, {self.mean.numel()}), "
                             f"got {source!r}")
        self.returns.append(float(episode_return))
        self.sources.append(int(source))
        mean = self.window_mean
        return mean is not None and mean < self.threshold

    def record(self) -> dict:
        """The thresholds and how they were set (JSON-friendly)."""
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "z": self.z, "spread": self.spread, "own_mean": self.mean.tolist(),
                "own_std": self.std.tolist(), "bounds": self.bounds.tolist(),
                **self.derivation}
