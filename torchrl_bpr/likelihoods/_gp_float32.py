"""The certified float32 factor of the GP's predictive variance
(``GPConfig(factor_dtype="float32")``): ``k^T K^-1 k`` from a float32 Cholesky factor, half the
bytes the exact update reads per step, with a bound on its rounding error (``_quad_float32``
says why it holds), the per-task constants of that bound, and the check that a task's bound
certifies its own samples (else the task keeps the float64 factor alone)."""

from __future__ import annotations

import math

import torch

from ._gp_density import _EPS, _ll_bound, _variance

# factor_dtype="float32": the bound on a variance's float32 rounding error is taken at this many
# standard deviations of its rounding-error model (`_quad_float32`); each transition's bound
# then fails with probability below 5 exp(-FLOAT32_CONFIDENCE^2 / 2), 6e-14, under that model.
FLOAT32_CONFIDENCE = 8.0
_U32 = 2.0**-24  # the unit roundoff of float32
# Random probes per task that bound |K^-1 k| (`_quad_float32`): more probes, a tighter bound and
# N * FLOAT32_PROBES more float64 numbers to read per step.
FLOAT32_PROBES = 64
# Certified, a task keeps the float32 factor if its first bound certifies at least half of this
# many of its own samples (`_float32_certifies`).
AUTO_FLOAT32_SAMPLES = 64


def _chi2_lower(p: int, lam: float) -> float:
    """t with P(chi^2_p <= p t) <= exp(-lam^2 / 2), from the Chernoff bound (t e^(1 - t))^(p / 2)."""
    lo, hi = 1e-300, 1.0
    for _ in range(200):  # bisection on p / 2 (log t + 1 - t) = -lam^2 / 2, increasing in t < 1
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if p / 2 * (math.log(mid) + 1 - mid) < -lam**2 / 2 else (lo, mid)
    return lo


_PROBE_SCALE = math.sqrt(FLOAT32_PROBES * _chi2_lower(FLOAT32_PROBES, FLOAT32_CONFIDENCE))


def _grow(N: int) -> float:
    """The relative growth, O(N u), of a float32 solve's computed intermediates over exact ones."""
    return 1 + 2 * (N + 2) * _U32


def _norm_factor(N: int) -> float:
    """|phi| <= _norm_factor(N) S for the residual phi of a float32 triangular solve of size N
    whose intermediates are at most S (``_quad_float32``)."""
    lam = FLOAT32_CONFIDENCE
    return _U32 * (math.sqrt(N * (N + 5) / 2) + 2 * lam * math.sqrt(N + 2)) * _grow(N)


def _solve_float32(L32_T: torch.Tensor, b: torch.Tensor, forward: bool) -> torch.Tensor:
    """L32^-1 b_i (``forward``) or L32^-T b_i of each row b_i of ``b`` ``[..., M, N]``, as rows:
    solved with the rows as column right-hand sides, which the float32 BLAS does faster than
    the row form (2x at M = 3, 1.2x at M = 16 with N = 2000; the same at M = 1)."""
    A = L32_T.mT if forward else L32_T  # L32 (lower), or L32^T (upper)
    return torch.linalg.solve_triangular(A, b.mT, upper=not forward, left=True).mT


