"""Settings of the exact Gaussian-process transition likelihood
(:class:`~torchrl_bpr.likelihoods.gp.GPTransitionLikelihood`, whose module docstring gives the
model): the kernel's hyperparameters, where the paper's noise enters, and the fast modes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from .._config import Config

NoiseAt = Literal["conditioning", "prediction"]
FactorDtype = Literal["float64", "float32"]


@dataclass(frozen=True)
class GPConfig(Config):
    """Settings of :class:`~torchrl_bpr.likelihoods.gp.GPTransitionLikelihood`, shared by all its
    tasks.

    The hyperparameters are those given to the tasks added from data (a task's state carries
    its own); the rest shapes how every task is evaluated.

    Examples:
        >>> GPConfig(noise=0.05).to_dict()["noise"]
        0.05
        >>> GPConfig.from_dict({"fit_hyperparameters": True, "fit_iterations": 200}).lengthscale
        2.0

        The float32 factor (``factor_dtype``), each log-likelihood certified within
        ``variance_tolerance`` (0.01 nat) of the exact one:

        >>> import torch
        >>> from torchrl_bpr.likelihoods import GPTransitionLikelihood, TransitionSignal
        >>> sig = TransitionSignal(1, 1, targets=("reward",), delta=False)
        >>> x = torch.randn(500, 2, generator=torch.Generator().manual_seed(0))
        >>> task = {"train_x": x, "train_y": torch.sin(x[:, :1]), "outputscale": torch.ones(1),
        ...         "lengthscale": torch.tensor([2.0]), "noise": torch.tensor([0.1])}
        >>> exact = GPTransitionLikelihood(sig, [task])
        >>> fast = GPTransitionLikelihood(sig, [task], config=GPConfig(factor_dtype="float32"))
        >>> ll, bound = fast.log_likelihood_and_error_bound_xy(x[:50], torch.sin(x[:50, :1]))
        >>> error = (ll - exact.log_likelihood_xy(x[:50], torch.sin(x[:50, :1]))).abs()
        >>> bool((error <= bound).all() and (bound <= 0.01).all())
        True
    """

    outputscale: float = 1.0
    """delta^2, the RBF kernel's signal variance (the paper's delta = 1)."""
    lengthscale: float = 2.0
    """l, the RBF kernel's lengthscale (the paper's l = 2)."""
    noise: float = 0.1
    """epsilon_GP^2, the constant variance of y (the paper's 0.1); where it enters is
    ``noise_at``."""
    noise_at: NoiseAt = "conditioning"
    """``"conditioning"``: the GP's observation noise (conditions the posterior and is added to
    the predictive variance); ``"prediction"``: added to the predictive variance only (module
    docstring)."""
    jitter: float = 1e-6
    """Diagonal added to K in the ``"prediction"`` reading, so that K can be factorised."""
    fit_hyperparameters: bool = False
    """Fit outputscale, lengthscale and noise of the tasks added from data by marginal likelihood
    (GPyTorch), per output dimension, starting from the values above (the paper fixes them)."""
    fit_iterations: int = 100
    """Adam steps of that fit."""
    fit_lr: float = 0.05
    """Adam learning rate of that fit."""
    variance_rank: int | Literal["auto"] | None = None
    """The fast mode for large N. ``None``: exact. An integer r, or ``"auto"``: the predictive
    variance uses the r leading eigenpairs of each task's kernel matrix exactly and bounds the
    rest of ``k^T K^-1 k`` between the smallest and largest inverse eigenvalue it can have,
    O(N r) per test point instead of O(N^2); the mean stays exact. ``"auto"`` takes the smallest
    r whose remaining eigenvalues lie within ``AUTO_SPREAD`` of the smallest, rounded up to a
    multiple of 64 (tasks where that needs more than ``N / 4`` stay exact). Exact when r >= N."""
    df: float | None = None
    """``None``: the Gaussian predictive (the paper). A number: score y under Student's t with
    ``df`` degrees of freedom and the predictive variance as squared scale (module docstring);
    not with ``variance_rank``."""
    standardise: bool = False
    """Condition each task's GP on its standardised samples (module docstring), inputs divided by
    their per-dimension std, targets centred and scaled per output; the hyperparameters above
    (and their fit) are then in those units. The paper does not (``False``)."""
    variance_tolerance: float | None = 0.01
    """In the fast modes (``variance_rank``, ``factor_dtype="float32"``), the largest
    log-likelihood error (nats per task and transition) a result may carry: transitions whose
    error bound exceeds it are recomputed exactly. ``None``: never recompute (uncertified,
    faster)."""
    factor_dtype: FactorDtype = "float64"
    """The precision of the Cholesky factor that gives the predictive variance. ``"float64"``:
    exact. ``"float32"``: the factor is stored and solved in float32, half the bytes read per step
    (the exact update at B = 1 reads every factor once, and is bound by memory bandwidth from
    N ~ 1000 on); the mean (``K^-1 Y``), the kernel values and the log-likelihoods stay float64.
    Each variance comes with a bound on its float32 error (``_quad_float32``: a probabilistic
    rounding-error bound at ``FLOAT32_CONFIDENCE`` standard deviations) and, as in the rank
    mode, transitions whose log-likelihood bound exceeds ``variance_tolerance`` are recomputed:
    first with a tighter bound from a second float32 solve, then exactly in float64. A task
    keeps only the float32 factor and its bound's probes (about half the factor memory of the
    exact mode): the float64 factor of that exact recomputation is rebuilt from the task's
    samples and hyperparameters (the same kernel matrix and Cholesky factorisation as the
    exact mode's, so the same numbers) the first time one of its transitions needs it, and
    kept from then on (``rebuilt_float64_factors``, ``factor_nbytes``).
    Stacks with ``variance_rank``: transitions whose low-rank bound is too wide try the float32
    factor before the float64 one, and tasks the rank mode keeps exact use it. It pays from
    N ~ 1000 on, on tasks whose noise is not tiny next to the outputscale (docs/performance.md);
    where it is (a fitted noise of 1e-5 outputscales), no float32 variance can be certified:
    certified, a task whose first bound would not certify most of its own samples
    (``AUTO_FLOAT32_SAMPLES`` of them, at a residual of twice their variance) keeps the float64
    factor alone, as if ``"float64"``. Outputs sharing one variance multiply the log-likelihood's
    sensitivity to it: with 8, more transitions need the second solve, and at B = 16 the
    certified update was slower than the exact one (docs/performance.md)."""

    def __post_init__(self) -> None:
        if self.noise_at not in ("conditioning", "prediction"):
            raise ValueError(
                f"noise_at must be 'conditioning' or 'prediction', got {self.noise_at!r}")
        rank = self.variance_rank
        if rank is not None and rank != "auto" and (
            isinstance(rank, (str, bool)) or int(rank) != rank or rank < 1
        ):
            raise ValueError(
                f"variance_rank must be a positive integer, 'auto' or None, got {rank!r}")
        tolerance = self.variance_tolerance
        if self.df is not None:
            if isinstance(self.df, (str, bool)) or not float(self.df) > 0:
                raise ValueError(f"df (Student's t degrees of freedom) must be positive or "
                                 f"None, got {self.df!r}")
            if rank is not None:
                raise ValueError("df (Student's t) has no error bound in the fast mode: use "
                                 "variance_rank=None with it")
            object.__setattr__(self, "df", float(self.df))
        factor_dtype = self.factor_dtype
        if isinstance(factor_dtype, torch.dtype):
            factor_dtype = str(factor_dtype).removeprefix("torch.")
        if factor_dtype not in ("float64", "float32"):
            raise ValueError(
                f"factor_dtype must be 'float64' or 'float32', got {self.factor_dtype!r}")
        if tolerance is not None and not tolerance > 0:
            raise ValueError(f"variance_tolerance must be positive or None, got {tolerance}")
        for name in ("outputscale", "lengthscale", "noise", "jitter"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        # Plain Python numbers, whatever was passed (numpy scalars, ints): the manifest is JSON
        # and the cached kernel arithmetic must not depend on the type of a setting.
        normal = dict(
            outputscale=float(self.outputscale), lengthscale=float(self.lengthscale),
            noise=float(self.noise), jitter=float(self.jitter),
            fit_hyperparameters=bool(self.fit_hyperparameters),
            standardise=bool(self.standardise),
            fit_iterations=int(self.fit_iterations), fit_lr=float(self.fit_lr),
            variance_rank=rank if rank in (None, "auto") else int(rank),
            variance_tolerance=None if tolerance is None else float(tolerance),
            factor_dtype=factor_dtype,
        )
        for name, value in normal.items():
            object.__setattr__(self, name, value)
