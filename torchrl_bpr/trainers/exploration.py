"""The Gaussian exploration of the continuous-action trainers, in fractions of the action range.
"""

from __future__ import annotations

import torch
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule


def action_half_range(action_spec: Bounded) -> float | torch.Tensor:
    """Half-width of a ``Bounded`` action box: a float when all dimensions agree, else a tensor.

    Gaussian noise scales in this package are fractions of it, as in TD3 (Fujimoto et al., 2018,
    https://arxiv.org/abs/1802.09477, whose code multiplies every noise std by ``max_action``).
    """
    half = ((action_spec.space.high - action_spec.space.low) / 2).float()
    return float(half.flatten()[0]) if bool((half == half.flatten()[0]).all()) else half


class GaussianExploration(AdditiveGaussianModule):
    """:class:`~torchrl.modules.AdditiveGaussianModule` with a cheaper step for a ``Bounded``
    action spec: the same noise draw, and the noisy action clamped into the bounds (what
    ``spec.project`` does, without its bounds test first). ``step(frames)`` with a constant sigma
    (``sigma_init == sigma_end``) applies its idempotent update once instead of ``frames`` times.
    Same buffers and state dict as the parent, so checkpoints are interchangeable.
    """

    def _add_noise(self, action: torch.Tensor) -> torch.Tensor:
        spec = None if self._spec is None else self._spec[self.action_key]
        if not isinstance(spec, Bounded):
            return super()._add_noise(action)
        mean = self.mean.expand(action.shape)
        std = self.std.expand(action.shape)
        if not mean.dtype.is_floating_point:
            mean = mean.to(torch.get_default_dtype())
        if not std.dtype.is_floating_point:
            std = std.to(torch.get_default_dtype())
        noise = torch.normal(mean=mean, std=std)
        if noise.device != action.device:
            noise = noise.to(action.device)
        action = action + noise * self.sigma
        low, high = spec.space.low, spec.space.high
        if low.device != action.device:
            low, high = low.to(action.device), high.to(action.device)
        return torch.clamp(action, low.expand_as(action), high.expand_as(action))

    def step(self, frames: int = 1) -> None:
        if frames > 1 and bool(self.sigma_init == self.sigma_end):
            # sigma <- max(sigma_end, sigma - 0) is idempotent: once is the same as `frames` times
            frames = 1
        super().step(frames)


def gaussian_exploration(action_spec: Bounded, sigma: float) -> AdditiveGaussianModule:
    """Constant additive Gaussian noise of std ``sigma * half-range``, projected into the bounds."""
    return GaussianExploration(
        spec=action_spec,
        sigma_init=1.0,
        sigma_end=1.0,  # constant noise, as in TD3
        mean=0.0,
        std=torch.as_tensor(action_half_range(action_spec), dtype=torch.float32)
        .mul(sigma)
        .tolist(),
    )
