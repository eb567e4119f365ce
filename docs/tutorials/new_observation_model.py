"""
Writing a new observation model
===============================

**What you will learn**: what a transition likelihood (the observation model of all source
tasks) has to provide, by writing one: a per-task linear-Gaussian model fitted by least
squares. We check it against the package's contract, run it inside a
:class:`~torchrl_bpr.BeliefTransform`, register it so that a :class:`~torchrl_bpr.PolicyLibrary`
saves and loads it, and round-trip one through a temporary folder.

**Prerequisites**: the synthetic tutorial (``synthetic_reuse.py``). Runs in a few seconds on a
CPU; the test suite executes this file (``tests/test_docs.py``).

The contract, from :class:`~torchrl_bpr.likelihoods.TransitionLikelihood`:

* ``_log_likelihood_xy(x, y)``: x ``[M, input_dim]``, y ``[M, target_dim]`` -> ``[M, n]``, the
  log-likelihood of every row under every task's model. The base class builds x and y from
  the tensordict (:class:`~torchrl_bpr.likelihoods.TransitionSignal` says what they are),
  flattens any batch shape and restores it. x and y come as float64 (the base class's
  ``_dtype``): beliefs are long products of likelihoods, float64 keeps them exact.
* ``num_tasks``, ``task_state(j)`` (everything that defines task j's model) and ``fit_task``
  (the state fitted on one task's transitions).
* ``expand(model)``: add one task, from its transitions or its state, in place; it must not
  change any number of the tasks already there (plug-and-play expansion).
* ``config_class``: a frozen dataclass deriving from the package's ``Config``, the settings
  shared by all tasks; ``scoring_fields`` names those that change only how a y is scored, not
  the fitted states.
* The task states are saved with ``torch.save`` and loaded with ``torch.load(weights_only=True)``
  (no code runs when a library loads): keep them plain tensors, numbers, strings, lists and
  dicts.
"""

import math
import shutil
import tempfile
from dataclasses import dataclass

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_bpr as bpr
from torchrl_bpr._config import Config
from torchrl_bpr.likelihoods import LIKELIHOODS, TransitionLikelihood
from torchrl_bpr.testing.synthetic import LinearGaussianEnv, linear_gaussian_transitions

torch.manual_seed(0)

######################################################################
# The model
# ---------
# Task j: ``y = W_j^T [x; 1] + eps``, ``eps ~ N(0, diag(sigma_j^2))``. Fitting it on a task's N
# transitions is ridge-regularised least squares and the mean squared residual:
#
#     W_j = (X1^T X1 + ridge I)^-1 X1^T Y,    sigma_j^2 = mean_i (Y - X1 W_j)_i^2   (per output)
#
# with X1 = [X, 1] ``[N, input_dim + 1]``. Scoring a transition is the Gaussian density of its
# residual: ``log P_j(y | x) = -1/2 sum_d (log 2 pi + log v_d + r_d^2 / v_d)``, with
# ``v = max(sigma_j^2, min_std^2)``. ``min_std`` keeps a task whose data happen to be exact from
# ruling everything out with a zero variance; it is applied when scoring, not stored in the
# state, so it is a scoring field (two settings that differ only in it share one fit).


@dataclass(frozen=True)
class LinearGaussianConfig(Config):
    """Settings of :class:`LinearGaussianLikelihood`, shared by all tasks."""

    ridge: float = 1e-6
    min_std: float = 1e-3


