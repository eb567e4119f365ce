"""Neural-network transition likelihood (paper Sec. III-B, Eq. 7-9).

Each source task j has an MLP g_j(x) fitted to its samples by mean squared error, and

    log P_j(y | x) = sum_d log N(y_d; g_jd(x), variance_jd)

with a fixed variance (paper: 0.1 on Ant, 1 on Humanoid) or, optionally, a learned one: the
maximum-likelihood variance of each output given the fitted mean (the mean squared residual).
Inputs and targets are standardised per task for training; the likelihood is always computed in
the raw target units, so that the n tasks' log-likelihoods stay comparable.

With ``df`` the noise is Student's t instead (``df`` degrees of freedom, squared scale
``variance``; ``df -> inf`` is the Gaussian):

    log P_j(y | x) = sum_d [log Gamma((df + 1) / 2) - log Gamma(df / 2) - log(pi df var_d) / 2
                            - (df + 1) / 2 * log(1 + (y_d - g_jd(x))^2 / (df var_d))].

Its tails are heavy: a step that some models miss by far more than the everyday errors
(Humanoid's goal bonus of 1000 predicted one step before it comes, a fall) costs them about
(df + 1) log |error| nats, where under the Gaussian it costs error^2 / (2 var). One such step
then no longer outweighs hundreds of everyday ones, nor drives the right task's belief to 0.

The n networks share one architecture and are evaluated together: their weights are stacked
into ``[n, in, out]`` tensors and each layer is one ``baddbmm``, not a Python loop over models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP

from .._config import Config
from .base import TransitionLikelihood, _split_keys
from .signal import TransitionSignal

_ACTIVATIONS = {"relu": (nn.ReLU, torch.relu), "tanh": (nn.Tanh, torch.tanh),
                "elu": (nn.ELU, nn.functional.elu)}
_LOG_2PI = math.log(2 * math.pi)


def _standardise(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and scale; a feature (near) constant in the data keeps scale 1.

    A task's data can hold features that never vary: the goal, which is in the MuJoCo
    observations, or contact forces of bodies that never touch anything. Dividing by their
    ~0 std would blow up any other value by 1e6 (log-likelihoods of -1e12 on the other tasks'
    data), so, as scikit-learn's StandardScaler, such features are only centred.
    """
    std = t.std(0, unbiased=False)
    return t.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))


def _check_noise(huber_delta, variance, df) -> None:
    if huber_delta is not None and not float(huber_delta) > 0:
        raise ValueError(f"huber_delta must be positive, got {huber_delta!r}")
    if variance != "learned" and (isinstance(variance, str) or not float(variance) > 0):
        raise ValueError(f"variance must be positive or 'learned', got {variance!r}")
    if df is None:
        return
    if not float(df) > 0:
        raise ValueError(f"df (Student's t degrees of freedom) must be positive, got {df!r}")
    if variance == "learned":
        raise ValueError(
            "variance='learned' is the Gaussian's maximum-likelihood variance (the mean squared "
            "residual); with df give a fixed squared scale for Student's t"
        )


