"""PR-DRL: probabilistic policy reuse over the source policies (the paper's Algorithm 2).

Every policy j has a reuse gain W_j (the mean of the discounted returns it obtained on this
target, 0 before its first use) and a use count V_j. Each episode draws the policy from

    p_j = exp(nu W_j) / sum_j' exp(nu W_j')

then updates ``W_j <- (W_j V_j + U) / (V_j + 1)``, ``V_j <- V_j + 1`` for the policy used and
raises the temperature ``nu <- nu + delta_nu`` (paper: nu starts at 0, delta_nu = 0.05), so the
first episode is uniform and the choice grows greedier. As the paper's comparison assumes, the
baseline only reuses source policies; it learns no new one.

The softmax subtracts the largest logit first: ``nu W`` reaches thousands in return units
(nav2d returns are in the hundreds), where a plain ``exp`` overflows.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> p = TensorDictModule(lambda o: o, ["observation"], ["action"])
    >>> sel = PRDRLSelector([p, p, p])
    >>> sel.reset([1], seed=0); sel.probabilities()     # nu = 0: uniform
    tensor([[0.3333, 0.3333, 0.3333]], dtype=torch.float64)
    >>> sel.begin_episode(torch.tensor([True])); j = int(sel.index)
    >>> sel.end_episode(torch.tensor([True]), torch.tensor([20.0]))
    >>> sel.gains[0, j].item(), sel.counts[0, j].item(), sel.temperature.item()
    (20.0, 1, 0.05)
"""

from __future__ import annotations

import torch

from ..reuse_selector import EpisodicSelector

__all__ = ["PRDRLSelector", "running_mean_update", "stable_softmax"]


def stable_softmax(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim after subtracting the max (finite for any finite logits).

    Examples:
        >>> import torch
        >>> stable_softmax(torch.tensor([1000.0, 1000.0, -1000.0]))
        tensor([0.5000, 0.5000, 0.0000])
    """
    shifted = logits - logits.amax(-1, keepdim=True)
    weights = shifted.exp()
    return weights / weights.sum(-1, keepdim=True)


def running_mean_update(
    gains: torch.Tensor, counts: torch.Tensor, used: torch.Tensor, returns: torch.Tensor
) -> None:
    """In place, per row i: ``W[i, used[i]] <- (W V + U_i) / (V + 1)``, ``V[i, used[i]] += 1``.

    The reuse-gain update shared by PR-DRL and OPS-DRL (Algorithms 2 and 3).
    """
    rows = torch.arange(gains.shape[0])
    w, v = gains[rows, used], counts[rows, used].to(gains.dtype)
    gains[rows, used] = (w * v + returns.to(gains.dtype)) / (v + 1)
    counts[rows, used] += 1


class PRDRLSelector(EpisodicSelector):
    """Softmax policy reuse with a rising temperature, over the source policies.

    Args:
        policies: the source policies (a :class:`~torchrl_bpr.PolicyLibrary` or modules).

    Keyword Args:
        initial_temperature: nu at the first episode (paper: 0).
        temperature_increment: delta_nu added after every episode (paper: 0.05).
        initial_gain: W_j before policy j is used (the algorithm: 0).

    State per env: ``gains`` W ``[*B, n]``, ``counts`` V ``[*B, n]``, ``temperature`` nu ``[*B]``.
    """

    name = "pr_drl"

    def __init__(
        self,
        policies,
        *,
        initial_temperature: float = 0.0,
        temperature_increment: float = 0.05,
        initial_gain: float = 0.0,
        **kwargs,
    ):
        kwargs.setdefault("tie_break", "random")
        super().__init__(policies, **kwargs)
        self.initial_temperature = float(initial_temperature)
        self.temperature_increment = float(temperature_increment)
        self.initial_gain = float(initial_gain)
        n = self.num_policies
        self.register_buffer("gains", torch.empty(0, n, dtype=torch.float64), persistent=False)
        self.register_buffer("counts", torch.empty(0, n, dtype=torch.long), persistent=False)
        self.register_buffer("temperature", torch.empty(0, dtype=torch.float64), persistent=False)

    def _reset_state(self) -> None:
        shape = (*self.batch_size, self.num_policies)
        self.gains = torch.full(shape, self.initial_gain, dtype=torch.float64)
        self.counts = torch.zeros(shape, dtype=torch.long)
        self.temperature = torch.full(self.batch_size, self.initial_temperature, dtype=torch.float64)

    def probabilities(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``p_j = softmax(nu W)`` of the envs in ``mask`` (all by default): ``[m, n]``."""
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool)
        return stable_softmax(self.temperature[mask].unsqueeze(-1) * self.gains[mask])

    def choose(self, mask: torch.Tensor) -> torch.Tensor:
        return torch.multinomial(self.probabilities(mask), 1, generator=self.generator).squeeze(-1)

    def update(self, mask, used, returns) -> None:
        gains, counts = self.gains[mask], self.counts[mask]
        running_mean_update(gains, counts, used, returns)
        self.gains[mask], self.counts[mask] = gains, counts
        self.temperature[mask] += self.temperature_increment