class LinearGaussianLikelihood(TransitionLikelihood):
    """One linear-Gaussian model of y given x per source task."""

    kind = "linear"
    config_class = LinearGaussianConfig
    scoring_fields = ("min_std",)

    def __init__(self, signal, states, *, config=None, **kwargs):
        # ``_split_settings`` separates the settings (config fields, given as ``config=`` or
        # as keywords) from the tensordict keys that the base class takes.
        config, keys = self._split_settings(config, kwargs)
        super().__init__(signal, **keys)
        self._config = config
        self._check_not_empty(states)
        self._states = []
        for state in states:
            self._states.append(self._check_state(state))

    @classmethod
    def from_datasets(cls, signal, datasets, *, config=None, **kwargs):
        """Fit one model per transition tensordict (what a library calls for its first task)."""
        cls._check_not_empty(datasets)
        config, keys = cls._split_settings(config, kwargs)
        first = cls(signal, [cls._fit(signal, datasets[0], config, keys)], config=config, **keys)
        for data in datasets[1:]:
            first.expand(data)
        return first

    @staticmethod
    def _fit(signal, dataset, config, keys):
        # The signal turns a transition into its regression pair (x, y), checking the shapes.
        obs = dataset.get(keys.get("observation_key", "observation"))
        act = dataset.get(keys.get("action_key", "action"))
        rew = dataset.get(keys.get("reward_key", ("next", "reward")), None)
        nxt = dataset.get(keys.get("next_observation_key", ("next", "observation")), None)
        x = signal.inputs(obs, act, dtype=torch.float64)
        y = signal.targets_of(obs, rew, nxt, dtype=torch.float64)
        x1 = torch.cat([x, torch.ones_like(x[:, :1])], -1)
        gram = x1.mT @ x1 + config.ridge * torch.eye(x1.shape[-1], dtype=torch.float64)
        weight = torch.linalg.solve(gram, x1.mT @ y)
        variance = (y - x1 @ weight).pow(2).mean(0)
        return {"weight": weight, "variance": variance}

    def _check_state(self, state):
        weight = torch.as_tensor(state["weight"], dtype=torch.float64)
        variance = torch.as_tensor(state["variance"], dtype=torch.float64)
        shape = (self.signal.input_dim + 1, self.signal.target_dim)
        if weight.shape != shape or variance.shape != shape[1:] or not (variance >= 0).all():
            raise ValueError(f"a linear task state needs weight {shape} and variance "
                             f"{shape[1:]} >= 0, got {tuple(weight.shape)}, "
                             f"{tuple(variance.shape)}")
        return {"weight": weight, "variance": variance}

    @property
    def num_tasks(self):
        return len(self._states)

    def task_state(self, index):
        return {k: v.clone() for k, v in self._states[index].items()}

    def fit_task(self, dataset):
        return self._fit(self.signal, dataset, self._config, self.transition_keys)

    def expand(self, model):
        state = model if isinstance(model, dict) else self.fit_task(model)
        self._states.append(self._check_state(state))
        return self

    def _log_likelihood_xy(self, x, y):
        # One task at a time, on purpose: a kernel batched over the tasks may sum in an order
        # that depends on how many tasks there are, and expand would then move the existing
        # tasks' numbers in the last bits.
        x1 = torch.cat([x, torch.ones_like(x[:, :1])], -1)
        floor = self._config.min_std ** 2
        out = []
        for state in self._states:
            var = state["variance"].clamp(min=floor)
            r2 = (y - x1 @ state["weight"]).pow(2)
            out.append(-0.5 * (math.log(2 * math.pi) + var.log() + r2 / var).sum(-1))
        return torch.stack(out, -1)  # [M, n]


######################################################################
# Fitting it on source tasks
# --------------------------
# Four tasks ``s' = s + A_j a + noise`` (:mod:`torchrl_bpr.testing.synthetic`). The signal predicts the
# next observation from (s, a); ``delta`` (the default) makes the target ``s' - s = A_j a``,
# which a linear model fits exactly up to the noise.

matrices = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]]),
            torch.tensor([[0.0, -1.0], [1.0, 0.0]])]
signal = bpr.TransitionSignal(observation_dim=2, action_dim=2, targets=("next_observation",))
datasets = [linear_gaussian_transitions(A, 200, seed=j) for j, A in enumerate(matrices)]
model = LinearGaussianLikelihood.from_datasets(signal, datasets[:3])
print("fitted A_2^T (rows of W for the action):\n", model.task_state(2)["weight"][2:4])
print("noise std of task 2:", model.task_state(2)["variance"].sqrt())

