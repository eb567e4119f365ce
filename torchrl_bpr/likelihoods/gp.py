"""Exact Gaussian-process transition likelihood (paper Sec. III-B, Eq. 3-6).

Each source task j has one GP per output dimension with an RBF kernel
``k(x, x') = outputscale * exp(-|x - x'|^2 / (2 lengthscale^2))`` and zero prior mean. The
likelihood of an observed transition is

    log P_j(y | x) = sum_d log N(y_d; mu_jd(x), cov_jd(x) + noise_jd)

with mu and cov the GP posterior of the noise-free function given the task's samples.

Where the paper's 0.1 enters (``noise_at``):

- ``"conditioning"`` (default): the samples are noisy with variance ``noise``; the GP conditions on
  ``K + noise I`` and the predictive variance of y adds ``noise`` again. This is the standard GP
  predictive of a noisy observation, GPyTorch's ``likelihood(model(x))``, and the reading of the
  paper's Eq. 3 (epsilon in the posterior) and Eq. 5 (epsilon_GP added to the variance) with
  epsilon = epsilon_GP.
- ``"prediction"``: the GP interpolates its samples (conditions on ``K + jitter I``), and ``noise``
  is a variance added only at prediction, as the paper's words "a constant additional variance
  [...] used to enhance generalization" could also mean.

The paper states only epsilon_GP^2 = 0.1, delta = 1, l = 2; its numbers are reproduced here with
the default.

With ``standardise=True`` each task's GP works on its own standardised data: the inputs divided
by each dimension's std in the task's samples (``x_scale``), the targets centred and scaled per
output (``y_mean``, ``y_std``), so that the hyperparameters are in units of the data instead of
the paper's absolute ones (an eps_GP^2 of 0.1 is no floor on targets whose std is 0.003). The
likelihood stays in raw units, with the change of variables' Jacobian:

    log P_j(y | x) = sum_d [log N((y_d - m_jd) / s_jd; mu_jd(x / c_j), cov_jd + noise_jd) - log s_jd]

which is the GP of the raw data with a constant mean m_jd, per-input lengthscales c_j l and
variances scaled by s_jd^2; all outputs still share one Cholesky factor when they share the
hyperparameters.

With ``df`` the observed y is scored under Student's t with ``df`` degrees of freedom around the
same predictive mean, its squared scale the predictive variance (``df -> inf`` is the
Gaussian): a rare step far outside everyday errors (a leg touching the ground) then costs a model
about (df + 1) log ``|error|`` nats instead of error^2 / (2 var), so that one such step does not
outweigh hundreds of ordinary ones. The posterior itself stays the Gaussian GP's. GPyTorch defines (and, with ``fit_hyperparameters=True``, fits) the models; the
per-step prediction uses one cached Cholesky factor per task (and per output dimension when the
hyperparameters differ across outputs), checked against GPyTorch's exact predictive in the tests.
All GP math is float64 (transition densities underflow float32), except, with
``GPConfig(factor_dtype="float32")``, the triangular solve of the predictive variance, whose
error is bounded and certified as the low-rank mode's (:class:`GPConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import gpytorch
import torch
from tensordict import TensorDictBase

from .._config import Config
from .base import TransitionLikelihood, _split_keys, map_tensors, standardisation
from .signal import TransitionSignal

NoiseAt = Literal["conditioning", "prediction"]
FactorDtype = Literal["float64", "float32"]
_HYPER = ("outputscale", "lengthscale", "noise")
_SCALING = ("x_scale", "y_mean", "y_std")
_LOG_2PI = math.log(2 * math.pi)
# variance_rank="auto": keep the leading eigenpairs until the rest of the spectrum of K lies within
# this relative spread of its smallest eigenvalue, so that the remaining part of k^T K^-1 k is
# known to within +-AUTO_SPREAD / 2 of its size (and the error bound is mostly tight enough to
# certify); beyond N * AUTO_MAX_RANK_FRACTION leading eigenpairs the fast mode would not be
# faster than the exact triangular solve, and the task stays exact.
AUTO_SPREAD = 0.2
AUTO_MAX_RANK_FRACTION = 0.25
AUTO_RANK_STEP = 64
_EPS = torch.finfo(torch.float64).eps
# What the recomputation takes of a group for one of its tasks (`_task`), with the f32_ constants.
_TASK_KEYS = ("outputscale", "noise", "L32_T")
# factor_dtype="float32": the bound on a variance's float32 rounding error is taken at this many
# standard deviations of its rounding-error model (`_quad_float32`); each transition's bound
# then fails with probability below 5 exp(-FLOAT32_CONFIDENCE^2 / 2), 6e-14, under that model.
FLOAT32_CONFIDENCE = 8.0
_U32 = 2.0**-24  # the unit roundoff of float32
# Random probes per task that bound |K^-1 k| (`_quad_float32`): more probes, a tighter bound and
# N * FLOAT32_PROBES more float64 numbers to read per step.
FLOAT32_PROBES = 64
# Certified and unreported, the float32 bound of up to this many transitions per call first tries
# the largest |K^-1 k| and reads the probes only for the tasks it leaves over (`_float32_staged`);
# with more, most tasks need the probes anyway.
_STAGED_ROWS = 4
# Certified, a task keeps the float32 factor if its first bound certifies at least half of this
# many of its own samples (`_float32_certifies`).
AUTO_FLOAT32_SAMPLES = 64


@dataclass(frozen=True)
class GPConfig(Config):
    """Settings of :class:`GPTransitionLikelihood`, shared by all its tasks.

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