@dataclass(frozen=True)
class MLPConfig(Config):
    """Settings of :class:`MLPTransitionLikelihood`: how tasks added from data are fitted
    (:func:`fit_mlp`; all tasks share the architecture) and the noise of the likelihood.

    Examples:
        >>> MLPConfig(variance=1.0, num_cells=[64, 64]).to_dict()["num_cells"]
        [64, 64]
        >>> MLPConfig.from_dict({"variance": "learned"}).variance
        'learned'
    """

    num_cells: tuple[int, ...] = (256, 256)
    """Hidden-layer widths of every task's MLP."""
    activation: str = "relu"
    """Hidden activation: ``"relu"``, ``"tanh"`` or ``"elu"``."""
    variance: float | str = 0.1
    """xi^2, the fixed Gaussian variance of every output (paper: 0.1 on Ant, 1 on Humanoid), the
    squared scale of Student's t with ``df``, or ``"learned"``: the mean squared residual of each
    output on the training data (the Gaussian's maximum-likelihood variance; not with ``df``)."""
    steps: int = 2000
    """Adam updates of a task's fit (counted in updates, not epochs)."""
    batch_size: int = 256
    """Transitions per update."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    seed: int = 0
    """Seeds a task's initial weights and minibatch order."""
    huber_delta: float | None = None
    """``None``: fit by MSE (the paper). A number (targets' units): fit by the Huber loss with
    this threshold, so that rare huge targets (Humanoid's goal bonus) stop dominating the fit."""
    df: float | None = None
    """``None``: Gaussian noise of ``variance`` (the paper). A number: Student's t noise with
    ``df`` degrees of freedom (module docstring), for rewards with rare huge values."""
    fit_episode_ends: bool = True
    """Fit on every transition, or, ``False``, leave out those that end an episode
    (``("next", "done")``). Humanoid's goal bonus comes only on such a step: fitted without them,
    a model predicts the everyday reward also inside its own goal region, which a target task
    with a farther goal crosses without a bonus, instead of a bonus of 1000 that does not come."""

    def __post_init__(self) -> None:
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"unknown activation {self.activation!r}; choose from {sorted(_ACTIVATIONS)}")
        _check_noise(self.huber_delta, self.variance, self.df)
        # Plain Python values (a tuple of widths, floats): the manifest is JSON and the config
        # is hashable.
        normal = dict(
            num_cells=tuple(int(c) for c in self.num_cells),
            variance=self.variance if self.variance == "learned" else float(self.variance),
            steps=int(self.steps), batch_size=int(self.batch_size), lr=float(self.lr),
            weight_decay=float(self.weight_decay), seed=int(self.seed),
            huber_delta=None if self.huber_delta is None else float(self.huber_delta),
            df=None if self.df is None else float(self.df),
            fit_episode_ends=bool(self.fit_episode_ends),
        )
        for name, value in normal.items():
            object.__setattr__(self, name, value)


def _loss(error: torch.Tensor, delta: torch.Tensor | None) -> torch.Tensor:
    if delta is None:
        return error.square().mean()
    size = error.abs()
    return torch.where(size <= delta, 0.5 * error.square(), delta * (size - 0.5 * delta)).mean()


