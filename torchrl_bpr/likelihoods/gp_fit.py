"""The GP's GPyTorch models and their hyperparameter fit, and a GP task state made from
transition data.

GPyTorch defines (and, with ``GPConfig(fit_hyperparameters=True)``, fits by marginal likelihood)
each task's independent GPs, one per output dimension; the per-step prediction of
:class:`~torchrl_bpr.likelihoods.gp.GPTransitionLikelihood` does not use them but is checked
against their exact predictive in the tests.
"""

from __future__ import annotations

import gpytorch
import torch
from tensordict import TensorDictBase

from .base import _split_keys, standardisation
from .gp_config import GPConfig
from .signal import TransitionSignal

#: The hyperparameters of a GP task state, each ``[1]`` (shared by the outputs) or ``[d_y]``.
_HYPER = ("outputscale", "lengthscale", "noise")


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

    Returns ``(model, likelihood)`` in train mode, on the dtype and device of ``train_x``;
    ``outputscale``, ``lengthscale`` and ``noise`` are ``[d_y]`` or ``[1]`` (shared). ``noise``
    is the conditioning noise.
    """
    dy = train_y.shape[-1]
    x = train_x.unsqueeze(0).expand(dy, *train_x.shape).contiguous()
    y = train_y.mT.contiguous()
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([dy]), noise_constraint=gpytorch.constraints.GreaterThan(1e-12)
    ).to(train_x)
    model = _IndependentGP(x, y, likelihood).to(train_x)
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
    ``max_cholesky_size`` raised so that the fit is exact at any N. The fit runs on the device
    of ``train_x`` (a GPU's Cholesky factorisations are the speed-up at large N). Returns
    ``[d_y]`` tensors there.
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
