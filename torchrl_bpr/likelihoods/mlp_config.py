"""Settings of the neural-network transition likelihood
(:class:`~torchrl_bpr.likelihoods.mlp.MLPTransitionLikelihood`, whose module docstring gives the
noise models): the networks' architecture and fit, and the noise of the likelihood."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from torch import nn

from .._config import Config

#: The hidden activations: the module a fitted network is built with, and the function the
#: batched evaluation applies.
_ACTIVATIONS = {"relu": (nn.ReLU, torch.relu), "tanh": (nn.Tanh, torch.tanh),
                "elu": (nn.ELU, nn.functional.elu)}
_HETERO = "heteroscedastic"


def _check_noise(huber_delta, variance, df, ensemble=1, logvar_bounds=(-10.0, 0.5)) -> None:
    """Raise a ``ValueError`` for a noise setting, or a combination of them, that the
    likelihood cannot fit or score."""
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
    """Settings of :class:`~torchrl_bpr.likelihoods.mlp.MLPTransitionLikelihood`: how tasks
    added from data are fitted (:func:`~torchrl_bpr.likelihoods.mlp_fit.fit_mlp`; all tasks
    share the architecture) and the noise of the likelihood.

    Examples:
        >>> MLPConfig(variance=1.0, num_cells=[64, 64]).to_dict()["num_cells"]
        [64, 64]
        >>> MLPConfig.from_dict({"variance": "learned"}).variance
        'learned'
        >>> MLPConfig(variance="learned", df=4.0).df
        4.0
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
    the squared scale of Student's t with ``df``, ``"learned"``: each output's maximum-likelihood
    value on the training data (the Gaussian's is the mean squared residual; with ``df``, Student's
    t squared scale, :func:`~torchrl_bpr.likelihoods.mlp_fit.student_t_scale`), or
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