class _IndependentGP(gpytorch.models.ExactGP):
    """A batch of independent exact GPs (one per output dimension): zero mean, scaled RBF."""

    def __init__(self, train_x, train_y, likelihood):
        super().__init__(train_x, train_y, likelihood)
        batch = train_y.shape[:-1]
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(batch_shape=batch), batch_shape=batch
        )

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def make_gpytorch_model(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    outputscale: torch.Tensor,
    lengthscale: torch.Tensor,
    noise: torch.Tensor,
):
    """GPyTorch models of one task, one independent GP per output column of ``train_y``.

    Returns ``(model, likelihood)`` in train mode; ``outputscale``, ``lengthscale`` and ``noise``
    are ``[d_y]`` or ``[1]`` (shared). ``noise`` is the conditioning noise.
    """
    dy = train_y.shape[-1]
    x = train_x.unsqueeze(0).expand(dy, *train_x.shape).contiguous()
    y = train_y.mT.contiguous()
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([dy]), noise_constraint=gpytorch.constraints.GreaterThan(1e-12)
    ).to(train_x.dtype)
    model = _IndependentGP(x, y, likelihood).to(train_x.dtype)
    model.covar_module.outputscale = outputscale.expand(dy).to(train_x)
    model.covar_module.base_kernel.lengthscale = lengthscale.expand(dy).reshape(dy, 1, 1).to(train_x)
    likelihood.noise = noise.expand(dy).reshape(dy, 1).to(train_x)
    return model, likelihood


def fit_hyperparameters(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    *,
    outputscale: float = GPConfig.outputscale,
    lengthscale: float = GPConfig.lengthscale,
    noise: float = GPConfig.noise,
    iterations: int = GPConfig.fit_iterations,
    lr: float = GPConfig.fit_lr,
) -> dict[str, torch.Tensor]:
    """Type-II maximum likelihood of (outputscale, lengthscale, noise) per output dimension.

    Adam on GPyTorch's exact marginal log-likelihood, started from the given values, with
    ``max_cholesky_size`` raised so that the fit is exact at any N. Returns ``[d_y]`` tensors.
    """
    dy = train_y.shape[-1]
    one = torch.ones(dy, dtype=torch.float64)
    model, likelihood = make_gpytorch_model(
        train_x.double(), train_y.double(), one * outputscale, one * lengthscale, one * noise
    )
    model.train()
    likelihood.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    with gpytorch.settings.max_cholesky_size(10**9):
        for _ in range(iterations):
            optimizer.zero_grad()
            loss = -mll(model(*model.train_inputs), model.train_targets).sum()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        return {
            "outputscale": model.covar_module.outputscale.detach().clone(),
            "lengthscale": model.covar_module.base_kernel.lengthscale.detach().reshape(dy).clone(),
            "noise": likelihood.noise.detach().reshape(dy).clone(),
        }


def _fit_state(signal: TransitionSignal, dataset: TensorDictBase, config: GPConfig,
               keys: dict) -> dict:
    """A GP task state from transition data: the samples, their standardisation (with
    ``standardise``) and the (fitted or given) hyperparameters."""
    x, y = signal.split(dataset, dtype=torch.float64, **_split_keys(keys))
    scaling = {}
    if config.standardise:
        _, x_scale = standardisation(x)
        y_mean, y_std = standardisation(y)
        scaling = {"x_scale": x_scale, "y_mean": y_mean, "y_std": y_std}
    if config.fit_hyperparameters:
        xn, yn = (x, y) if not scaling else (x / x_scale, (y - y_mean) / y_std)
        hyper = fit_hyperparameters(
            xn, yn, outputscale=config.outputscale, lengthscale=config.lengthscale,
            noise=config.noise, iterations=config.fit_iterations, lr=config.fit_lr,
        )
    else:
        hyper = {k: torch.tensor([getattr(config, k)], dtype=torch.float64) for k in _HYPER}
    return {"train_x": x, "train_y": y, **hyper, **scaling}


