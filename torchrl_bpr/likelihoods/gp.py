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

This module holds the model and its batched evaluation. Its settings are
:mod:`~torchrl_bpr.likelihoods.gp_config`'s, the GPyTorch models and the hyperparameter fit
:mod:`~torchrl_bpr.likelihoods.gp_fit`'s; each task's cache (Cholesky factor, eigenpairs) is
made in ``_gp_factor``, the float32 factor's error bound is ``_gp_float32``'s and the score of y
under a predictive variance ``_gp_density``'s.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase

from ._gp_density import _EPS, _gaussian_ll, _ll_bound, _variance
from ._gp_factor import (
    AUTO_MAX_RANK_FRACTION,
    AUTO_RANK_STEP,
    AUTO_SPREAD,
    _factorise,
    _kernel_factor,
)
from ._gp_float32 import (
    AUTO_FLOAT32_SAMPLES,
    FLOAT32_CONFIDENCE,
    FLOAT32_PROBES,
    _f32_half,
    _probe_w,
    _quad_float32,
    _solve_float32,
    _w_bound,
)
from .base import TransitionLikelihood, map_tensors
from .gp_config import FactorDtype, GPConfig, NoiseAt
from .gp_fit import _HYPER, _fit_state, fit_hyperparameters, make_gpytorch_model
from .signal import TransitionSignal

__all__ = [
    "AUTO_FLOAT32_SAMPLES",
    "AUTO_MAX_RANK_FRACTION",
    "AUTO_RANK_STEP",
    "AUTO_SPREAD",
    "FLOAT32_CONFIDENCE",
    "FLOAT32_PROBES",
    "FactorDtype",
    "GPConfig",
    "GPTransitionLikelihood",
    "NoiseAt",
    "fit_hyperparameters",
    "make_gpytorch_model",
]

