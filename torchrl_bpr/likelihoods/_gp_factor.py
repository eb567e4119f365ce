"""A GP task's cache, what its evaluation reads: the scaled inputs, the Cholesky factor of its
kernel matrix and ``K^-1 Y``, and in the fast modes the leading eigenpairs of K with the bounds
of the rest of its spectrum (``GPConfig(variance_rank=...)``) or the float32 factor with the
constants of its error bound (``GPConfig(factor_dtype="float32")``)."""

from __future__ import annotations

import math

import torch

from ._gp_density import _EPS
from ._gp_float32 import _float32_certifies, _float32_constants
from .gp_config import GPConfig

# variance_rank="auto": keep the leading eigenpairs until the rest of the spectrum of K lies within
# this relative spread of its smallest eigenvalue, so that the remaining part of k^T K^-1 k is
# known to within +-AUTO_SPREAD / 2 of its size (and the error bound is mostly tight enough to
# certify); beyond N * AUTO_MAX_RANK_FRACTION leading eigenpairs the fast mode would not be
# faster than the exact triangular solve, and the task stays exact.
AUTO_SPREAD = 0.2
AUTO_MAX_RANK_FRACTION = 0.25
AUTO_RANK_STEP = 64


def _kernel_factor(state: dict, config: GPConfig):
    """``(scale, xs, sq, K, cond, L)`` of a task: its kernel's input scale, its scaled inputs
    ``[h, N, dx]`` and their squared norms, its kernel matrix with the diagonal ``cond``
    added, and the float64 Cholesky factor of that. One computation for the construction
    and for the lazy rebuild of the float64 factor (``_exact_factor``), so that the rebuilt
    factor is the constructed one, bit for bit."""
    x = state["train_x"]
    os_, ls, noise = state["outputscale"], state["lengthscale"], state["noise"]
    h = os_.numel()
    # The kernel's input scale: the lengthscale, per input dimension when standardised.
    scale = ls.reshape(h, 1, 1)
    if "x_scale" in state:
        scale = scale * state["x_scale"].reshape(1, 1, -1)
    xs = x.unsqueeze(0) / scale  # [h, N, dx]
    sq = (xs * xs).sum(-1)  # [h, N]
    d2 = (sq.unsqueeze(-1) + sq.unsqueeze(-2) - 2 * xs @ xs.mT).clamp_min_(0)
    K = os_.reshape(h, 1, 1) * torch.exp(-0.5 * d2)
    cond = noise if config.noise_at == "conditioning" else torch.full_like(noise, config.jitter)
    K.diagonal(dim1=-2, dim2=-1).add_(cond.reshape(h, 1))
    L, info = torch.linalg.cholesky_ex(K)
    if info.any():
        raise ValueError(
            "the GP kernel matrix is not positive definite (duplicate samples with tiny "
            "noise?): raise `noise` or `jitter`"
        )
    return scale, xs, sq, K, cond, L


def _factorise(state: dict, config: GPConfig, target_dim: int) -> dict:
    """The per-task cache: scaled inputs, Cholesky factor of K, K^-1 Y (batch of one), and in
    the fast mode the leading eigenpairs of K with the bounds of the rest of its spectrum."""
    x, y = state["train_x"], state["train_y"]
    os_, noise = state["outputscale"], state["noise"]
    h = os_.numel()
    if "x_scale" in state:
        y = (y - state["y_mean"]) / state["y_std"]
    scale, xs, sq, K, cond, L = _kernel_factor(state, config)
    # alpha = K^-1 Y: one column block per hyperparameter set ([h, N, d_y] if shared by all
    # outputs, else [d_y, N, 1] with each output's own factor).
    rhs = y.unsqueeze(0) if h == 1 else y.mT.unsqueeze(-1)
    alpha = torch.cholesky_solve(rhs, L)
    cache = {
        "xs": xs.unsqueeze(0), "sq": sq.unsqueeze(0).unsqueeze(-2),
        "alpha": alpha[None], "lengthscale": scale[None],
        "outputscale": os_.reshape(1, h, 1), "noise": noise.reshape(1, h, 1),
    }
    if "y_std" in state:
        cache["y_mean"] = state["y_mean"].reshape(1, 1, -1)
        cache["y_std"] = state["y_std"].reshape(1, 1, -1)
        cache["log_y_std"] = state["y_std"].log().sum().reshape(1, 1)
    rank = config.variance_rank
    N = x.shape[0]
    if rank is None or (rank != "auto" and rank >= N):
        return _cache_factor(cache, L, K, cond, config, target_dim)
    # K = U diag(lam) U^T, and k^T K^-1 k = sum_i (u_i^T k)^2 / lam_i. The r leading terms are
    # computed; the rest sum to T / lam' for some lam' in [cond, lam_{r+1}], where
    # T = |k|^2 - sum_top (u_i^T k)^2 (cond lower-bounds every eigenvalue of K + cond I).
    lam, U = torch.linalg.eigh(K)  # ascending, [h, N]
    slack = 16 * N * _EPS * lam[..., -1:]  # eigenvalue error of eigh
    if rank == "auto":
        close = lam <= (1 + AUTO_SPREAD) * cond.reshape(h, 1) + slack
        rank = int(N - close.sum(-1).min())  # the eigenvalues above the spread, worst h
        # Rounded up to a multiple of AUTO_RANK_STEP so that similar tasks share a group
        # (one batched product) instead of one group each.
        rank = min(N, AUTO_RANK_STEP * max(1, math.ceil(rank / AUTO_RANK_STEP)))
        if rank > AUTO_MAX_RANK_FRACTION * N:
            return _cache_factor(cache, L, K, cond, config, target_dim)
    w_lo = 1.0 / (lam[..., N - rank - 1] + slack[..., 0])  # [h]
    w_hi = 1.0 / cond.reshape(h)
    cache["U_top"] = U[..., N - rank:].contiguous()[None]  # [1, h, N, r]
    cache["w_top"] = (1.0 / lam[..., N - rank:]).unsqueeze(-2)[None]  # [1, h, 1, r]
    cache["w_mid"] = (0.5 * (w_lo + w_hi)).reshape(1, h, 1)
    cache["w_half"] = (0.5 * (w_hi - w_lo)).reshape(1, h, 1)
    if config.variance_tolerance is not None:  # the exact recomputation's factor
        if config.factor_dtype == "float32":  # the float32 one tried before it
            return _cache_factor(cache, L, K, cond, config, target_dim)
        cache["L_T"] = L.mT.contiguous()[None]
    return cache


def _cache_factor(cache: dict, L: torch.Tensor, K: torch.Tensor, cond: torch.Tensor,
                  config: GPConfig, target_dim: int) -> dict:
    """Add the factor of the exact variance path to ``cache``: ``L_T`` (float64), or with
    ``factor_dtype="float32"`` ``L32_T`` and the constants of its error bound. Certified,
    the float64 factor of the recomputation is not kept but rebuilt when a transition
    needs it (``_exact_factor``); a task whose float32 bound would not certify its own
    samples keeps ``L_T`` alone."""
    if config.factor_dtype == "float64":
        cache["L_T"] = L.mT.contiguous()[None]
        return cache
    _float32_constants(cache, L, K, cond)
    tolerance = config.variance_tolerance
    if tolerance is not None and not _float32_certifies(
            cache, L, K, cond, target_dim, tolerance, config.df):  # the float64 factor alone
        for name in [k for k in cache if k == "L32_T" or k.startswith("f32_")]:
            del cache[name]
        cache["L_T"] = L.mT.contiguous()[None]
    return cache