def fit_mlp(
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    num_cells: Sequence[int] = MLPConfig.num_cells,
    activation: str = MLPConfig.activation,
    variance: float | str = MLPConfig.variance,
    steps: int = MLPConfig.steps,
    batch_size: int = MLPConfig.batch_size,
    lr: float = MLPConfig.lr,
    weight_decay: float = MLPConfig.weight_decay,
    seed: int = MLPConfig.seed,
    huber_delta: float | None = MLPConfig.huber_delta,
) -> dict:
    """Fit one task's MLP by MSE (``steps`` Adam updates on shuffled minibatches) and return
    its task state. The budget is counted in updates, not epochs, so that it means the same
    for 1k and 100k samples.

    ``huber_delta`` (in the targets' units) fits by the Huber loss instead: quadratic within
    ``huber_delta`` of the target, linear beyond. Rare huge targets (Humanoid's goal bonus of
    1000 in ~0.5% of the rewards) then stop dominating the fit, which MSE spends on them while
    the everyday rewards, whose differences tell the tasks apart, stay fitted only to ~1.

    ``variance`` is the fixed Gaussian variance (with ``df``: Student's t squared scale) or
    ``"learned"`` (mean squared residual per output on the training data, floored at 1e-6: the
    Gaussian's maximum-likelihood variance, so not with Student's t ``df`` of
    :class:`MLPTransitionLikelihood`, which shapes only the likelihood, not the fit).
    """
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose from {sorted(_ACTIVATIONS)}")
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] == 0:
        raise ValueError(f"fit_mlp needs x [N, dx] and y [N, dy], got {tuple(x.shape)}, {tuple(y.shape)}")
    if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
        raise ValueError("MLP training data contains NaN or inf")
    x, y = x.float(), y.float()
    generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = MLP(in_features=x.shape[1], out_features=y.shape[1], num_cells=list(num_cells),
                  activation_class=_ACTIVATIONS[activation][0])
    x_mean, x_std = _standardise(x)
    y_mean, y_std = _standardise(y)
    xn, yn = (x - x_mean) / x_std, (y - y_mean) / y_std
    _check_noise(huber_delta, variance, None)
    delta = None if huber_delta is None else float(huber_delta) / y_std  # standardised units
    optim = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    n, done = x.shape[0], 0
    while done < steps:
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, batch_size):
            idx = order[start:start + batch_size]
            loss = _loss(net(xn[idx]) - yn[idx], delta)
            optim.zero_grad()
            loss.backward()
            optim.step()
            done += 1
            if done == steps:
                break
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    state = {
        "weights": [m.weight.detach().clone() for m in linears],
        "biases": [m.bias.detach().clone() for m in linears],
        "x_mean": x_mean, "x_std": x_std, "y_mean": y_mean, "y_std": y_std,
    }
    if variance == "learned":
        with torch.no_grad():
            residual = net(xn) * y_std + y_mean - y
        state["variance"] = residual.square().mean(0).clamp_min(1e-6)
    else:
        state["variance"] = torch.full((y.shape[1],), float(variance))
    return state


