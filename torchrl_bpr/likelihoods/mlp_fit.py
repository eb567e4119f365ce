"""The networks of the neural-network transition likelihood and their training: one task's MLP
(or ensemble of them) fitted to its standardised samples by MSE, the Huber loss or, with
``variance="heteroscedastic"``, PETS' Gaussian negative log-likelihood with soft log-variance
bounds (:class:`~torchrl_bpr.likelihoods.mlp.MLPTransitionLikelihood`'s module docstring gives
the model)."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP

from .base import _split_keys, standardisation
from .mlp_config import _ACTIVATIONS, _HETERO, MLPConfig, _check_noise
from .signal import TransitionSignal

#: PETS' weight of the learned log-variance bounds' penalty 0.01 (sum max - sum min): it pulls
#: max down and min up, so that the bounds close in on the log-variances the data needs instead
#: of drifting apart wherever no output reaches them.
_BOUNDS_PENALTY = 0.01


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
    df: float | None = MLPConfig.df,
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
    ``"learned"``: each output's maximum-likelihood value given the fitted mean, floored at 1e-6:
    the mean squared residual on the training data (the Gaussian's), or with ``df`` Student's t
    squared scale (:func:`student_t_scale`). ``df`` is that of
    :class:`~torchrl_bpr.likelihoods.mlp.MLPTransitionLikelihood`: it shapes the likelihood and,
    with a learned variance, its scale, never the network's fit.

    ``"heteroscedastic"``: the network has 2 d_y outputs (means, then raw log-variances, in
    standardised units) and is fitted by PETS' loss ``mean((y - mu)^2 / var + log var)`` (twice
    the Gaussian negative log-likelihood, less a constant), plus, with ``learn_logvar_bounds``,
    ``0.01 (sum max - sum min)`` for the bounds (module docstring), which start at
    ``logvar_bounds`` and take no weight decay. The log-variance outputs' biases start where the
    bounded log-variance is 0, the standardised targets' variance: what a network that has learned
    nothing should say.

    ``ensemble=E`` fits E networks, member e with seed ``seed + e`` (its initial weights and its
    minibatch order), so member 0 is the network of ``ensemble=1``.

    The fit runs on the device of ``x`` and ``y``, and the state is there; the initial weights
    and the minibatch order are drawn on the CPU, so they are the same on every device.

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
    _check_fit_inputs(x, y, activation, huber_delta, variance, ensemble, logvar_bounds)
    x, y = x.float(), y.float()
    x_mean, x_std = standardisation(x)
    y_mean, y_std = standardisation(y)
    xn, yn = (x - x_mean) / x_std, (y - y_mean) / y_std
    delta = None if huber_delta is None else float(huber_delta) / y_std  # standardised units
    settings = dict(num_cells=num_cells, activation=activation, variance=variance, df=df,
                    steps=steps,
                    batch_size=batch_size, lr=lr, weight_decay=weight_decay, delta=delta,
                    logvar_bounds=logvar_bounds, learn_logvar_bounds=learn_logvar_bounds)
    members = [_fit_member(xn, yn, y, y_mean, y_std, seed=seed + e, **settings)
               for e in range(int(ensemble))]
    state = {"weights": None, "biases": None,
             "x_mean": x_mean, "x_std": x_std, "y_mean": y_mean, "y_std": y_std}
    state.update(members[0] if len(members) == 1 else _stacked_members(members))
    return state


def student_t_scale(residual: torch.Tensor, df: float, *, iterations: int = 1000,
                    tolerance: float = 1e-9) -> torch.Tensor:
    """The maximum-likelihood squared scale of Student's t with ``df`` degrees of freedom and
    location 0 for each column of ``residual`` ``[N, d]``: the fixed point of the EM update
    (Lange, Little and Taylor 1989)

        w_i = (df + 1) / (df + r_i^2 / s2),   s2 <- 1/N sum_i w_i r_i^2,

    which raises the likelihood at every step. It starts from the median squared residual, so
    that rare huge residuals (a goal bonus every model misses) neither set the starting point nor,
    down-weighted by w_i ~ s2 / r_i^2, the result.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> r = 0.1 * torch.distributions.StudentT(4.0).sample((20000, 1))
        >>> r[:100] = 1000.0  # outliers that would set a Gaussian's variance to about 50
        >>> round(student_t_scale(r, 4.0).sqrt().item(), 2)
        0.1
    """
    nu = float(df)
    if not nu > 0:
        raise ValueError(f"df (Student's t degrees of freedom) must be positive, got {df!r}")
    r2 = residual.detach().double().square()
    s2 = r2.median(0).values.clamp_min(1e-12)
    for _ in range(iterations):
        new = ((nu + 1) * r2 / (nu + r2 / s2)).mean(0).clamp_min(1e-12)
        done = ((new - s2).abs() <= tolerance * s2).all()
        s2 = new
        if done:
            break
    return s2.to(residual.dtype)


def _check_fit_inputs(x, y, activation, huber_delta, variance, ensemble, logvar_bounds) -> None:
    """Raise a ``ValueError`` for training data or settings :func:`fit_mlp` cannot fit."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose from {sorted(_ACTIVATIONS)}")
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] == 0:
        raise ValueError(f"fit_mlp needs x [N, dx] and y [N, dy], got {tuple(x.shape)}, {tuple(y.shape)}")
    if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
        raise ValueError("MLP training data contains NaN or inf")
    _check_noise(huber_delta, variance, None, ensemble, logvar_bounds)


