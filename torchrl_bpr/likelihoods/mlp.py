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
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP

from .._config import Config
from .base import TransitionLikelihood, _split_keys, map_tensors, standardisation
from .signal import TransitionSignal

_ACTIVATIONS = {"relu": (nn.ReLU, torch.relu), "tanh": (nn.Tanh, torch.tanh),
                "elu": (nn.ELU, nn.functional.elu)}
_LOG_2PI = math.log(2 * math.pi)
_HETERO = "heteroscedastic"
#: PETS' weight of the learned log-variance bounds' penalty 0.01 (sum max - sum min): it pulls
#: max down and min up, so that the bounds close in on the log-variances the data needs instead
#: of drifting apart wherever no output reaches them.
_BOUNDS_PENALTY = 0.01


def _check_noise(huber_delta, variance, df, ensemble=1, logvar_bounds=(-10.0, 0.5)) -> None:
    if huber_delta is not None and not float(huber_delta) > 0:
        raise ValueError(f"huber_delta must be positive, got {huber_delta!r}")
    if variance not in ("learned", _HETERO) and (
            isinstance(variance, str) or not float(variance) > 0):
        raise ValueError(
            f"variance must be positive, 'learned' or 'heteroscedastic', got {variance!r}")
    if isinstance(ensemble, bool) or not isinstance(ensemble, numbers.Real) or not (
            float(ensemble).is_integer() and ensemble >= 1):
        raise ValueError(f"ensemble (networks per task) must be an integer >= 1, got {ensemble!r}")
    bounds = tuple(logvar_bounds)
    if len(bounds) != 2 or not all(math.isfinite(float(b)) for b in bounds) or not (
            float(bounds[0]) < float(bounds[1])):
        raise ValueError(
            f"logvar_bounds must be two finite numbers (min, max) with min < max, got {logvar_bounds!r}")
    if variance == _HETERO and huber_delta is not None:
        raise ValueError(
            "variance='heteroscedastic' is fitted by the Gaussian negative log-likelihood, which "
            "huber_delta would replace by the Huber loss; give one of them, not both")
    if df is None:
        return
    if not float(df) > 0:
        raise ValueError(f"df (Student's t degrees of freedom) must be positive, got {df!r}")
    if variance == "learned":
        raise ValueError(
            "variance='learned' is the Gaussian's maximum-likelihood variance (the mean squared "
            "residual); with df give a fixed squared scale for Student's t"
        )
    if variance == _HETERO:
        raise ValueError(
            "variance='heteroscedastic' is a Gaussian whose variance the network predicts; "
            "Student's t (df) does not combine with it")
    if ensemble > 1:
        raise ValueError(
            "an ensemble's likelihood is the moment-matched Gaussian of its members; Student's t "
            "(df) needs ensemble=1")


@dataclass(frozen=True)
class MLPConfig(Config):
    """Settings of :class:`MLPTransitionLikelihood`: how tasks added from data are fitted
    (:func:`fit_mlp`; all tasks share the architecture) and the noise of the likelihood.

    Examples:
        >>> MLPConfig(variance=1.0, num_cells=[64, 64]).to_dict()["num_cells"]
        [64, 64]
        >>> MLPConfig.from_dict({"variance": "learned"}).variance
        'learned'
        >>> MLPConfig(variance="heteroscedastic", ensemble=5).to_dict()["logvar_bounds"]
        [-10.0, 0.5]
        >>> MLPConfig(variance="heteroscedastic", df=3.0)
        Traceback (most recent call last):
        ...
        ValueError: variance='heteroscedastic' is a Gaussian ...; Student's t (df) does not ...
    """

    num_cells: tuple[int, ...] = (256, 256)
    """Hidden-layer widths of every task's MLP."""
    activation: str = "relu"
    """The hidden activation, ``"relu"``, ``"tanh"`` or ``"elu"``."""
    variance: float | str = 0.1
    """xi^2, the fixed Gaussian variance of every output (the paper's 0.1 on Ant, 1 on Humanoid),
    the squared scale of Student's t with ``df``, ``"learned"``: the mean squared residual of each
    output on the training data (the Gaussian's maximum-likelihood variance; not with ``df``), or
    ``"heteroscedastic"``: the network also predicts a log-variance per output and is fitted by the
    Gaussian negative log-likelihood (module docstring; not with ``df`` or ``huber_delta``)."""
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
    ensemble: int = 1
    """E, the networks per task, initialised with seeds ``seed + e`` and fitted on their own
    minibatch orders; the likelihood is their mixture's moment-matched Gaussian (module
    docstring; not with ``df``). 1: one network, the paper."""
    logvar_bounds: tuple[float, float] = (-10.0, 0.5)
    """With ``variance="heteroscedastic"``: (min, max) of the soft bounds on each output's
    log-variance, in standardised target units, where the targets have variance 1 (log 0):
    PETS' initial values. With ``learn_logvar_bounds`` these are the starting points."""
    learn_logvar_bounds: bool = True
    """Fit the log-variance bounds with the network (PETS, with its penalty of 0.01 times
    sum max - sum min) or keep ``logvar_bounds`` fixed."""

    def __post_init__(self) -> None:
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"unknown activation {self.activation!r}; choose from {sorted(_ACTIVATIONS)}")
        _check_noise(self.huber_delta, self.variance, self.df, self.ensemble, self.logvar_bounds)
        # Plain Python values (a tuple of widths, floats): the manifest is JSON and the config
        # is hashable.
        normal = dict(
            num_cells=tuple(int(c) for c in self.num_cells),
            variance=self.variance if isinstance(self.variance, str) else float(self.variance),
            steps=int(self.steps), batch_size=int(self.batch_size), lr=float(self.lr),
            weight_decay=float(self.weight_decay), seed=int(self.seed),
            huber_delta=None if self.huber_delta is None else float(self.huber_delta),
            df=None if self.df is None else float(self.df),
            fit_episode_ends=bool(self.fit_episode_ends), ensemble=int(self.ensemble),
            logvar_bounds=tuple(float(b) for b in self.logvar_bounds),
            learn_logvar_bounds=bool(self.learn_logvar_bounds),
        )
        for name, value in normal.items():
            object.__setattr__(self, name, value)


