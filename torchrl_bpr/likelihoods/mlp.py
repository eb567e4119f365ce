"""Neural-network transition likelihood (paper Sec. III-B, Eq. 7-9).

Each source task j has an MLP g_j(x) fitted to its samples by mean squared error, and

    log P_j(y | x) = sum_d log N(y_d; g_jd(x), variance_jd)

with a fixed variance (paper: 0.1 on Ant, 1 on Humanoid) or, optionally, a learned one: the
maximum-likelihood variance of each output given the fitted mean (the mean squared residual;
under Student's t below, its maximum-likelihood squared scale).
Inputs and targets are standardised per task for training; the likelihood is always computed in
the raw target units, so that the n tasks' log-likelihoods stay comparable.

With ``df`` the noise is Student's t instead (``df`` degrees of freedom, squared scale
``variance``; ``df -> inf`` is the Gaussian):

    log P_j(y | x) = sum_d [log Gamma((df + 1) / 2) - log Gamma(df / 2) - log(pi df var_d) / 2
                            - (df + 1) / 2 * log(1 + (y_d - g_jd(x))^2 / (df var_d))].

Its tails are heavy: a step that some models miss by far more than the everyday errors
(Humanoid's goal bonus of 1000 predicted one step before it comes, a fall) costs them about
(df + 1) log ``|error|`` nats, where under the Gaussian it costs error^2 / (2 var). One such step
then no longer outweighs hundreds of everyday ones, nor drives the right task's belief to 0.

With ``variance="heteroscedastic"`` the network has 2 d_y outputs, a mean mu_jd(x) and a raw
log-variance r_jd(x) per output, both in the task's standardised target units, and is fitted by
the Gaussian negative log-likelihood instead of MSE. The log-variance is kept softly between
bounds (min_jd, max_jd), learned with the network or fixed, as in PETS (Chua et al. 2018):

    s_jd(x) = max_jd - softplus(max_jd - r_jd(x)),   s_jd(x) <- min_jd + softplus(s_jd(x) - min_jd),

and, with y_std_j the task's target scale (standardised y_n = (y - y_mean_j) / y_std_j),

    log P_j(y | x) = sum_d log N(y_d; y_mean_jd + y_std_jd mu_jd(x), y_std_jd^2 exp(s_jd(x)))
                   = sum_d log N(y_n,d; mu_jd(x), exp(s_jd(x))) - sum_d log y_std_jd.

With ``ensemble=E`` each task has E independently initialised networks (e = 0..E-1), each fitted
as configured, with mean m_je(x) and variance v_je(x) (the fixed or learned variance, or the
heteroscedastic one) in target units. The likelihood is the Gaussian that matches the mixture's
first two moments, as in probabilistic-ensemble model-based RL:

    mu_j(x) = 1/E sum_e m_je(x),   var_j(x) = 1/E sum_e (v_je(x) + m_je(x)^2) - mu_j(x)^2,
    log P_j(y | x) = sum_d log N(y_d; mu_jd(x), var_jd(x)).

The n networks share one architecture and are evaluated together: their weights are stacked
into ``[n, in, out]`` tensors (``[n E, in, out]`` for ensembles, task-major) and each layer is
one ``baddbmm``, not a Python loop over models or members.

This module holds the likelihood and its batched evaluation; the settings are
:mod:`~torchrl_bpr.likelihoods.mlp_config`'s, the networks' training
:mod:`~torchrl_bpr.likelihoods.mlp_fit`'s.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase

from .base import TransitionLikelihood, map_tensors
from .mlp_config import _ACTIVATIONS, _HETERO, MLPConfig
from .mlp_fit import _bounded_logvar, _fit_task, fit_mlp
from .signal import TransitionSignal

__all__ = ["MLPConfig", "MLPTransitionLikelihood", "fit_mlp"]

_LOG_2PI = math.log(2 * math.pi)


class MLPTransitionLikelihood(TransitionLikelihood):
    """MLP observation model of n source tasks, all evaluated in one batched call.

    Args:
        signal: what x and y are.
        states: one dict per task (see :func:`fit_mlp`): ``weights``/``biases`` lists (torch
            ``Linear`` layout), ``x_mean``, ``x_std``, ``y_mean``, ``y_std``, ``variance`` (or,
            heteroscedastic, ``logvar_min``, ``logvar_max``); with ``ensemble=E > 1`` the
            weights, biases, variance and bounds have a leading member dimension ``E``.

    Keyword Args:
        config: the settings (:class:`MLPConfig`; default variance 0.1, the paper's on Ant). Its
            fields are also accepted as keywords instead (``variance=1.0``), which build it.
        observation_key: tensordict key of the observation (read).
        action_key: tensordict key of the action (read).
        reward_key: tensordict key of the reward (read).
        next_observation_key: tensordict key of the next observation (read).
        out_key: tensordict key of the ``[*B, n]`` log-likelihoods (written).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_bpr.likelihoods import MLPTransitionLikelihood, TransitionSignal
        >>> sig = TransitionSignal(1, 1, targets=("next_observation",))
        >>> def data(slope):
        ...     s, a = torch.randn(500, 1), torch.randn(500, 1)
        ...     return TensorDict(observation=s, action=a,
        ...                       next=TensorDict(observation=s + slope * a, batch_size=[500]),
        ...                       batch_size=[500])
        >>> nn_model = MLPTransitionLikelihood.from_datasets(
        ...     sig, [data(1.0), data(-1.0)], num_cells=(32,), steps=300)
        >>> step = TensorDict(observation=torch.zeros(1), action=torch.ones(1),
        ...                   next=TensorDict(observation=torch.ones(1)))
        >>> nn_model.log_likelihood(step).argmax().item()
        0

        An ensemble of 3 heteroscedastic networks per task: 6 networks, evaluated together.

        >>> pe = MLPTransitionLikelihood.from_datasets(
        ...     sig, [data(1.0), data(-1.0)], num_cells=(32,), steps=300,
        ...     variance="heteroscedastic", ensemble=3)
        >>> pe._stacked["wt"][0].shape
        torch.Size([6, 2, 32])
        >>> pe.log_likelihood(step).argmax().item()
        0
        >>> mean, var = pe.predict_moments(torch.tensor([[0.0, 1.0]]))
        >>> mean.shape, bool((var > 0).all())
        (torch.Size([2, 1, 1]), True)
    """

    kind = "mlp"
    config_class = MLPConfig
    scoring_fields = ("df",)

    def __init__(
        self,
        signal: TransitionSignal,
        states: Sequence[dict],
        *,
        config: MLPConfig | None = None,
        **kwargs,
    ):
        config, keys = self._split_settings(config, kwargs)
        super().__init__(signal, **keys)
        self._config = config
        self._act = _ACTIVATIONS[config.activation][1]
        self._hetero = config.variance == _HETERO
        # The paper's model (one network, fixed or learned variance) keeps its own evaluation:
        # its numbers stay those of the libraries fitted before ensembles existed.
        self._plain = config.ensemble == 1 and not self._hetero
        self._check_not_empty(states)
        self._stacked: dict[str, list[torch.Tensor] | torch.Tensor] | None = None
        for state in states:
            self._add(state)

    @classmethod
    def from_datasets(
        cls, signal: TransitionSignal, datasets: Sequence[TensorDictBase], *,
        config: MLPConfig | None = None, **kwargs,
    ) -> MLPTransitionLikelihood:
        """Fit one MLP per transition dataset (batch ``[N_j]``).

        The fits run on the datasets' device (``[d.to("cuda") for d in datasets]`` fits on a
        GPU) and the module is built there; ``.to("cpu")`` moves it back.
        """
        cls._check_not_empty(datasets)
        config, keys = cls._split_settings(config, kwargs)
        states = [_fit_task(signal, d, config, keys) for d in datasets]
        return cls(signal, states, config=config, **keys)

    def fit_task(self, dataset: TensorDictBase) -> dict:
        """The task state of a new source task fitted on its transitions."""
        return _fit_task(self.signal, dataset, self._config, self.transition_keys)

    def expand(self, model) -> MLPTransitionLikelihood:
        state = model if isinstance(model, dict) else self.fit_task(model)
        self._add(state)
        return self

    def _check_state(self, state: dict) -> dict:
        config, hetero, members = self._config, self._hetero, self._config.ensemble
        # A state of another noise model would otherwise fail on a missing key or a shape.
        if hetero and "logvar_max" not in state and "variance" in state:
            raise ValueError(
                "MLP task state is of a network with a fixed or learned variance (it holds "
                "'variance'); this module has variance='heteroscedastic', whose states hold "
                "'logvar_min'/'logvar_max'")
        if not hetero and "logvar_max" in state:
            raise ValueError(
                "MLP task state is of a heteroscedastic network (it holds 'logvar_min'/"
                f"'logvar_max'); this module has variance={config.variance!r}")
        noise = ("logvar_min", "logvar_max") if hetero else ("variance",)
        missing = [k for k in ("weights", "biases", "x_mean", "x_std", "y_mean", "y_std", *noise)
                   if k not in state]
        if missing:
            raise KeyError(f"MLP task state lacks {missing}")
        sig, cells = self.signal, config.num_cells
        sizes = [sig.input_dim, *cells, sig.target_dim * (2 if hetero else 1)]
        lead = (members,) if members > 1 else ()
        weights = [torch.as_tensor(w, dtype=torch.float32) for w in state["weights"]]
        biases = [torch.as_tensor(b, dtype=torch.float32) for b in state["biases"]]
        expected = [(*lead, o, i) for i, o in zip(sizes[:-1], sizes[1:])]
        if [tuple(w.shape) for w in weights] != expected or [tuple(b.shape) for b in biases] != [
            e[:-1] for e in expected
        ]:
            layout = [f"ensemble={members}: [{members}, out, in] per layer" if members > 1
                      else "one network: [out, in] per layer"]
            if hetero:
                layout.append("heteroscedastic: a mean and a log-variance per output")
            raise ValueError(
                f"MLP task weights have shapes {[tuple(w.shape) for w in weights]}; this module's "
                f"architecture {sizes} ({'; '.join(layout)}) needs {expected}"
            )
        out = {"weights": weights, "biases": biases}
        for k, dim in (("x_mean", sig.input_dim), ("x_std", sig.input_dim),
                       ("y_mean", sig.target_dim), ("y_std", sig.target_dim)):
            v = torch.as_tensor(state[k], dtype=torch.float32).reshape(-1)
            if v.numel() != dim:
                raise ValueError(f"MLP task {k} has {v.numel()} entries, expected {dim}")
            out[k] = v
        for k in noise:
            v = torch.as_tensor(state[k], dtype=torch.float32)
            if members == 1:
                v = v.reshape(-1)
                if v.numel() != sig.target_dim:
                    raise ValueError(
                        f"MLP task {k} has {v.numel()} entries, expected {sig.target_dim}")
            elif tuple(v.shape) != (members, sig.target_dim):
                raise ValueError(f"MLP task {k} has shape {tuple(v.shape)}; ensemble={members} "
                                 f"needs ({members}, {sig.target_dim}), a row per member")
            out[k] = v
        if not (out["x_std"] > 0).all() or ("variance" in out and not (out["variance"] > 0).all()):
            raise ValueError("MLP task variance and x_std must be positive")
        if hetero and not all(torch.isfinite(out[k]).all() for k in noise):
            raise ValueError("MLP task log-variance bounds must be finite")
        return out

    def _add(self, state: dict) -> None:
        state = self._check_state(self._to_device(state))
        self._add_task_state(state)
        self._stack(state)

    def _rebuild(self) -> None:
        self._stacked = None
        for index in range(self.num_tasks):
            self._stack(self._check_state(self._state(index)))

    def _apply_to_cache(self, fn) -> None:
        self._stacked = map_tensors(fn, self._stacked)

    def _stack(self, state: dict) -> None:
        """Append a checked task state's evaluation tensors to the stacked ones."""
        if self._plain:
            new = {k: [t.unsqueeze(0) for t in v] if isinstance(v, list) else v.unsqueeze(0)
                   for k, v in _evaluation_tensors(state, self._config.df).items()}
        else:
            # The task's E members side by side (task-major: task j's are rows jE..jE+E-1).
            members = [_member_tensors(_member(state, e, self._config.ensemble), self._hetero)
                       for e in range(self._config.ensemble)]
            new = {k: [torch.stack([m[k][i] for m in members]) for i in range(len(v))]
                   if isinstance(v, list) else torch.stack([m[k] for m in members])
                   for k, v in members[0].items()}
        if self._stacked is None:
            self._stacked = new
            return
        for k, v in new.items():
            if isinstance(v, list):
                self._stacked[k] = [torch.cat([a, t]).contiguous() for a, t in zip(self._stacked[k], v)]
            else:
                self._stacked[k] = torch.cat([self._stacked[k], v])

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    def task_state(self, index: int) -> dict:
        s = self._state(index)
        return {k: ([t.clone() for t in v] if isinstance(v, list) else v.clone()) for k, v in s.items()}

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The last hidden layer of every network: ``[n E, M, h]`` (``x`` if none)."""
        s = self._stacked
        h = x.float().unsqueeze(0).expand(s["wt"][0].shape[0], -1, -1)
        for wt, b in zip(s["wt"][:-1], s["b"][:-1]):
            h = self._act(torch.baddbmm(b, h, wt))
        return h

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted mean of y under every task's model: ``[n, M, target_dim]`` (an ensemble's:
        the mean of its members' means)."""
        if self._plain:
            return self._last_layer(self._stacked["b"][-1], self._hidden(x))
        return self._moments(x)[0]

    def predict_moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance of y under every task's Gaussian, in target units: two
        ``[n, M, target_dim]`` tensors (for an ensemble the moment-matched mixture's; module
        docstring). Student's t (``df``) reports its squared scale as the variance."""
        if self._plain:
            mean = self.predict(x)
            var = torch.stack([self._state(j)["variance"]
                               for j in range(self.num_tasks)])[:, None]
            return mean, var.expand_as(mean)
        mean, log_var = self._moments(x)
        return mean, log_var.exp().expand_as(mean)

    def _member_moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's mean and log-variance of y in target units: ``[n, E, M, d]`` (the
        log-variance ``[n, E, 1, d]`` where it does not depend on x)."""
        s, d = self._stacked, self.signal.target_dim
        out = self._last_layer(s["b"][-1], self._hidden(x))  # [n E, M, d], heteroscedastic 2 d
        if self._hetero:
            mean = out[..., :d]
            log_var = _bounded_logvar(out[..., d:], s["logvar_min"], s["logvar_max"]) + s["log_y_var"]
        else:
            mean, log_var = out, s["log_var"]
        shape = (self.num_tasks, self._config.ensemble)
        return mean.reshape(*shape, *mean.shape[1:]), log_var.reshape(*shape, *log_var.shape[1:])

    def _moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance of every task's Gaussian: ``[n, M, d]`` (the log-variance
        ``[n, 1, d]`` where it does not depend on x)."""
        mean, log_var = self._member_moments(x)
        if self._config.ensemble == 1:
            return mean[:, 0], log_var[:, 0]
        # var = 1/E sum_e (v_e + m_e^2) - mu^2, as 1/E sum_e v_e + 1/E sum_e (m_e - mu)^2: the
        # same number, without subtracting two large terms (a mean of 1000 has m^2 = 1e6, where
        # float32 keeps no variance of 0.01).
        mu = mean.mean(1)
        var = log_var.exp().mean(1) + (mean - mu.unsqueeze(1)).square().mean(1)
        return mu, var.log()

    def _last_layer(self, c: torch.Tensor, h: torch.Tensor, sign: int = 1) -> torch.Tensor:
        """``c + sign * h @ W_last``, every task at once."""
        wt = self._stacked["wt"][-1]
        if wt.shape[-1] == 1:
            # One output: a matrix-vector product, whose BLAS path for one task differs from a
            # batch's; the elementwise form keeps every task's numbers independent of how many
            # tasks the library holds.
            return c + sign * (h * wt.mT).sum(-1, keepdim=True)
        return torch.baddbmm(c, h, wt, alpha=sign)

    def _log_likelihood_xy(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        # Per step this is the whole cost of the NN belief update, so it is kept to a few batched
        # ops: the residual y - g(x) comes out of the last layer with the bias folded into y, and
        # the noise's constants are precomputed (_evaluation_tensors).
        if not self._plain:
            mean, log_var = self._moments(x)
            z = (y.float().unsqueeze(0) - mean).square() * torch.exp(-log_var)
            return (-0.5 * (z + log_var + _LOG_2PI)).sum(-1).mT.double()  # [M, n]
        s = self._stacked
        residual = self._last_layer(y.float().unsqueeze(0) - s["b"][-1], self._hidden(x), -1)
        if self._config.df is None:
            log_lik = (residual.square() * s["neg_half_precision"]).sum(-1) + s["log_norm"]
        else:
            log_lik = (torch.log1p(residual.square() * s["inv_df_var"])
                       * s["neg_half_df1"]).sum(-1) + s["log_norm"]
        return log_lik.mT.double()  # [M, n]

    _dtype = torch.float32


def _evaluation_tensors(state: dict, df: float | None = None) -> dict:
    """One task's network in the form it is evaluated in: the input standardisation folded into
    the first layer, the output scaling into the last (``W' = W / x_std``, ``b' = b - W' x_mean``;
    ``W' <- y_std W'``, ``b' <- y_std b' + y_mean``), weights as ``[in, out]``; and the noise's
    constants: the log normaliser and ``-1 / (2 var)`` for the Gaussian; for Student's t
    (``df``) the log normaliser, ``-(df + 1) / 2`` and ``1 / (df var)``.

    Folding is per task, so a task's numbers do not depend on how many tasks the library holds.
    """
    wt, b = _folded(state, state["y_std"], state["y_mean"])
    var = state["variance"].double()
    out = {"wt": wt, "b": b}
    if df is None:
        log_norm = -0.5 * (var.numel() * _LOG_2PI + var.log().sum())
        out["neg_half_precision"] = (-0.5 / var).float().reshape(1, -1)
    else:
        log_norm = var.numel() * (math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) - 0.5 * (
            var.numel() * math.log(math.pi * df) + var.log().sum())
        out["neg_half_df1"] = torch.full((1, var.numel()), -(df + 1) / 2, device=var.device)
        out["inv_df_var"] = (1.0 / (df * var)).float().reshape(1, -1)
    out["log_norm"] = log_norm.float().reshape(1)
    return out


def _folded(state: dict, out_scale: torch.Tensor, out_shift: torch.Tensor) -> tuple[list, list]:
    """A network's layers with the input standardisation folded into the first and
    ``out_scale * out + out_shift`` into the last: weights ``[in, out]``, biases ``[1, out]``."""
    wt = [w.mT.clone() for w in state["weights"]]
    b = [v.clone() for v in state["biases"]]
    wt[0] = wt[0] / state["x_std"][:, None]
    b[0] = b[0] - state["x_mean"] @ wt[0]
    wt[-1] = wt[-1] * out_scale
    b[-1] = b[-1] * out_scale + out_shift
    return [t.contiguous() for t in wt], [t.reshape(1, -1) for t in b]


def _member(state: dict, e: int, members: int) -> dict:
    """Member ``e`` of a checked task state, in the layout of one network."""
    if members == 1:
        return state
    return {k: [t[e] for t in v] if isinstance(v, list)
            else v[e] if k in ("variance", "logvar_min", "logvar_max") else v
            for k, v in state.items()}


def _member_tensors(member: dict, hetero: bool) -> dict:
    """One member's network as :meth:`MLPTransitionLikelihood._member_moments` evaluates it:
    folded as in :func:`_evaluation_tensors`, but only the mean outputs are scaled to target
    units; the raw log-variances stay standardised, for the bounds are in those units, and the
    scale enters as ``log y_std^2``. Fixed or learned variance: its log, ``[1, d]``."""
    y_std, y_mean = member["y_std"], member["y_mean"]
    if hetero:
        wt, b = _folded(member, torch.cat([y_std, torch.ones_like(y_std)]),
                        torch.cat([y_mean, torch.zeros_like(y_mean)]))
        return {"wt": wt, "b": b, "logvar_min": member["logvar_min"].reshape(1, -1),
                "logvar_max": member["logvar_max"].reshape(1, -1),
                "log_y_var": (2 * y_std.log()).reshape(1, -1)}
    wt, b = _folded(member, y_std, y_mean)
    return {"wt": wt, "b": b, "log_var": member["variance"].log().reshape(1, -1)}