def _stacked_members(members: list[dict]) -> dict:
    """The members' entries side by side, each with a leading member dimension ``[E, ...]``."""
    state = {}
    for k, v in members[0].items():
        state[k] = ([torch.stack([m[k][i] for m in members]) for i in range(len(v))]
                    if isinstance(v, list) else torch.stack([m[k] for m in members]))
    return state


def _fit_member(xn, yn, y, y_mean, y_std, *, num_cells, activation, variance, df, steps, batch_size,
                lr, weight_decay, seed, delta, logvar_bounds, learn_logvar_bounds) -> dict:
    """One network fitted on the standardised data: its weights, biases and noise entries."""
    hetero = variance == _HETERO
    d = yn.shape[1]
    generator = torch.Generator().manual_seed(seed)
    net, linears, bounds, optim = _initial_member(
        xn.shape[1], d, hetero, num_cells=num_cells, activation=activation, seed=seed, lr=lr,
        weight_decay=weight_decay, logvar_bounds=logvar_bounds,
        learn_logvar_bounds=learn_logvar_bounds, device=xn.device)
    _train(net, optim, xn, yn, generator, steps=steps, batch_size=batch_size, delta=delta,
           bounds=bounds, learn_logvar_bounds=learn_logvar_bounds)
    member = {"weights": [m.weight.detach().clone() for m in linears],
              "biases": [m.bias.detach().clone() for m in linears]}
    if hetero:
        member["logvar_min"], member["logvar_max"] = (b.detach().clone() for b in bounds)
    elif variance == "learned":
        with torch.no_grad():
            residual = net(xn) * y_std + y_mean - y
        square = residual.square().mean(0) if df is None else student_t_scale(residual, df)
        member["variance"] = square.clamp_min(1e-6)
    else:
        member["variance"] = torch.full((d,), float(variance), device=y.device)
    return member


def _initial_member(in_features: int, d: int, hetero: bool, *, num_cells, activation, seed, lr,
                    weight_decay, logvar_bounds, learn_logvar_bounds, device: torch.device):
    """A member before its fit: ``(net, linears, bounds, optim)``, the network at its initial
    weights (drawn on the CPU from ``seed``, the global generator left as it was, then moved to
    ``device``), its linear layers, its log-variance bounds (heteroscedastic; else ``None``) and
    its Adam optimiser."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = MLP(in_features=in_features, out_features=2 * d if hetero else d,
                  num_cells=list(num_cells), activation_class=_ACTIVATIONS[activation][0])
    if device.type != "cpu":
        net.to(device)
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    if not hetero:
        optim = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
        return net, linears, None, optim
    low, high = (float(b) for b in logvar_bounds)
    initial = 0.0 if low < 0.0 < high else (low + high) / 2
    with torch.no_grad():
        linears[-1].bias[d:] = _raw_logvar_for(initial, low, high)
    bounds = [torch.full((d,), low, requires_grad=learn_logvar_bounds, device=device),
              torch.full((d,), high, requires_grad=learn_logvar_bounds, device=device)]
    groups = [{"params": list(net.parameters())}]
    if learn_logvar_bounds:
        # Weight decay would pull the bounds towards log-variance 0, not towards small weights.
        groups.append({"params": bounds, "weight_decay": 0.0})
    return net, linears, bounds, torch.optim.Adam(groups, lr=lr, weight_decay=weight_decay)


def _train(net, optim, xn, yn, generator, *, steps, batch_size, delta, bounds,
           learn_logvar_bounds) -> None:
    """``steps`` Adam updates on minibatches of epochs shuffled by ``generator``: by PETS' loss
    with the log-variance ``bounds`` (heteroscedastic), else by MSE or, with ``delta``, the
    Huber loss."""
    n, done = xn.shape[0], 0
    while done < steps:
        order = torch.randperm(n, generator=generator).to(xn.device)  # the CPU's order
        for start in range(0, n, batch_size):
            idx = order[start:start + batch_size]
            if bounds is not None:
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
                return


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
             "seed", "huber_delta", "df", "ensemble", "logvar_bounds", "learn_logvar_bounds")