_SCALING = ("x_scale", "y_mean", "y_std")
# What the recomputation takes of a group for one of its tasks (`_task`), with the f32_ constants.
_TASK_KEYS = ("outputscale", "noise", "L32_T")
# Certified and unreported, the float32 bound of up to this many transitions per call first tries
# the largest |K^-1 k| and reads the probes only for the tasks it leaves over (`_float32_staged`);
# with more, most tasks need the probes anyway.
_STAGED_ROWS = 4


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
        """Build from one transition tensordict (batch ``[N_j]``) per source task.

        The fits run on the datasets' device (``[d.to("cuda") for d in datasets]`` fits on a
        GPU) and the module is built there; ``.to("cpu")`` moves it back.
        """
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
        cache = _factorise(state, self._config, self.signal.target_dim)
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
            self._group(index, state, _factorise(state, self._config, self.signal.target_dim))

    def _apply_to_cache(self, fn) -> None:
        self._groups = map_tensors(fn, self._groups)
        self._float64_factors = map_tensors(fn, self._float64_factors)

    def _exact_factor(self, g: dict, j: int) -> torch.Tensor:
        """The float64 factor ``L^T`` ``[h, N, N]`` of task j of group g: the stored one, or, in
        the certified float32 mode (which stores only the float32 factor), rebuilt from the
        task's state on first use and cached (``rebuilt_float64_factors``)."""
        if "L_T" in g:
            return g["L_T"][j]
        index = g["tasks"][j]
        factor = self._float64_factors.get(index)
        if factor is None:
            L = _kernel_factor(self._state(index), self._config)[-1]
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
                quad = _quad_float32(group, kx, bound=False)[0]
            else:
                quad = self._quad_exact(group["L_T"], kx)
            var[group["index"]] = _variance(group, quad).expand(-1, -1, dy)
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
        batch, xy = self._flat_xy(x, y)
        ll, bound = self._log_likelihood_and_bound(*xy, bound=True)
        return ll.reshape(*batch, -1), bound.reshape(*batch, -1)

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
                    quad, half, v32 = _quad_float32(g, kx, bound=need)
                else:  # certified, unreported: the probes only where they are needed
                    quad, _, v32 = _quad_float32(g, kx, bound=False)
                    ll, err = self._float32_staged(g, kx, res2, quad)
                if not need:
                    ll = _gaussian_ll(res2, _variance(g, quad), df)
                elif err is None:
                    ll, err = _ll_bound(g, res2, quad, half, df)
                if tolerance is not None:
                    over = err > tolerance
                    if over.any():
                        self._recompute(g, over, kx, res2, quad, v32, ll, err)
            else:
                ll = _gaussian_ll(res2, _variance(g, self._quad_exact(g["L_T"], kx)), df)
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
        df = self._config.df
        k_norm = torch.linalg.vector_norm(kx, dim=-1)
        ll, err = _ll_bound(g, res2, quad, _f32_half(g, quad, k_norm, g["f32_w_max"]), df)
        over = (err > self._config.variance_tolerance).any(-1)
        if over.any():
            w = _probe_w(g, kx, k_norm, over.nonzero().flatten().tolist())
            err = _ll_bound(g, res2, quad, _f32_half(g, quad, k_norm, w), df)[1]
        return ll, err

    def _recompute(self, g: dict, over, kx, res2, quad, v32, ll, err) -> None:
        """Recompute, in ``ll`` and ``err`` ``[g, M]``, the transitions ``over`` whose first bound
        exceeded the tolerance: with the float32 factor (after the rank mode), its tighter second
        bound (``_w_bound``), and exactly in float64 those still above it."""
        tolerance, df = self._config.variance_tolerance, self._config.df
        if "L32_T" in g:
            if "U_top" in g:  # the low-rank bound was too wide: the float32 factor first
                for j, rows in _rows(over):
                    s = _task(g, j)
                    kxj, r2 = kx[j: j + 1, :, rows], res2[j: j + 1, rows]
                    q, half, v = _quad_float32(s, kxj)
                    ll_, err_ = _ll_bound(s, r2, q, half, df)
                    ok = err_[0] <= tolerance
                    ll[j, rows[ok]], err[j, rows[ok]] = ll_[0, ok], err_[0, ok]
                    over[j, rows[ok]] = False
                    rest = (~ok).nonzero().flatten()
                    if len(rest):
                        self._second_bound(s, j, rows[rest], q[..., rest], v[..., rest, :],
                                           kxj[..., rest, :], r2[:, rest], over, ll, err)
            else:  # the second bound, where even its smallest value (|w'| = 0) would pass
                k_norm = torch.linalg.vector_norm(kx, dim=-1)
                floor = _ll_bound(g, res2, quad, _f32_half(
                    g, quad, k_norm, _w_bound(g, k_norm, None)), df)[1]
                for j, rows in _rows(over & (floor <= tolerance)):
                    self._second_bound(_task(g, j), j, rows, quad[j: j + 1, :, rows],
                                       v32[j: j + 1, :, rows], kx[j: j + 1, :, rows],
                                       res2[j: j + 1, rows], over, ll, err)
        if not over.any():
            return
        # Exactly, in float64, task by task; one batched solve when every transition of every
        # task is left (the same numbers, without a Python loop over the tasks).
        if over.all() and "L_T" in g:
            exact = _gaussian_ll(res2, _variance(g, self._quad_exact(g["L_T"], kx)), df)
            ll[over], err[over] = exact[over], 0.0
            return
        for j, rows in _rows(over):
            s = _task(g, j)
            L_T = self._exact_factor(g, j)
            var = _variance(s, self._quad_exact(L_T, kx[j][:, rows]).unsqueeze(0))
            ll[j, rows] = _gaussian_ll(res2[j: j + 1, rows], var, df)[0]
            err[j, rows] = 0.0

    def _second_bound(self, s, j, rows, q, v, kx, r2, over, ll, err) -> None:
        """The second float32 bound (``_w_bound``) of task j's transitions ``rows`` (q, v, kx,
        r2 theirs); those it certifies leave ``over``."""
        k_norm = torch.linalg.vector_norm(kx, dim=-1)
        w = _solve_float32(s["L32_T"], v, forward=False)
        half = _f32_half(s, q, k_norm, _w_bound(s, k_norm, w))
        ll_, err_ = _ll_bound(s, r2, q, half, self._config.df)
        ok = err_[0] <= self._config.variance_tolerance
        done = rows[ok]
        ll[j, done], err[j, done] = ll_[0, ok], err_[0, ok]
        over[j, done] = False


def _task(g: dict, j: int) -> dict:
    """Task j of a group, as a group of one (what the recomputation reads)."""
    return {k: g[k][j: j + 1] for k in g if k.startswith("f32_") or k in _TASK_KEYS}


def _rows(mask: torch.Tensor):
    """(task-in-group, row indices) where ``mask`` ``[g, M]`` is set; one sync if nowhere."""
    if not mask.any():
        return
    for j in mask.any(-1).nonzero().flatten().tolist():
        yield j, mask[j].nonzero().flatten()
