"""The GP's score of an observed y: the predictive variance from ``k^T K^-1 k``, the log-density
of y under it (Gaussian, or Student's t with ``df``) and the largest error of that log-density
when the variance is known only to lie in an interval (the fast modes of
:class:`~torchrl_bpr.likelihoods.gp.GPTransitionLikelihood`)."""

from __future__ import annotations

import math

import torch

_LOG_2PI = math.log(2 * math.pi)
_EPS = torch.finfo(torch.float64).eps


def _variance(g: dict, quad: torch.Tensor) -> torch.Tensor:
    """Predictive variance of y from k^T K^-1 k: ``[g, M, h]``."""
    return ((g["outputscale"] - quad).clamp_min(0) + g["noise"]).transpose(1, 2)


def _ll_bound(g: dict, res2, quad, half, df: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-likelihoods and their error bounds ``[g, M]`` from quad and its error bound."""
    # The variances at quad, quad + half and quad - half in one tensor [3, g, M, h].
    t = g["outputscale"] - torch.stack([quad, quad + half, quad - half])
    var, lo, hi = (t.clamp_min_(0) + g["noise"]).transpose(-1, -2)
    return _gaussian_ll(res2, var, df), _ll_error_bound(res2, var, lo, hi, df)


def _gaussian_ll(res2: torch.Tensor, var: torch.Tensor, df: float | None = None
                 ) -> torch.Tensor:
    """sum_d log N(r_d; 0, var_d) from squared residuals ``[g, M, d_y]`` and ``[g, M, h]``; with
    ``df``, Student's t of squared scale var_d instead."""
    if df is None:
        return -0.5 * (_LOG_2PI + var.log() + res2 / var).sum(-1)
    const = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(math.pi * df)
    # Broadcast to [g, M, d_y] before the sum, so a variance shared by the outputs counts once
    # per output.
    return (const - 0.5 * var.log() - 0.5 * (df + 1) * torch.log1p(res2 / (df * var))).sum(-1)


def _ll_error_bound(res2, var, var_lo, var_hi, df: float | None = None) -> torch.Tensor:
    """The largest |log N(r; 0, v) - log N(r; 0, var)| over v in [var_lo, var_hi]: ``[g, M]``.

    Per hyperparameter set, f(v) = -(c log v + E / v) / 2 (E the summed squared residuals of the c
    outputs sharing v) rises up to v = E / c and falls after, so its extremes on the interval are
    at the clamped peak and at an end. With ``df`` (Student's t), each output's term
    -(log v + (df + 1) log(1 + r^2 / (df v))) / 2 rises up to v = r^2 and falls after; the bound
    is the sum of the outputs' bounds.
    """
    if df is not None:
        peak = torch.minimum(torch.maximum(res2, var_lo), var_hi)
        v = torch.stack(torch.broadcast_tensors(var, peak, var_lo, var_hi))
        at, top, f_lo, f_hi = -0.5 * (v.log() + (df + 1) * torch.log1p(res2 / (df * v)))
        return torch.maximum(top - at, at - torch.minimum(f_lo, f_hi)).sum(-1)
    h = var.shape[-1]
    E = res2.sum(-1, keepdim=True) if h == 1 else res2
    c = res2.shape[-1] if h == 1 else 1

    peak = torch.minimum(torch.maximum(E / c, var_lo), var_hi)
    v = torch.stack([var, peak, var_lo, var_hi])
    at, top, f_lo, f_hi = -0.5 * (c * v.log() + E / v)
    return torch.maximum(top - at, at - torch.minimum(f_lo, f_hi)).sum(-1)