######################################################################
# The contract, checked
# ---------------------
# Shapes and dtype: any batch ``[*B]`` of transitions gives ``[*B, n]`` float64. Expansion:
# adding task 3 leaves tasks 0-2's numbers equal bit for bit. Rebuilding from the task states
# (what a library does when it loads) gives the same module.

probe = linear_gaussian_transitions(matrices[2], 6, seed=100).reshape(2, 3)
before = model.log_likelihood(probe)
assert before.shape == (2, 3, 3) and before.dtype == torch.float64
model.expand(datasets[3])
after = model.log_likelihood(probe)
assert after.shape == (2, 3, 4) and torch.equal(after[..., :3], before)
rebuilt = LinearGaussianLikelihood.from_task_states(
    signal, [model.task_state(j) for j in range(model.num_tasks)], config=model.config())
assert torch.equal(rebuilt.log_likelihood(probe), after)
print("per-row log-likelihoods of task 2's transitions:\n", after.reshape(-1, 4))

######################################################################
# In a belief transform
# ---------------------
# The transform only calls the module, so any likelihood works in it. The target is source
# task 2 with more noise; the env acts at random (``rollout`` without a policy), which is
# enough to tell the tasks apart.

env = TransformedEnv(LinearGaussianEnv(matrices[2], noise_std=0.1, max_steps=20),
                     bpr.BeliefTransform(model))
check_env_specs(env, seed=0)
env.set_seed(0)
belief = env.rollout(10)["next", "belief"]
print("belief after 1, 2, 3 steps:\n", belief[:3])
assert belief[-1].argmax() == 2 and belief[-1, 2] > 0.99

######################################################################
# Registering it with the library
# -------------------------------
# A library names its likelihood by a string, looked up in the plain dict
# ``torchrl_bpr.likelihoods.LIKELIHOODS`` when it is built, fits a task, saves or loads. Adding
# the class there is all it takes: ``save`` records ``"linear"`` and the config's
# ``to_dict()``, ``load`` rebuilds the module with ``from_task_states`` from the states it
# reads with ``weights_only=True``. (A program that loads such a library must register the
# class first, as it must import it.)
#
# The policies here are untrained placeholders (a library stores every task's policy).

LIKELIHOODS["linear"] = LinearGaussianLikelihood
cfg = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
       "high": [1.0, 1.0], "num_cells": [16]}
library = bpr.PolicyLibrary(signal, likelihood="linear", likelihood_config={"min_std": 0.01})
for j, data in enumerate(datasets):
    library.expand(f"task{j}", {"A": matrices[j].tolist()}, bpr.make_policy(cfg), cfg, data)
tmp = tempfile.mkdtemp(prefix="bpr-linear-")
library.save(f"{tmp}/lib")
loaded = bpr.PolicyLibrary.load(f"{tmp}/lib")
print(loaded, loaded.likelihood_config)
assert isinstance(loaded.likelihood(), LinearGaussianLikelihood)
assert torch.equal(loaded.likelihood().log_likelihood(probe),
                   library.likelihood().log_likelihood(probe))
shutil.rmtree(tmp)
# This file also runs inside the test process: take the registration back out, so that the
# tests after it see the package's own registry.
del LIKELIHOODS["linear"]

######################################################################
# Conclusion
# ----------
# A new observation model is a subclass with a fit, a per-task state and a vectorised score;
# the belief transform, the selector and the library's persistence use it unchanged. The GP
# (:class:`~torchrl_bpr.likelihoods.GPTransitionLikelihood`) and the MLP
# (:class:`~torchrl_bpr.likelihoods.MLPTransitionLikelihood`) are the same contract with more
# elaborate models.