def _loss(error: torch.Tensor, delta: torch.Tensor | None) -> torch.Tensor:
    if delta is None:
        return error.square().mean()
    size = error.abs()
    return torch.where(size <= delta, 0.5 * error.square(), delta * (size - 0.5 * delta)).mean()


def _bounded_logvar(raw: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """PETS' soft bounds on a log-variance: smooth, so the gradient never vanishes at a clamp."""
    logvar = high - nn.functional.softplus(high - raw)
    return low + nn.functional.softplus(logvar - low)


def _raw_logvar_for(target: float, low: float, high: float) -> float:
    """The raw output that :func:`_bounded_logvar` maps to ``target`` (in (low, high)): both
    softplus steps inverted, ``softplus^-1(z) = log(expm1(z))``."""
    upper = low + math.log(math.expm1(target - low))
    return high - math.log(math.expm1(high - upper))


def _gaussian_nll(out: torch.Tensor, target: torch.Tensor, low: torch.Tensor,
                  high: torch.Tensor) -> torch.Tensor:
    """PETS' loss of a heteroscedastic network: per output ``(y - mu)^2 / var + log var`` (twice
    the Gaussian negative log-likelihood, less its constant), averaged."""
    mean, raw = out.chunk(2, dim=-1)
    logvar = _bounded_logvar(raw, low, high)
    return ((mean - target).square() * torch.exp(-logvar) + logvar).mean()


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
    ensemble: int = MLPConfig.ensemble,
    logvar_bounds: tuple[float, float] = MLPConfig.logvar_bounds,
    learn_logvar_bounds: bool = MLPConfig.learn_logvar_bounds,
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

    ``"heteroscedastic"``: the network has 2 d_y outputs (means, then raw log-variances, in
    standardised units) and is fitted by PETS' loss ``mean((y - mu)^2 / var + log var)`` (twice
    the Gaussian negative log-likelihood, less a constant), plus, with ``learn_logvar_bounds``,
    ``0.01 (sum max - sum min)`` for the bounds (module docstring), which start at
    ``logvar_bounds`` and take no weight decay. The log-variance outputs' biases start where the
    bounded log-variance is 0, the standardised targets' variance: what a network that has learned
    nothing should say.

    ``ensemble=E`` fits E networks, member e with seed ``seed + e`` (its initial weights and its
    minibatch order), so member 0 is the network of ``ensemble=1``.

    The state: ``weights``/``biases`` (torch ``Linear`` layout, ``[out, in]`` and ``[out]``), the
    standardisation ``x_mean``, ``x_std``, ``y_mean``, ``y_std`` (shared by the members), and
    ``variance`` ``[d_y]`` or, heteroscedastic, ``logvar_min``, ``logvar_max`` ``[d_y]``. With
    ``E > 1`` each weight, bias, variance and bound has a leading member dimension ``[E, ...]``.

    Examples:
        >>> import torch
        >>> x = torch.randn(64, 3)
        >>> y = torch.cat([x[:, :1], x[:, 1:2].exp()], 1)
        >>> state = fit_mlp(x, y, num_cells=(8,), steps=5, variance="heteroscedastic",
        ...                 ensemble=3)
        >>> [tuple(w.shape) for w in state["weights"]], tuple(state["logvar_max"].shape)
        ([(3, 8, 3), (3, 4, 8)], (3, 2))
        >>> [tuple(w.shape) for w in fit_mlp(x, y, num_cells=(8,), steps=5)["weights"]]
        [(8, 3), (2, 8)]
    """
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose from {sorted(_ACTIVATIONS)}")
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] == 0:
        raise ValueError(f"fit_mlp needs x [N, dx] and y [N, dy], got {tuple(x.shape)}, {tuple(y.shape)}")
    if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
        raise ValueError("MLP training data contains NaN or inf")
    _check_noise(huber_delta, variance, None, ensemble, logvar_bounds)
    x, y = x.float(), y.float()
    x_mean, x_std = standardisation(x)
    y_mean, y_std = standardisation(y)
    xn, yn = (x - x_mean) / x_std, (y - y_mean) / y_std
    delta = None if huber_delta is None else float(huber_delta) / y_std  # standardised units
    settings = dict(num_cells=num_cells, activation=activation, variance=variance, steps=steps,
                    batch_size=batch_size, lr=lr, weight_decay=weight_decay, delta=delta,
                    logvar_bounds=logvar_bounds, learn_logvar_bounds=learn_logvar_bounds)
    members = [_fit_member(xn, yn, y, y_mean, y_std, seed=seed + e, **settings)
               for e in range(int(ensemble))]
    state = {"weights": None, "biases": None,
             "x_mean": x_mean, "x_std": x_std, "y_mean": y_mean, "y_std": y_std}
    if len(members) == 1:
        state.update(members[0])
        return state
    for k, v in members[0].items():
        state[k] = ([torch.stack([m[k][i] for m in members]) for i in range(len(v))]
                    if isinstance(v, list) else torch.stack([m[k] for m in members]))
    return state


def _fit_member(xn, yn, y, y_mean, y_std, *, num_cells, activation, variance, steps, batch_size,
                lr, weight_decay, seed, delta, logvar_bounds, learn_logvar_bounds) -> dict:
    """One network fitted on the standardised data: its weights, biases and noise entries."""
    hetero = variance == _HETERO
    d = yn.shape[1]
    generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = MLP(in_features=xn.shape[1], out_features=2 * d if hetero else d,
                  num_cells=list(num_cells), activation_class=_ACTIVATIONS[activation][0])
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    if hetero:
        low, high = (float(b) for b in logvar_bounds)
        initial = 0.0 if low < 0.0 < high else (low + high) / 2
        with torch.no_grad():
            linears[-1].bias[d:] = _raw_logvar_for(initial, low, high)
        bounds = [torch.full((d,), low, requires_grad=learn_logvar_bounds),
                  torch.full((d,), high, requires_grad=learn_logvar_bounds)]
        groups = [{"params": list(net.parameters())}]
        if learn_logvar_bounds:
            # Weight decay would pull the bounds towards log-variance 0, not towards small weights.
            groups.append({"params": bounds, "weight_decay": 0.0})
        optim = torch.optim.Adam(groups, lr=lr, weight_decay=weight_decay)
    else:
        optim = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    n, done = xn.shape[0], 0
    while done < steps:
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, batch_size):
            idx = order[start:start + batch_size]
            if hetero:
                loss = _gaussian_nll(net(xn[idx]), yn[idx], *bounds)
                if learn_logvar_bounds:
                    loss = loss + _BOUNDS_PENALTY * (bounds[1].sum() - bounds[0].sum())
            else:
                loss = _loss(net(xn[idx]) - yn[idx], delta)
            optim.zero_grad()
            loss.backward()
            optim.step()
            done += 1
            if done == steps:
                break
    member = {"weights": [m.weight.detach().clone() for m in linears],
              "biases": [m.bias.detach().clone() for m in linears]}
    if hetero:
        member["logvar_min"], member["logvar_max"] = (b.detach().clone() for b in bounds)
    elif variance == "learned":
        with torch.no_grad():
            residual = net(xn) * y_std + y_mean - y
        member["variance"] = residual.square().mean(0).clamp_min(1e-6)
    else:
        member["variance"] = torch.full((d,), float(variance))
    return member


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
             "seed", "huber_delta", "ensemble", "logvar_bounds", "learn_logvar_bounds")
