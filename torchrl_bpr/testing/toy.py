"""A hand-made nav2d source library: no training, for tests, smoke runs and the tutorial.

Policy j is the TD3 actor architecture of :func:`torchrl_bpr.make_policy` with weights set so
that it steers towards source goal j: with a hidden layer ``[relu(x), relu(-x), relu(y),
relu(-y)]`` the pre-tanh output is exactly ``gain * (goal - position)``, and the tanh saturates
to full-speed moves far from the goal. Its transitions are rollouts of that policy in its source
task with Gaussian action noise, and the library's GP is fitted on them as for a trained library.

Examples:
    >>> from torchrl_bpr.testing import toy_library
    >>> lib = toy_library(samples=50)
    >>> lib.names, lib[0].transitions.batch_size
    (['goal(10,10)', 'goal(-9,9)', 'goal(-7,-7)', 'goal(8,-8)'], torch.Size([50]))
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .. import envs
from ..library import PolicyLibrary
from ..likelihoods import TransitionSignal
from ..policies import make_policy

__all__ = ["goal_policy", "goal_policy_config", "toy_library"]


def goal_policy_config() -> dict:
    """The policy config of :func:`goal_policy` (a 4-unit ``deterministic`` actor)."""
    return {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
            "high": [1.0, 1.0], "num_cells": [4], "activation": "relu"}


def goal_policy(goal: Sequence[float], *, gain: float = 1.0) -> TensorDictSequential:
    """A nav2d actor whose action is ``tanh(gain * (goal - position))``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> p = goal_policy((10.0, 0.0))
        >>> p(TensorDict(observation=torch.tensor([9.5, 0.0])))["action"]
        tensor([0.4621, 0.0000], grad_fn=<...>)
    """
    policy = make_policy(goal_policy_config())
    linear = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    first, last = linear[0], linear[-1]
    g = torch.as_tensor(goal, dtype=torch.float32)
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))
        first.bias.zero_()
        last.weight.copy_(-gain * torch.tensor([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]]))
        last.bias.copy_(gain * g)
    return policy


def toy_library(
    domain: str = "nav2d",
    *,
    samples: int = 100,
    action_noise: float = 0.1,
    seed: int = 0,
    likelihood_config: dict | None = None,
) -> PolicyLibrary:
    """The nav2d source library with :func:`goal_policy` policies and a GP on ``samples`` transitions.

    Keyword Args:
        samples: transitions per source task (rolled out with the policy plus noise).
        action_noise: std of the Gaussian noise added to the policy's actions while sampling.
        seed: seeds the rollouts.
        likelihood_config: settings of the library's GP (default: the paper's, noise 0.1).
    """
    if domain != "nav2d":
        raise ValueError(f"the toy library exists for nav2d only, got {domain!r}")
    info = envs.get_domain(domain)
    signal = TransitionSignal(info.observation_dim, info.action_dim, targets=info.signal)
    library = PolicyLibrary(signal, likelihood="gp", likelihood_config=likelihood_config or {},
                            domain=domain, metadata={"toy": True, "samples": samples,
                                                     "action_noise": action_noise, "seed": seed})
    generator = torch.Generator().manual_seed(seed)

    def noisy(action):
        noise = action_noise * torch.randn(action.shape, generator=generator)
        return (action + noise).clamp(-1.0, 1.0)

    for j, task in enumerate(info.sources):
        policy = goal_policy(task["goal"])
        explore = TensorDictSequential(
            policy, TensorDictModule(noisy, in_keys=["action"], out_keys=["action"]))
        env = envs.make(domain, seed=seed + j, **task)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            data = env.rollout(samples, explore, break_when_any_done=False)
        env.close()
        data = data.select("observation", "action", ("next", "reward"), ("next", "observation"),
                           ("next", "done")).detach()
        x, y = task["goal"]
        library.expand(f"goal({x:g},{y:g})", dict(task), policy, goal_policy_config(), data)
    return library