class MLPTransitionLikelihood(TransitionLikelihood):
    """MLP observation model of n source tasks, all evaluated in one batched call.

    Args:
        signal: what x and y are.
        states: one dict per task (see :func:`fit_mlp`): ``weights``/``biases`` lists (torch
            ``Linear`` layout), ``x_mean``, ``x_std``, ``y_mean``, ``y_std``, ``variance``.

    Keyword Args:
        config: the settings (:class:`MLPConfig`; default variance 0.1, the paper's on Ant). Its
            fields are also accepted as keywords instead (``variance=1.0``), which build it.
        observation_key, action_key, reward_key, next_observation_key, out_key: tensordict keys.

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
    """

    kind = "mlp"
    config_class = MLPConfig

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
        self._check_not_empty(states)
        self._states: list[dict] = []
        self._stacked: dict[str, list[torch.Tensor] | torch.Tensor] | None = None
        for state in states:
            self._add(state)

    @classmethod
    def from_datasets(
        cls, signal: TransitionSignal, datasets: Sequence[TensorDictBase], *,
        config: MLPConfig | None = None, **kwargs,
    ) -> MLPTransitionLikelihood:
        """Fit one MLP per transition dataset (batch ``[N_j]``)."""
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
        missing = [k for k in ("weights", "biases", "x_mean", "x_std", "y_mean", "y_std",
                               "variance") if k not in state]
        if missing:
            raise KeyError(f"MLP task state lacks {missing}")
        sig, cells = self.signal, self._config.num_cells
        sizes = [sig.input_dim, *cells, sig.target_dim]
        weights = [torch.as_tensor(w, dtype=torch.float32) for w in state["weights"]]
        biases = [torch.as_tensor(b, dtype=torch.float32) for b in state["biases"]]
        expected = [(o, i) for i, o in zip(sizes[:-1], sizes[1:])]
        if [tuple(w.shape) for w in weights] != expected or [tuple(b.shape) for b in biases] != [
            (o,) for o, _ in expected
        ]:
            raise ValueError(
                f"MLP task weights have shapes {[tuple(w.shape) for w in weights]}; this module's "
                f"architecture {sizes} needs {expected}"
            )
        out = {"weights": weights, "biases": biases}
        for k, dim in (("x_mean", sig.input_dim), ("x_std", sig.input_dim),
                       ("y_mean", sig.target_dim), ("y_std", sig.target_dim),
                       ("variance", sig.target_dim)):
            v = torch.as_tensor(state[k], dtype=torch.float32).reshape(-1)
            if v.numel() != dim:
                raise ValueError(f"MLP task {k} has {v.numel()} entries, expected {dim}")
            out[k] = v
        if not (out["variance"] > 0).all() or not (out["x_std"] > 0).all():
            raise ValueError("MLP task variance and x_std must be positive")
        return out

    def _add(self, state: dict) -> None:
        state = self._check_state(state)
        self._states.append(state)
        new = {k: [t.unsqueeze(0) for t in v] if isinstance(v, list) else v.unsqueeze(0)
               for k, v in _evaluation_tensors(state, self._config.df).items()}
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
        return len(self._states)

    def task_state(self, index: int) -> dict:
        s = self._states[index]
        return {k: ([t.clone() for t in v] if isinstance(v, list) else v.clone()) for k, v in s.items()}

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The last hidden layer of every task's network: ``[n, M, h]`` (``x`` if none)."""
        s = self._stacked
        h = x.float().unsqueeze(0).expand(self.num_tasks, -1, -1)
        for wt, b in zip(s["wt"][:-1], s["b"][:-1]):
            h = self._act(torch.baddbmm(b, h, wt))
        return h

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted mean of y under every task's network: ``[n, M, target_dim]``."""
        return self._last_layer(self._stacked["b"][-1], self._hidden(x))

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
    wt = [w.mT.clone() for w in state["weights"]]
    b = [v.clone() for v in state["biases"]]
    wt[0] = wt[0] / state["x_std"][:, None]
    b[0] = b[0] - state["x_mean"] @ wt[0]
    wt[-1] = wt[-1] * state["y_std"]
    b[-1] = b[-1] * state["y_std"] + state["y_mean"]
    var = state["variance"].double()
    out = {"wt": [t.contiguous() for t in wt], "b": [t.reshape(1, -1) for t in b]}  # [in, out]
    if df is None:
        log_norm = -0.5 * (var.numel() * _LOG_2PI + var.log().sum())
        out["neg_half_precision"] = (-0.5 / var).float().reshape(1, -1)
    else:
        log_norm = var.numel() * (math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) - 0.5 * (
            var.numel() * math.log(math.pi * df) + var.log().sum())
        out["neg_half_df1"] = torch.full((1, var.numel()), -(df + 1) / 2)
        out["inv_df_var"] = (1.0 / (df * var)).float().reshape(1, -1)
    out["log_norm"] = log_norm.float().reshape(1)
    return out


def _fit_rows(dataset: TensorDictBase, fit_episode_ends: bool) -> TensorDictBase:
    """The transitions a task's network is fitted on: all, or those that do not end an episode."""
    if fit_episode_ends:
        return dataset
    done = dataset.get(("next", "done"), None)
    if done is None:
        raise KeyError("fit_episode_ends=False needs the transitions' ('next', 'done') entry")
    keep = ~done.reshape(dataset.shape[0], -1).any(-1)
    if not keep.any():
        raise ValueError("every transition ends an episode: nothing left to fit on")
    return dataset[keep]



def _fit_task(signal: TransitionSignal, dataset: TensorDictBase, config: MLPConfig,
              keys: dict) -> dict:
    """A task state fitted on ``dataset`` (read from ``keys``) with the settings of ``config``."""
    fit_args = {k: getattr(config, k) for k in _FIT_ARGS}
    rows = _fit_rows(dataset, config.fit_episode_ends)
    return fit_mlp(*signal.split(rows, **_split_keys(keys)), **fit_args)


#: The settings of :class:`MLPConfig` that :func:`fit_mlp` takes.
_FIT_ARGS = ("num_cells", "activation", "variance", "steps", "batch_size", "lr", "weight_decay",
             "seed", "huber_delta")