def _quad_float32(g: dict, kx: torch.Tensor, bound: bool = True):
    """k^T K^-1 k from the float32 factor, and a bound on its error: ``(q, half, v)``, q and
    half ``[g, h, M]`` float64, v = L32^-1 k ``[g, h, M, N]`` float32 (``half`` is None
    without ``bound``).

    Why the bound holds. Let L be the float64 factor (the exact mode's, K = L L^T), v = L^-1 k
    the exact solution, w = L^-T v = K^-1 k, and v' the float32 one, d = v' - v. Exactly,

        |v'|^2 - |v|^2 = 2 w^T r + |d|^2,   r = L v' - k = phi + e - E v',

    where e = k32 - k (|e| <= u |k|, u = 2^-24), E = L32 - L (|E| <= u |L| entrywise) and
    phi = L32 v' - k32 is the residual of the float32 substitution itself. The storage
    terms are bounded outright: |w^T e| <= u |w| |k| and |w^T E v'| <= u |w| |L|_F |v|, with
    |L|_F^2 = tr K. Row i of phi is a linear combination of the rounding errors of that
    row's operations, whatever order and blocking the BLAS uses: i - 1 sums and one
    division (or reciprocal and product), each multiplying an intermediate of size at most
    S = 2 os (|k_i| <= os; the row of L left of the diagonal has norm
    sqrt(K_ii - L_ii^2) <= sqrt(os); and |v|^2 = k^T K^-1 k <= k(x, x) = os), and the i - 1
    products, whose coefficients have squares summing to at most os^2; in all, squared
    coefficients summing to at most (i + 2) S^2. Under the model of probabilistic
    rounding-error analysis (Higham & Mary, SIAM J. Sci. Comput. 41(5), 2019: rounding
    errors independent, mean zero, at most u), Hoeffding's inequality bounds the linear
    form w^T phi, and the upper tail of a convex Lipschitz function of independent bounded
    variables (Boucheron, Lugosi & Massart, Concentration Inequalities, 2013, Ch. 6) the
    norm |phi| = |C xi| (xi the rounding errors: at most E|C xi| + 2 lam u |C| <=
    u |C|_F + 2 lam u |C|), each but with probability exp(-lam^2 / 2) (twice that for the
    first):

        |w^T phi| <= lam u |w| sqrt(N + 2) S,
        |phi| <= u (sqrt(N (N + 5) / 2) + 2 lam sqrt(N + 2)) S,

    lam = ``FLOAT32_CONFIDENCE``. Every eigenvalue of K is at least c (the noise or jitter
    on its diagonal), so |d| <= |r| / sqrt(c), and |w| <= |v| / sqrt(c) <= sqrt(os / c);
    tighter, |w| <= |k^T Z| / sqrt(p t) from p = ``FLOAT32_PROBES`` random probes
    Z = K^-1 G (w^T G is |w| times a standard normal p-vector; by the Chernoff bound of
    chi^2_p, below sqrt(p t) |w| but with probability exp(-lam^2 / 2)). The float64 sum
    of squares adds at most N eps64 q. Like that analysis, the bound is first order in u
    (intermediates are taken at their exact values, O(N u) relatively off; that growth is
    included), and it is not a worst-case guarantee: the worst case (N u instead of
    sqrt(N) u per sum, no cancellation between the rows) is ~1e4 times looser than the
    errors observed and would send nearly every transition to the float64 recomputation
    at N = 2000. Measured, the bound exceeds the true error 100x and more (the tests check
    that it holds). ``_w_bound`` tightens |w| with a second solve.
    """
    v = _solve_float32(g["L32_T"], kx.float(), forward=True)
    q = v.double().square().sum(-1)
    if not bound:
        return q, None, v
    k_norm = torch.linalg.vector_norm(kx, dim=-1)
    w = _probe_w(g, kx, k_norm, range(kx.shape[0]))
    return q, _f32_half(g, q, k_norm, w), v


def _probe_w(g: dict, kx: torch.Tensor, k_norm: torch.Tensor, tasks) -> torch.Tensor:
    """w >= |K^-1 k| ``[g, h, M]`` for each transition: from the probes (``_quad_float32``)
    for the ``tasks`` (indices in the group), task by task, so that a task's bound is the
    same whichever others are computed with it; ``f32_w_max`` for the other tasks."""
    w = g["f32_w_max"].expand(k_norm.shape).clone()
    for j in tasks:
        probe = torch.linalg.vector_norm(kx[j] @ g["f32_Z"][j], dim=-1)
        w[j] = torch.minimum(g["f32_w_max"][j], torch.addcmul(
            probe, k_norm[j], g["f32_z_err"][j]) / _PROBE_SCALE)
    return w


def _f32_half(g: dict, q: torch.Tensor, k_norm: torch.Tensor, w: torch.Tensor
              ) -> torch.Tensor:
    """The bound on |q - k^T K^-1 k| of ``_quad_float32`` given w >= |K^-1 k|."""
    N = g["L32_T"].shape[-1]
    d = torch.addcmul(g["f32_d"], k_norm, g["f32_d_k"])
    half = 2 * w * torch.add(g["f32_first"], k_norm, alpha=_U32)
    half = torch.addcmul(half, d, d).add_(q, alpha=1.01 * N * _EPS)
    return half.add_(g["f32_last"])


