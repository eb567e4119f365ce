"""OPS-DRL: optimal policy selection as a UCB1 bandit over the source policies (Algorithm 3).

Each episode plays

    j = argmax_j  W_j + sqrt(2 ln(sum_j' V_j' + 1) / (V_j + 1))

with W_j the mean discounted return of policy j on this target and V_j its use count, both
starting at zero (the paper's fair-comparison change: the original OPS first plays every
source policy once), then updates W_j and V_j as PR-DRL does. Exact ties (every arm in the
first episode) are broken at random by default; see
:func:`~torchrl_bpr.reuse_selector.argmax_with_ties`.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> p = TensorDictModule(lambda o: o, ["observation"], ["action"])
    >>> sel = OPSDRLSelector([p, p], tie_break="first")
    >>> sel.reset([1]); sel.begin_episode(torch.tensor([True])); sel.index   # all tie: first
    tensor([0])
    >>> sel.end_episode(torch.tensor([True]), torch.tensor([-5.0]))
    >>> sel.upper_bounds()       # -5 + sqrt(2 ln 2 / 2), 0 + sqrt(2 ln 2 / 1)
    tensor([[-4.1674,  1.1774]], dtype=torch.float64)
"""

from __future__ import annotations

import torch

from ..reuse_selector import EpisodicSelector
from .pr_drl import running_mean_update

__all__ = ["OPSDRLSelector"]


class OPSDRLSelector(EpisodicSelector):
    """UCB1 over reuse gains with zero initial gains.

    Args:
        policies: the source policies (a :class:`~torchrl_bpr.PolicyLibrary` or modules).

    Keyword Args:
        exploration: the factor under the square root (UCB1: 2).
        initial_gain: W_j before policy j is used (the paper: 0).
        tie_break: ``"random"`` (default) or ``"first"``.

    State per env: ``gains`` W ``[*B, n]`` and ``counts`` V ``[*B, n]``.
    """

    name = "ops_drl"

    def __init__(self, policies, *, exploration: float = 2.0, initial_gain: float = 0.0, **kwargs):
        super().__init__(policies, **kwargs)
        self.exploration = float(exploration)
        self.initial_gain = float(initial_gain)
        n = self.num_policies
        self.register_buffer("gains", torch.empty(0, n, dtype=torch.float64), persistent=False)
        self.register_buffer("counts", torch.empty(0, n, dtype=torch.long), persistent=False)

    def _reset_state(self) -> None:
        shape = (*self.batch_size, self.num_policies)
        self.gains = torch.full(shape, self.initial_gain, dtype=torch.float64)
        self.counts = torch.zeros(shape, dtype=torch.long)

    def upper_bounds(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``W_j + sqrt(c ln(sum V + 1) / (V_j + 1))`` of the envs in ``mask``: ``[m, n]``."""
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool)
        w, v = self.gains[mask], self.counts[mask].to(torch.float64)
        total = v.sum(-1, keepdim=True)
        return w + torch.sqrt(self.exploration * torch.log(total + 1) / (v + 1))

    def choose(self, mask: torch.Tensor) -> torch.Tensor:
        return self._argmax(self.upper_bounds(mask))

    def update(self, mask, used, returns) -> None:
        gains, counts = self.gains[mask], self.counts[mask]
        running_mean_update(gains, counts, used, returns)
        self.gains[mask], self.counts[mask] = gains, counts
