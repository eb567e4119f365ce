"""BPR with the episodic return as the observation signal (the paper's appendix, "BPR").

Observation model: ``P(U | tau, pi) = N(U; mu_U[tau, pi], eps_U^2)``, with ``mu_U[tau, pi]`` the
mean (discounted) return of source policy pi on source task tau over 100 episodes (the paper;
:func:`torchrl_bpr.experiments.performance_model` estimates it) and eps_U chosen by hand. After each
episode, played with policy pi_t and returning U_t, the belief over the source tasks is

    beta_t(tau) = N(U_t; mu_U[tau, pi_t], eps_U^2) beta_{t-1}(tau) / normaliser     (paper Eq. 1)

and the next episode's policy comes from the belief. The default, ``selection="expected_return"``,
is BPR's performance-model rule (paper Eq. 2): ``argmax_pi sum_tau beta(tau) mu_U[tau, pi]``.
It needs nothing beyond the table the observation model already is; with the uniform prior of
the first episode it plays the policy that is best on average over the sources, where
``argmax`` of a uniform belief would play an arbitrary index. ``"probability_of_improvement"``
is BPR-PI (Rosman et al. 2016) and ``"argmax"`` plays the policy of the most probable source.

Choice of eps_U (``TaskFamily.eps_u``). Only its size relative to the gaps between the mu_U
entries of one policy matters. Too small, and one return that a near (not identical) target
shifts away from its source's mu_U hands the belief to whichever source's mu_U happens to be
closest, with near-certainty; too large, and one episode tells nothing. The built-in families'
values (:mod:`torchrl_bpr.presets`) are about the return a near target moves a good source
policy by, about 5-10% of the range of a domain's returns, in the units of the discounted
return BPR sees.

``eps_u="auto"`` in the harness takes 10% of the spread of the estimated mu_U table instead.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> p = TensorDictModule(lambda o: o, ["observation"], ["action"])
    >>> mu = torch.tensor([[-10.0, -100.0], [-100.0, -10.0]])   # [task, policy]
    >>> bpr = BPRSelector([p, p], mu, eps_u=10.0, tie_break="first")
    >>> bpr.reset([1]); bpr.begin_episode(torch.tensor([True]))  # uniform belief: a tie
    >>> bpr.end_episode(torch.tensor([True]), torch.tensor([-100.0]))  # policy 0 did badly
    >>> bpr.belief.argmax(-1), bpr.index   # the belief is now on task 1
    (tensor([1]), tensor([0]))
    >>> bpr.begin_episode(torch.tensor([True])); bpr.index
    tensor([1])
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from ..presets import get_family
from ..reuse_selector import EpisodicSelector
from ..rollout import evaluate_policies

__all__ = ["BPRSelector", "auto_eps_u", "default_eps_u", "performance_model"]

Selection = Literal["expected_return", "probability_of_improvement", "argmax"]


def auto_eps_u(performance: torch.Tensor, fraction: float = 0.1) -> float:
    """``fraction`` of the spread of the mu_U table (at least 1e-3): for domains without a default.

    Examples:
        >>> import torch
        >>> auto_eps_u(torch.tensor([[0.0, -50.0], [-100.0, 0.0]]))
        10.0
    """
    spread = float(performance.max() - performance.min())
    return max(fraction * spread, 1e-3)


def default_eps_u(domain, performance: torch.Tensor | None = None) -> float:
    """The family's ``eps_u`` (``domain``: a name, ``"module:ATTR"`` or a
    :class:`~torchrl_bpr.presets.TaskFamily`), else :func:`auto_eps_u` of ``performance``.

    Examples:
        >>> default_eps_u("cartpole")
        10.0
    """
    eps_u = None if domain is None else get_family(domain).eps_u
    if eps_u is not None:
        return float(eps_u)
    if performance is None:
        raise ValueError(f"no eps_U for domain {domain!r}; pass eps_u or a performance table")
    return auto_eps_u(performance)


class BPRSelector(EpisodicSelector):
    """BPR over the source tasks with a Gaussian episodic-return observation model.

    Args:
        policies: the source policies (a :class:`~torchrl_bpr.PolicyLibrary` or modules).
        performance: ``[n_tasks, n_policies]`` mean return ``mu_U[tau, pi]`` of policy pi on
            source task tau (the performance model, which is also the observation model's mean).

    Keyword Args:
        eps_u: the observation model's standard deviation eps_U (``TaskFamily.eps_u``).
        selection: ``"expected_return"`` (default, paper Eq. 2), ``"probability_of_improvement"``
            (BPR-PI) or ``"argmax"`` (policy j of the most probable task j; needs
            ``n_tasks == n_policies``).
        prior: ``[n_tasks]`` initial belief (default uniform, as the paper).
        tie_break: ``"random"`` or ``"first"`` for exact ties between policies.

    The belief is kept in log space (float64): eps_U far below the return gaps makes the
    likelihoods of the wrong tasks underflow, never the normalised posterior.
    """

    name = "bpr"

    def __init__(
        self,
        policies,
        performance: torch.Tensor,
        *,
        eps_u: float,
        selection: Selection = "expected_return",
        prior: torch.Tensor | None = None,
        tie_break: str = "random",
        **keys,
    ):
        super().__init__(policies, tie_break=tie_break, **keys)
        performance = torch.as_tensor(performance, dtype=torch.float64)
        if performance.ndim != 2 or performance.shape[1] != self.num_policies:
            raise ValueError(
                f"performance must be [n_tasks, n_policies={self.num_policies}], got "
                f"{tuple(performance.shape)}"
            )
        if not torch.isfinite(performance).all():
            raise ValueError("the performance table has NaN or inf entries")
        if not eps_u > 0:
            raise ValueError(f"eps_u must be positive, got {eps_u}")
        if selection not in ("expected_return", "probability_of_improvement", "argmax"):
            raise ValueError(
                "selection must be 'expected_return', 'probability_of_improvement' or 'argmax', "
                f"got {selection!r}"
            )
        n_tasks = performance.shape[0]
        if selection == "argmax" and n_tasks != self.num_policies:
            raise ValueError("selection='argmax' needs one policy per source task")
        if prior is None:
            prior = torch.full((n_tasks,), 1.0 / n_tasks, dtype=torch.float64)
        prior = torch.as_tensor(prior, dtype=torch.float64)
        if prior.shape != (n_tasks,) or (prior < 0).any() or not prior.sum() > 0:
            raise ValueError(f"prior must be {n_tasks} non-negative numbers with a positive sum")
        self.register_buffer("performance", performance)
        self.register_buffer("log_prior", (prior / prior.sum()).log())
        self.register_buffer("log_belief", torch.empty(0, n_tasks, dtype=torch.float64),
                             persistent=False)
        self.eps_u = float(eps_u)
        self.selection = selection

    @property
    def num_tasks(self) -> int:
        return self.performance.shape[0]

    @property
    def belief(self) -> torch.Tensor:
        """``[*B, n_tasks]`` current belief over the source tasks."""
        return self.log_belief.exp()

    def _reset_state(self) -> None:
        self.log_belief = self.log_prior.expand(*self.batch_size, self.num_tasks).clone()

    def observation_log_likelihood(self, used: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
        """``log N(U; mu_U[tau, pi], eps_U^2)`` for every task tau: ``[m, n_tasks]``."""
        mu = self.performance[:, used].mT  # [m, n_tasks]
        z = (returns.unsqueeze(-1) - mu) / self.eps_u
        return -0.5 * z * z - math.log(self.eps_u) - 0.5 * math.log(2 * math.pi)

    def update(self, mask, used, returns) -> None:
        logits = self.log_belief[mask] + self.observation_log_likelihood(used, returns)
        self.log_belief[mask] = torch.log_softmax(logits, dim=-1)

    def scores(self, belief: torch.Tensor) -> torch.Tensor:
        """``[m, n_policies]`` what the selection rule maximises, from ``[m, n_tasks]`` beliefs."""
        expected = belief @ self.performance  # sum_tau beta(tau) mu_U[tau, pi]
        if self.selection == "expected_return":
            return expected
        if self.selection == "argmax":
            return belief
        # BPR-PI: the probability that pi beats the best expected return U+ under the belief.
        best = expected.amax(-1, keepdim=True)  # [m, 1]
        z = (best.unsqueeze(-1) - self.performance.unsqueeze(0)) / self.eps_u  # [m, n_tasks, n_pol]
        improve = 0.5 * torch.erfc(z / math.sqrt(2.0))
        return (belief.unsqueeze(-1) * improve).sum(-2)

    def choose(self, mask: torch.Tensor) -> torch.Tensor:
        return self._argmax(self.scores(self.log_belief[mask].exp()))


def performance_model(
    domain: str, library, *, episodes: int = 100, gamma: float = 0.99, seed: int = 0,
    max_batch: int = 256, compact: bool | None = None,
) -> dict:
    """BPR's table: the discounted return of every source policy on every source task.

    Returns ``{"mean": [n_tasks, n_policies], "std": [...], "undiscounted_mean": [...],
    "undiscounted_std": [...], "returns": [n_tasks, n_policies, episodes]}`` (``returns``: the
    undiscounted return of every episode) over ``episodes`` episodes per pair (paper: 100). The
    source tasks are ``library.tasks[i].params``. The continual agent's performance novelty test
    reads its diagonal (:meth:`~torchrl_bpr.continual.PerformanceNoveltyDetector.from_source_returns`).
    """
    tasks = [dict(t.params) for t in library.tasks]
    out = evaluate_policies(domain, tasks, library, episodes=episodes, gamma=gamma, seed=seed,
                            max_batch=max_batch, compact=compact)
    d, u = out["discounted"], out["returns"]
    return {"mean": d.mean(-1), "std": d.std(-1, unbiased=False),
            "undiscounted_mean": u.mean(-1), "undiscounted_std": u.std(-1, unbiased=False),
            "returns": u, "episodes": episodes}