def _w_bound(g: dict, k_norm: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
    """A bound on |K^-1 k| from w' = L32^-T v' (``w``, float32, ``[g, h, M, N]``), for a
    second, tighter ``_f32_half`` (``w=None``: the smallest it can be, at |w'| = 0).

    With psi = L32^T w' - v' (the back substitution's residual, bounded as phi is, its
    intermediates |v_i| + |L_{>i,i}| |w| <= sqrt(os) + cmax |w|) and E as above,
    w' - w = L^-T (d + psi - E^T w'), so |w| <= |w'| + (|d| + |psi| + u |L|_F |w|) / sqrt(c):
    |w| <= (|w'| + A) / (1 - B) when B < 1 (else the first bound stays).
    """
    d = torch.addcmul(g["f32_d"], k_norm, g["f32_d_k"])
    A = torch.addcmul(g["f32_A"], d, g["f32_c_inv_sqrt"])
    B = g["f32_B"]
    w_norm = 0.0 if w is None else torch.linalg.vector_norm(w.double(), dim=-1) * (
        1 + 2 * w.shape[-1] * _EPS)
    bound = (w_norm + A) / (1 - B).clamp_min(_EPS)
    return torch.minimum(torch.where(B < 1, bound, torch.inf), g["f32_w_max"])


def _float32_constants(cache: dict, L: torch.Tensor, K: torch.Tensor, cond: torch.Tensor
                       ) -> None:
    """Add to a task's ``cache`` its float32 factor ``L32_T`` and the constants of its error
    bound (``_quad_float32``), from its float64 factor ``L`` of ``K`` (``cond`` on the
    diagonal)."""
    h, N = L.shape[0], L.shape[-1]
    cache["L32_T"] = L.mT.float().contiguous()[None]
    # The per-task constants of the error bound (`_quad_float32`), [1, h, 1] each: with
    # os the outputscale and c the diagonal added to K (every eigenvalue of K is at least
    # c), |L|_F = sqrt(tr K) and cmax the largest column norm of L (both rounded up).
    os_, c = cache["outputscale"], cond.reshape(1, h, 1)
    trace = K.diagonal(dim1=-2, dim2=-1).sum(-1).reshape(1, h, 1)
    fro = (trace * (1 + 4 * _EPS)).sqrt()
    cmax = (L.square().sum(-2).amax(-1).reshape(1, h, 1) * (1 + 4 * N * _EPS)).sqrt()
    u, lam, grow, norm = _U32, FLOAT32_CONFIDENCE, _grow(N), _norm_factor(N)
    store = u * fro * os_.sqrt()  # the storage term, but for u |k|
    cache["f32_w_max"] = (os_ / c).sqrt()  # |w| <= |v| / sqrt(c) <= sqrt(os / c)
    cache["f32_first"] = store + lam * u * math.sqrt(N + 2) * 2 * os_ * grow
    cache["f32_d"] = (store + norm * 2 * os_) / c.sqrt()  # |d|, but for u |k| / sqrt(c)
    cache["f32_d_k"] = u / c.sqrt()
    cache["f32_last"] = N * N * 2.0**-100 / c  # underflow (2^-150 an operation), many times
    cache["f32_c_inv_sqrt"] = 1 / c.sqrt()
    cache["f32_A"] = norm * os_.sqrt() / c.sqrt()  # `_w_bound`
    cache["f32_B"] = (norm * cmax + u * fro) / c.sqrt()
    # Probes Z = K^-1 G, G standard normal (drawn from a fixed seed, so the same for every
    # build): k^T Z = w^T G bounds |w| (`_quad_float32`). Their float64 error is at most
    # |k| eps_z |Z|_F (the solve's, relative kappa(K) 3N eps64 with kappa(K) <= tr K / c,
    # and the product's, relative N eps64), added to the bound.
    G = torch.randn(h, N, FLOAT32_PROBES, dtype=L.dtype,
                    generator=torch.Generator().manual_seed(0)).to(L.device)
    Z = torch.cholesky_solve(G, L)
    eps_z = 8 * N * _EPS * (1 + trace / c)
    cache["f32_Z"] = Z[None]
    cache["f32_z_err"] = eps_z * Z.square().sum((-2, -1)).sqrt().reshape(1, h, 1)


def _float32_certifies(cache: dict, L, K, cond, target_dim: int, tolerance: float,
                       df: float | None) -> bool:
    """Whether the float32 factor's first bound certifies most of the task's own samples, at
    a residual of twice their predictive variance per output; a task where it does not (a
    noise tiny next to the outputscale) keeps only the float64 factor, as every transition
    would be recomputed in float64 after the float32 solve."""
    N = L.shape[-1]
    idx = torch.linspace(0, N - 1, min(N, AUTO_FLOAT32_SAMPLES)).round().long().to(K.device)
    m = len(idx)
    k = K[:, idx].clone()  # k(x_i, X) of the samples i: their rows of K less the diagonal
    k[:, torch.arange(m, device=K.device), idx] -= cond.reshape(-1, 1)
    k = k[None]  # [1, h, m, N]
    v = torch.linalg.solve_triangular(L.mT[None], k, upper=True, left=False)
    q = v.square().sum(-1)
    k_norm = torch.linalg.vector_norm(k, dim=-1)
    probe = torch.linalg.vector_norm(k @ cache["f32_Z"], dim=-1)
    w = torch.minimum(cache["f32_w_max"],
                      torch.addcmul(probe, k_norm, cache["f32_z_err"]) / _PROBE_SCALE)
    half = _f32_half(cache, q, k_norm, w)
    var = _variance(cache, q)  # [1, m, h]
    res2 = (2 * var).expand(-1, -1, target_dim if var.shape[-1] == 1 else -1)
    err = _ll_bound(cache, res2, q, half, df)[1]
    return bool((err <= tolerance).double().mean() >= 0.5)
