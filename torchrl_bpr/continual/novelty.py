"""The novelty tests together: the source an episode settled on, the combined test, and the test a
config asks for, built from the library's sources (:func:`source_detector`).

The combined test (:class:`CombinedNoveltyDetector`, ``novelty="combined"``) starts a learning
phase when either the return test (:mod:`torchrl_bpr.continual.performance`) or the likelihood
test (:mod:`torchrl_bpr.continual.likelihood`) does; its bar and stopping rule are the return
test's. On the sources' own data (``benchmarks/novelty_sources.py``: each source task as the
target of the full library, where a learning phase is a false alarm, and of the library without
that source, where it is a detection) the likelihood test, the return test and their
combination under either rule made no false alarm and detected every left-out source on nav2d
and CartPole, so the rule that detects more, "either", was kept and the return test stays the
default (``docs/results.md`` has the near and far targets).
"""

from __future__ import annotations

import torch

from ..library import PolicyLibrary
from ..trainers._common import derive_seed
from .config import ContinualConfig
from .likelihood import LikelihoodNoveltyDetector, likelihood_detector
from .performance import PerformanceNoveltyDetector, performance_detector
from .threshold import NoveltyDetector


def settled_source(belief: torch.Tensor | None, policy_index: torch.Tensor) -> int:
    """The library entry an episode ended on: the belief's argmax at its last step (``belief``
    ``[L, n]``: the source whose policy the method reuses from then on), or, without a belief,
    the policy it acted with most (``policy_index`` ``[L]``).

    Examples:
        >>> settled_source(torch.tensor([[0.5, 0.5], [0.1, 0.9]]), torch.tensor([0, 1]))
        1
        >>> settled_source(None, torch.tensor([2, 2, 0]))
        2
    """
    if belief is not None and belief.numel():
        return int(belief[-1].argmax())
    return int(torch.as_tensor(policy_index).reshape(-1).mode().values)


class CombinedNoveltyDetector:
    """The return test and the likelihood test together: novel when ``rule="either"`` of them
    says so (or ``"both"``).

    Its ``window_mean`` and ``threshold`` are the return test's (the learning phase's bar and
    stopping rule are in return units).

    Examples:
        >>> p = PerformanceNoveltyDetector([-60.0], [0.0], z=2.0, spread=10.0, burn_in=0)
        >>> l = LikelihoodNoveltyDetector([1.0], margin=2.0, burn_in=0)
        >>> d = CombinedNoveltyDetector(p, l)
        >>> [d.update(-61.0, source=0, log_likelihood=x) for x in (0.0, -8.0)]
        [False, True]
        >>> d.reason()
        'likelihood: mean log-likelihood -4.00 nats per transition of the last episodes < bound -1.00'
    """

    kind = "combined"

    def __init__(self, performance: PerformanceNoveltyDetector,
                 likelihood: LikelihoodNoveltyDetector, *, rule: str = "either"):
        if rule not in ("either", "both"):
            raise ValueError(f"rule must be 'either' or 'both', got {rule!r}")
        if (performance.window, performance.burn_in) != (likelihood.window, likelihood.burn_in):
            raise ValueError("the two tests must share window and burn_in, got "
                             f"{(performance.window, performance.burn_in)} and "
                             f"{(likelihood.window, likelihood.burn_in)}")
        if performance.mean.numel() != likelihood.num_sources:
            raise ValueError(f"the return test knows {performance.mean.numel()} sources, the "
                             f"likelihood test {likelihood.num_sources}")
        self.performance, self.likelihood, self.rule = performance, likelihood, rule
        self.window, self.burn_in = performance.window, performance.burn_in
        self._fired: tuple[bool, bool] = (False, False)

    @property
    def num_sources(self) -> int:
        return self.likelihood.num_sources

    @property
    def window_mean(self) -> float | None:
        return self.performance.window_mean

    @property
    def threshold(self) -> float:
        return self.performance.threshold

    def reset(self) -> None:
        self.performance.reset()
        self.likelihood.reset()
        self._fired = (False, False)

    def update(self, episode_return: float, source: int | None = None,
               log_likelihood: float | None = None) -> bool:
        """Both tests on the episode; the rule of their decisions."""
        self._fired = (self.performance.update(episode_return, source=source),
                       self.likelihood.update(episode_return, source=source,
                                              log_likelihood=log_likelihood))
        return any(self._fired) if self.rule == "either" else all(self._fired)

    def reason(self) -> str:
        parts = [f"{d.kind}: {d.reason()}" for d, fired in
                 zip((self.performance, self.likelihood), self._fired) if fired]
        return "; ".join(parts)

    def record(self) -> dict:
        return {"kind": self.kind, "window": self.window, "burn_in": self.burn_in,
                "rule": self.rule, "performance": self.performance.record(),
                "likelihood": self.likelihood.record()}


Detector = (NoveltyDetector | PerformanceNoveltyDetector | LikelihoodNoveltyDetector
            | CombinedNoveltyDetector)


def source_detector(domain: str, library: PolicyLibrary, config: ContinualConfig) -> Detector:
    """The novelty test of ``config.novelty`` whose bounds come from the library's sources
    (``"performance"``, ``"likelihood"`` or ``"combined"``), with ``config``'s window, burn-in,
    quantile, spread and episodes, seeded by ``derive_seed(config.seed, "novelty")``."""
    seed = derive_seed(config.seed, "novelty")
    if config.novelty not in ("performance", "likelihood", "combined"):
        raise ValueError(f"{config.novelty!r} is not a test of the sources' own data")
    performance = likelihood = None
    if config.novelty in ("performance", "combined"):
        performance = performance_detector(
            domain, library, episodes=config.novelty_episodes, seed=seed, gamma=config.gamma,
            quantile=config.novelty_quantile, spread_fraction=config.novelty_spread,
            window=config.window, burn_in=config.burn_in)
    if config.novelty in ("likelihood", "combined"):
        likelihood = likelihood_detector(
            domain, library, episodes=config.novelty_episodes, seed=seed,
            quantile=config.novelty_quantile, window=config.window, burn_in=config.burn_in)
    if config.novelty == "combined":
        return CombinedNoveltyDetector(performance, likelihood)
    return performance if likelihood is None else likelihood