class GPTransitionLikelihood(TransitionLikelihood):
    """Exact GP observation model of n source tasks, evaluated for all tasks in one call.

    Args:
        signal: what x and y are (:class:`~torchrl_bpr.likelihoods.TransitionSignal`).
        states: one dict per task with ``train_x`` ``[N_j, input_dim]``, ``train_y``
            ``[N_j, target_dim]`` and the hyperparameters ``outputscale``, ``lengthscale``,
            ``noise`` as ``[1]`` (shared by all outputs) or ``[target_dim]`` tensors.
            :meth:`from_datasets` makes them from transition data.

    Keyword Args:
        config: the settings (:class:`GPConfig`; default: the paper's). Its fields are also
            accepted as keywords instead (``noise=0.05``), which build the config.
        observation_key: tensordict key of the observation (read).
        action_key: tensordict key of the action (read).
        reward_key: tensordict key of the reward (read).
        next_observation_key: tensordict key of the next observation (read).
        out_key: tensordict key of the ``[*B, n]`` log-likelihoods (written).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_bpr.likelihoods import GPTransitionLikelihood, TransitionSignal
        >>> sig = TransitionSignal(1, 1, targets=("next_observation",))
        >>> def data(slope):
        ...     s, a = torch.randn(50, 1), torch.randn(50, 1)
        ...     return TensorDict(observation=s, action=a,
        ...                       next=TensorDict(observation=s + slope * a, batch_size=[50]),
        ...                       batch_size=[50])
        >>> gp = GPTransitionLikelihood.from_datasets(sig, [data(1.0), data(-1.0)])
        >>> step = TensorDict(observation=torch.zeros(1), action=torch.ones(1),
        ...                   next=TensorDict(observation=torch.ones(1)))
        >>> gp.log_likelihood(step).argmax().item()
        0
    """

    kind = "gp"
    config_class = GPConfig
    scoring_fields = ("df", "factor_dtype")

    def __init__(
        self,
        signal: TransitionSignal,
        states: Sequence[dict],
        *,
        config: GPConfig | None = None,
        **kwargs,
    ):
        config, keys = self._split_settings(config, kwargs)
        super().__init__(signal, **keys)
        self._config = config
        self._check_not_empty(states)
        # Tasks are grouped by (N, number of hyperparameter sets) so that each group is one
        # batched computation without padding: expanding the library never changes the
        # arithmetic of the tasks already in it.
        self._groups: list[dict] = []
        # Float64 factors rebuilt on demand by the certified float32 mode, by task index.
        self._float64_factors: dict[int, torch.Tensor] = {}
        for state in states:
            self._add(state)

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_datasets(
        cls, signal: TransitionSignal, datasets: Sequence[TensorDictBase], *,
        config: GPConfig | None = None, **kwargs,
    ) -> GPTransitionLikelihood:
        """Build from one transition tensordict (batch ``[N_j]``) per source task."""
        cls._check_not_empty(datasets)
        config, keys = cls._split_settings(config, kwargs)
        states = [_fit_state(signal, d, config, keys) for d in datasets]
        return cls(signal, states, config=config, **keys)

    def fit_task(self, dataset: TensorDictBase) -> dict:
        """The task state of a new source task from its transitions (fitted if configured)."""
        return _fit_state(self.signal, dataset, self._config, self.transition_keys)

    def expand(self, model) -> GPTransitionLikelihood:
        state = model if isinstance(model, dict) else self.fit_task(model)
        self._add(state)
        return self

    def _check_state(self, state: dict) -> dict:
        missing = [k for k in ("train_x", "train_y", *_HYPER) if k not in state]
        if missing:
            raise KeyError(f"GP task state lacks {missing}")
        x = torch.as_tensor(state["train_x"], dtype=torch.float64)
        y = torch.as_tensor(state["train_y"], dtype=torch.float64)
        sig = self.signal
        if x.ndim != 2 or x.shape[-1] != sig.input_dim:
            raise ValueError(
                f"GP train_x has shape {tuple(x.shape)}: expected [N, {sig.input_dim}] for {sig}"
            )
        if y.shape != (x.shape[0], sig.target_dim):
            raise ValueError(
                f"GP train_y has shape {tuple(y.shape)}: expected [{x.shape[0]}, {sig.target_dim}]"
            )
        if x.shape[0] == 0:
            raise ValueError("a GP task needs at least one training sample")
        if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
            raise ValueError("GP training data contains NaN or inf")
        hyper = {}
        for k in _HYPER:
            v = torch.as_tensor(state[k], dtype=torch.float64).reshape(-1)
            if v.numel() not in (1, sig.target_dim) or not (v > 0).all():
                raise ValueError(
                    f"GP {k} must be positive with 1 or {sig.target_dim} entries, got {v.tolist()}"
                )
            hyper[k] = v
        # A shared set may be given per output with equal values: store it shared.
        sizes = {v.numel() for v in hyper.values()}
        if sizes == {1, sig.target_dim} and sig.target_dim > 1:
            hyper = {k: v.expand(sig.target_dim).clone() for k, v in hyper.items()}
        scaling = {k: state[k] for k in _SCALING if k in state}
        if scaling and len(scaling) != len(_SCALING):
            raise KeyError(f"GP task state has {sorted(scaling)} of its standardisation "
                           f"{list(_SCALING)}, not all")
        if bool(scaling) != self._config.standardise:
            raise ValueError(
                "GP task state and config disagree on standardisation: the state "
                f"{'has' if scaling else 'lacks'} x_scale/y_mean/y_std, the config has "
                f"standardise={self._config.standardise}")
        for k, dim in (("x_scale", sig.input_dim), ("y_mean", sig.target_dim),
                       ("y_std", sig.target_dim)):
            if k in scaling:
                v = torch.as_tensor(scaling[k], dtype=torch.float64).reshape(-1)
                if v.numel() != dim or not torch.isfinite(v).all() or (
                        k != "y_mean" and not (v > 0).all()):
                    raise ValueError(f"GP {k} must be {dim} finite"
                                     f"{'' if k == 'y_mean' else ' positive'} numbers, got "
                                     f"{v.tolist()}")
                scaling[k] = v
        return {"train_x": x, "train_y": y, **hyper, **scaling}

    def _add(self, state: dict) -> None:
        state = self._check_state(self._to_device(state))
        cache = self._factorise(state)
        self._add_task_state(state)
        self._group(len(self.tasks) - 1, state, cache)

    def _group(self, index: int, state: dict, cache: dict) -> None:
        """Put task ``index``'s cache into the group of its shape."""
        N, h = state["train_x"].shape[0], state["outputscale"].numel()
        key = (N, h, cache["U_top"].shape[-1] if "U_top" in cache else None, "L32_T" in cache)
        for group in self._groups:
            if group["key"] == key:
                for name, value in cache.items():
                    group[name] = torch.cat([group[name], value])
                group["tasks"].append(index)
                group["index"] = torch.tensor(group["tasks"], device=self.device)
                return
        self._groups.append({"key": key, "tasks": [index],
                             "index": torch.tensor([index], device=self.device), **cache})

    def _rebuild(self) -> None:
        self._groups, self._float64_factors = [], {}
        for index in range(self.num_tasks):
            state = self._check_state(self._state(index))
            self._group(index, state, self._factorise(state))

    def _apply_to_cache(self, fn) -> None:
        self._groups = map_tensors(fn, self._groups)
        self._float64_factors = map_tensors(fn, self._float64_factors)

    def _kernel_factor(self, state: dict):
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
        cond = noise if self._config.noise_at == "conditioning" else torch.full_like(
            noise, self._config.jitter)
        K.diagonal(dim1=-2, dim2=-1).add_(cond.reshape(h, 1))
        L, info = torch.linalg.cholesky_ex(K)
        if info.any():
            raise ValueError(
                "the GP kernel matrix is not positive definite (duplicate samples with tiny "
                "noise?): raise `noise` or `jitter`"
            )
        return scale, xs, sq, K, cond, L

    def _exact_factor(self, g: dict, j: int) -> torch.Tensor:
        """The float64 factor ``L^T`` ``[h, N, N]`` of task j of group g: the stored one, or, in
        the certified float32 mode (which stores only the float32 factor), rebuilt from the
        task's state on first use and cached (``rebuilt_float64_factors``)."""
        if "L_T" in g:
            return g["L_T"][j]
        index = g["tasks"][j]
        factor = self._float64_factors.get(index)
        if factor is None:
            L = self._kernel_factor(self._state(index))[-1]
            factor = self._float64_factors[index] = L.mT.contiguous()
        return factor

    @property
    def rebuilt_float64_factors(self) -> list[int]:
        """The tasks whose float64 factor the certified float32 mode has rebuilt (and now keeps,
        ``N^2`` float64 numbers per hyperparameter set each) for transitions no float32 bound
        certified."""
        return sorted(self._float64_factors)

    def factor_nbytes(self) -> list[int]:
        """Bytes each task keeps for its predictive variance: Cholesky factors (float64,
        float32, and a rebuilt float64 one), eigenpairs and the float32 bound's probes."""
        out = [0] * self.num_tasks
        for g in self._groups:
            for k in ("L_T", "L32_T", "U_top", "f32_Z"):
                if k in g:
                    for j, index in enumerate(g["tasks"]):
                        out[index] += g[k][j].numel() * g[k].element_size()
        for index, factor in self._float64_factors.items():
            out[index] += factor.numel() * factor.element_size()
        return out

    def _factorise(self, state: dict) -> dict:
        """The per-task cache: scaled inputs, Cholesky factor of K, K^-1 Y (batch of one), and in
        the fast mode the leading eigenpairs of K with the bounds of the rest of its spectrum."""
        x, y = state["train_x"], state["train_y"]
        os_, noise = state["outputscale"], state["noise"]
        h = os_.numel()
        if "x_scale" in state:
            y = (y - state["y_mean"]) / state["y_std"]
        scale, xs, sq, K, cond, L = self._kernel_factor(state)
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
        rank = self._config.variance_rank
        N = x.shape[0]
        if rank is None or (rank != "auto" and rank >= N):
            return self._cache_factor(cache, L, K, cond)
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
                return self._cache_factor(cache, L, K, cond)
        w_lo = 1.0 / (lam[..., N - rank - 1] + slack[..., 0])  # [h]
        w_hi = 1.0 / cond.reshape(h)
        cache["U_top"] = U[..., N - rank:].contiguous()[None]  # [1, h, N, r]
        cache["w_top"] = (1.0 / lam[..., N - rank:]).unsqueeze(-2)[None]  # [1, h, 1, r]
        cache["w_mid"] = (0.5 * (w_lo + w_hi)).reshape(1, h, 1)
        cache["w_half"] = (0.5 * (w_hi - w_lo)).reshape(1, h, 1)
        if self._config.variance_tolerance is not None:  # the exact recomputation's factor
            if self._config.factor_dtype == "float32":  # the float32 one tried before it
                return self._cache_factor(cache, L, K, cond)
            cache["L_T"] = L.mT.contiguous()[None]
        return cache

    def _cache_factor(self, cache: dict, L: torch.Tensor, K: torch.Tensor, cond: torch.Tensor
                      ) -> dict:
        """Add the factor of the exact variance path to ``cache``: ``L_T`` (float64), or with
        ``factor_dtype="float32"`` ``L32_T`` and the constants of its error bound. Certified,
        the float64 factor of the recomputation is not kept but rebuilt when a transition
        needs it (``_exact_factor``); a task whose float32 bound would not certify its own
        samples keeps ``L_T`` alone."""
        if self._config.factor_dtype == "float64":
            cache["L_T"] = L.mT.contiguous()[None]
            return cache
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
        if self._config.variance_tolerance is not None and not self._float32_certifies(
                cache, L, K, cond):  # the float64 factor alone
            for name in [k for k in cache if k == "L32_T" or k.startswith("f32_")]:
                del cache[name]
            cache["L_T"] = L.mT.contiguous()[None]
        return cache

    def _float32_certifies(self, cache: dict, L, K, cond) -> bool:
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
        half = self._f32_half(cache, q, k_norm, w)
        var = self._variance(cache, q)  # [1, m, h]
        res2 = (2 * var).expand(-1, -1, self.signal.target_dim if var.shape[-1] == 1 else -1)
        err = self._ll_bound(cache, res2, q, half)[1]
        return bool((err <= self._config.variance_tolerance).double().mean() >= 0.5)

    # -- per-task access -----------------------------------------------------------------
    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    def task_state(self, index: int) -> dict:
        return {k: v.clone() for k, v in self._state(index).items()}

    def gpytorch_model(self, index: int):
        """Task ``index`` as GPyTorch models ``(model, likelihood)`` in eval mode (float64).

        With ``noise_at="conditioning"``, ``likelihood(model(x))`` is this module's predictive;
        with ``"prediction"``, the likelihood's noise is the jitter and ``noise`` is added to
        ``model(x).variance``. Use it under ``gpytorch.settings.max_cholesky_size(N + 1)`` or
        above, else GPyTorch silently switches to iterative solves past 800 samples.

        A standardised task's models are those of its standardised data: they take
        ``x / x_scale`` and predict ``(y - y_mean) / y_std``.
        """
        s = self._state(index)
        cond = s["noise"] if self._config.noise_at == "conditioning" else torch.full_like(
            s["noise"], self._config.jitter)
        x, y = s["train_x"], s["train_y"]
        if "x_scale" in s:
            x, y = x / s["x_scale"], (y - s["y_mean"]) / s["y_std"]
        model, likelihood = make_gpytorch_model(
            x, y, s["outputscale"], s["lengthscale"], cond
        )
        return model.eval(), likelihood.eval()

    # -- evaluation ----------------------------------------------------------------------
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive mean and variance of y for every task: two ``[n, M, target_dim]`` tensors.

        The variance includes ``noise`` (it is the variance the likelihood uses). In the fast
        modes (``variance_rank``, ``factor_dtype="float32"``) it is the estimate, never
        recomputed (certifying needs the observed y).
        """
        x = x.to(torch.float64)
        M, dy = x.shape[0], self.signal.target_dim
        mean = x.new_empty(self.num_tasks, M, dy)
        var = x.new_empty(self.num_tasks, M, dy)
        for group in self._groups:
            kx = self._kernel(group, x)
            mean[group["index"]] = self._mean(group, kx)
            if "U_top" in group:
                quad = self._quad_low_rank(group, kx)[0]
            elif "L32_T" in group:
                quad = self._quad_float32(group, kx, bound=False)[0]
            else:
                quad = self._quad_exact(group["L_T"], kx)
            var[group["index"]] = self._variance(group, quad).expand(-1, -1, dy)
            if "y_std" in group:  # back to raw units
                mean[group["index"]] = mean[group["index"]] * group["y_std"] + group["y_mean"]
                var[group["index"]] = var[group["index"]] * group["y_std"].square()
        return mean, var

    @staticmethod
    def _kernel(g: dict, x: torch.Tensor) -> torch.Tensor:
        """k(x, X_j) for every task of the group: ``[g, h, M, N]``."""
        xs = x / g["lengthscale"]  # [g, h, M, dx]
        if x.requires_grad:  # the out-of-place form, for autograd
            d2 = ((xs * xs).sum(-1, keepdim=True) + g["sq"] - 2 * xs @ g["xs"].mT).clamp_min_(0)
            return g["outputscale"].unsqueeze(-1) * torch.exp(-0.5 * d2)
        # The same operations in the same order, in place: two [g, h, M, N] buffers, not six.
        cross = torch.matmul(xs, g["xs"].mT).mul_(2)
        d2 = ((xs * xs).sum(-1, keepdim=True) + g["sq"]).sub_(cross).clamp_min_(0)
        return d2.mul_(-0.5).exp_().mul_(g["outputscale"].unsqueeze(-1))

    @staticmethod
    def _mean(g: dict, kx: torch.Tensor) -> torch.Tensor:
        G, h, M = kx.shape[:3]
        alpha = g["alpha"]  # [g, h, N, c]
        if alpha.shape[-1] == 1:
            # A matrix-vector product takes a different BLAS path for one task than for a
            # batch of tasks (not bit-identical); the elementwise form is the same for any batch,
            # so expanding the library never changes the existing tasks' numbers.
            mean = (kx * alpha.mT).sum(-1, keepdim=True)
        else:
            mean = kx @ alpha
        return mean.transpose(1, 2).reshape(G, M, -1)  # [g, M, d_y]

    @staticmethod
    def _quad_exact(L_T: torch.Tensor, kx: torch.Tensor) -> torch.Tensor:
        """k^T K^-1 k, ``[..., h, M]``."""
        # Row form of L^-1 k: solves V L^T = kx (~5x faster than the column form on CPU).
        v = torch.linalg.solve_triangular(L_T, kx, upper=True, left=False)
        return (v * v).sum(-1) if v.requires_grad else v.mul_(v).sum(-1)

    @staticmethod
    def _quad_low_rank(g: dict, kx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Estimate and error half-width of k^T K^-1 k from the leading eigenpairs: ``[g, h, M]``."""
        p2 = (kx @ g["U_top"]).square()  # [g, h, M, r]
        kk = (kx * kx).sum(-1)
        rest = (kk - p2.sum(-1)).clamp_min(0)  # the squared norm of k outside the leading space
        quad = (p2 * g["w_top"]).sum(-1) + rest * g["w_mid"]
        # Rounding of the sums (relative N eps each), scaled by the largest weight.
        N = kx.shape[-1]
        half = rest * g["w_half"] + 4 * N * _EPS * kk * (g["w_mid"] + g["w_half"])
        return quad, half

    @staticmethod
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
        w = GPTransitionLikelihood._probe_w(g, kx, k_norm, range(kx.shape[0]))
        return q, GPTransitionLikelihood._f32_half(g, q, k_norm, w), v

    @staticmethod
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

    @staticmethod
    def _f32_half(g: dict, q: torch.Tensor, k_norm: torch.Tensor, w: torch.Tensor
                  ) -> torch.Tensor:
        """The bound on |q - k^T K^-1 k| of ``_quad_float32`` given w >= |K^-1 k|."""
        N = g["L32_T"].shape[-1]
        d = torch.addcmul(g["f32_d"], k_norm, g["f32_d_k"])
        half = 2 * w * torch.add(g["f32_first"], k_norm, alpha=_U32)
        half = torch.addcmul(half, d, d).add_(q, alpha=1.01 * N * _EPS)
        return half.add_(g["f32_last"])

    @staticmethod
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

    @staticmethod
    def _variance(g: dict, quad: torch.Tensor) -> torch.Tensor:
        """Predictive variance of y from k^T K^-1 k: ``[g, M, h]``."""
        return ((g["outputscale"] - quad).clamp_min(0) + g["noise"]).transpose(1, 2)

    def _log_likelihood_xy(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self._log_likelihood_and_bound(x, y, bound=False)[0]

    def log_likelihood_and_error_bound_xy(
        self, x: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-likelihoods ``[..., n]`` and a bound on their absolute error ``[..., n]``.

        The bound is 0 where the result is exact (exact mode, tasks kept exact, transitions
        recomputed because their fast bound exceeded ``variance_tolerance``) and otherwise the
        largest error the fast mode's variance interval allows.
        """
        x, y = x.to(torch.float64), y.to(torch.float64)
        if x.shape[:-1] != y.shape[:-1]:
            raise ValueError(f"x {tuple(x.shape)} and y {tuple(y.shape)} differ in batch shape")
        ll, bound = self._log_likelihood_and_bound(
            x.reshape(-1, x.shape[-1]), y.reshape(-1, y.shape[-1]), bound=True)
        return ll.reshape(*x.shape[:-1], -1), bound.reshape(*x.shape[:-1], -1)

    def _log_likelihood_and_bound(self, x, y, *, bound: bool):
        tolerance = self._config.variance_tolerance
        df = self._config.df
        single = len(self._groups) == 1  # the common case: no scatter into an output tensor
        ll_out = None if single else x.new_empty(x.shape[0], self.num_tasks)
        bound_out = x.new_zeros(x.shape[0], self.num_tasks) if bound else None
        for g in self._groups:
            kx = self._kernel(g, x)
            # Standardised tasks score the standardised y and pay the Jacobian (module docstring).
            yt = y if "y_std" not in g else (y - g["y_mean"]) / g["y_std"]
            res2 = (yt - self._mean(g, kx)).square()  # [g, M, d_y]
            err = None
            if "U_top" in g or "L32_T" in g:  # a fast mode: an estimate and its error bound
                v32, need = None, bound or tolerance is not None
                if "U_top" in g:
                    quad, half = self._quad_low_rank(g, kx)
                elif bound or not need or kx.shape[-2] > _STAGED_ROWS:
                    quad, half, v32 = self._quad_float32(g, kx, bound=need)
                else:  # certified, unreported: the probes only where they are needed
                    quad, _, v32 = self._quad_float32(g, kx, bound=False)
                    ll, err = self._float32_staged(g, kx, res2, quad)
                if not need:
                    ll = _gaussian_ll(res2, self._variance(g, quad), df)
                elif err is None:
                    ll, err = self._ll_bound(g, res2, quad, half)
                if tolerance is not None:
                    over = err > tolerance
                    if over.any():
                        self._recompute(g, over, kx, res2, quad, v32, ll, err)
            else:
                ll = _gaussian_ll(res2, self._variance(g, self._quad_exact(g["L_T"], kx)), df)
            if "log_y_std" in g:
                ll = ll - g["log_y_std"]
            if bound and err is not None:
                bound_out[:, g["index"]] = err.mT
            if single:
                return ll.mT, bound_out
            ll_out[:, g["index"]] = ll.mT
        return ll_out, bound_out

    def _float32_staged(self, g: dict, kx, res2, quad) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-likelihoods and error bounds ``[g, M]`` of the float32 factor's first bound,
        taking |K^-1 k| at its largest value (``f32_w_max``, no probes) for every task whose
        transitions that already certifies, and the probes' bound for the others: the same
        transitions are certified as with the probes everywhere (their bound is the smaller),
        and a task whose transitions are all far within the tolerance (one output, B = 1)
        skips reading its probes."""
        k_norm = torch.linalg.vector_norm(kx, dim=-1)
        ll, err = self._ll_bound(g, res2, quad, self._f32_half(g, quad, k_norm, g["f32_w_max"]))
        over = (err > self._config.variance_tolerance).any(-1)
        if over.any():
            w = self._probe_w(g, kx, k_norm, over.nonzero().flatten().tolist())
            err = self._ll_bound(g, res2, quad, self._f32_half(g, quad, k_norm, w))[1]
        return ll, err

    def _ll_bound(self, g: dict, res2, quad, half) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-likelihoods and their error bounds ``[g, M]`` from quad and its error bound."""
        # The variances at quad, quad + half and quad - half in one tensor [3, g, M, h].
        t = g["outputscale"] - torch.stack([quad, quad + half, quad - half])
        var, lo, hi = (t.clamp_min_(0) + g["noise"]).transpose(-1, -2)
        df = self._config.df
        return _gaussian_ll(res2, var, df), _ll_error_bound(res2, var, lo, hi, df)

    def _recompute(self, g: dict, over, kx, res2, quad, v32, ll, err) -> None:
        """Recompute, in ``ll`` and ``err`` ``[g, M]``, the transitions ``over`` whose first bound
        exceeded the tolerance: with the float32 factor (after the rank mode), its tighter second
        bound (``_w_bound``), and exactly in float64 those still above it."""
        tolerance = self._config.variance_tolerance
        if "L32_T" in g:
            if "U_top" in g:  # the low-rank bound was too wide: the float32 factor first
                for j, rows in _rows(over):
                    s = _task(g, j)
                    kxj, r2 = kx[j: j + 1, :, rows], res2[j: j + 1, rows]
                    q, half, v = self._quad_float32(s, kxj)
                    ll_, err_ = self._ll_bound(s, r2, q, half)
                    ok = err_[0] <= tolerance
                    ll[j, rows[ok]], err[j, rows[ok]] = ll_[0, ok], err_[0, ok]
                    over[j, rows[ok]] = False
                    rest = (~ok).nonzero().flatten()
                    if len(rest):
                        self._second_bound(s, j, rows[rest], q[..., rest], v[..., rest, :],
                                           kxj[..., rest, :], r2[:, rest], over, ll, err)
            else:  # the second bound, where even its smallest value (|w'| = 0) would pass
                k_norm = torch.linalg.vector_norm(kx, dim=-1)
                floor = self._ll_bound(g, res2, quad, self._f32_half(
                    g, quad, k_norm, self._w_bound(g, k_norm, None)))[1]
                for j, rows in _rows(over & (floor <= tolerance)):
                    self._second_bound(_task(g, j), j, rows, quad[j: j + 1, :, rows],
                                       v32[j: j + 1, :, rows], kx[j: j + 1, :, rows],
                                       res2[j: j + 1, rows], over, ll, err)
        if not over.any():
            return
        # Exactly, in float64, task by task; one batched solve when every transition of every
        # task is left (the same numbers, without a Python loop over the tasks).
        df = self._config.df
        if over.all() and "L_T" in g:
            exact = _gaussian_ll(res2, self._variance(g, self._quad_exact(g["L_T"], kx)), df)
            ll[over], err[over] = exact[over], 0.0
            return
        for j, rows in _rows(over):
            s = _task(g, j)
            L_T = self._exact_factor(g, j)
            var = self._variance(s, self._quad_exact(L_T, kx[j][:, rows]).unsqueeze(0))
            ll[j, rows] = _gaussian_ll(res2[j: j + 1, rows], var, df)[0]
            err[j, rows] = 0.0

    def _second_bound(self, s, j, rows, q, v, kx, r2, over, ll, err) -> None:
        """The second float32 bound (``_w_bound``) of task j's transitions ``rows`` (q, v, kx,
        r2 theirs); those it certifies leave ``over``."""
        k_norm = torch.linalg.vector_norm(kx, dim=-1)
        w = _solve_float32(s["L32_T"], v, forward=False)
        half = self._f32_half(s, q, k_norm, self._w_bound(s, k_norm, w))
        ll_, err_ = self._ll_bound(s, r2, q, half)
        ok = err_[0] <= self._config.variance_tolerance
        done = rows[ok]
        ll[j, done], err[j, done] = ll_[0, ok], err_[0, ok]
        over[j, done] = False


def _solve_float32(L32_T: torch.Tensor, b: torch.Tensor, forward: bool) -> torch.Tensor:
    """L32^-1 b_i (``forward``) or L32^-T b_i of each row b_i of ``b`` ``[..., M, N]``, as rows:
    solved with the rows as column right-hand sides, which the float32 BLAS does faster than
    the row form (2x at M = 3, 1.2x at M = 16 with N = 2000; the same at M = 1)."""
    A = L32_T.mT if forward else L32_T  # L32 (lower), or L32^T (upper)
    return torch.linalg.solve_triangular(A, b.mT, upper=not forward, left=True).mT


def _task(g: dict, j: int) -> dict:
    """Task j of a group, as a group of one (what the recomputation reads)."""
    return {k: g[k][j: j + 1] for k in g if k.startswith("f32_") or k in _TASK_KEYS}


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


def _rows(mask: torch.Tensor):
    """(task-in-group, row indices) where ``mask`` ``[g, M]`` is set; one sync if nowhere."""
    if not mask.any():
        return
    for j in mask.any(-1).nonzero().flatten().tolist():
        yield j, mask[j].nonzero().flatten()
