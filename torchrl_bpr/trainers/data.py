"""Transition samples of a trained source policy in its own task.

These are the N samples (s, a, r, s') an observation (transition) model is fitted on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import EnvBase, ExplorationType
from torchrl.modules import AdditiveGaussianModule, EGreedyModule

from torchrl_bpr.trainers.config import derive_seed

#: Keys of the returned transitions.
SAMPLE_KEYS = (
    "observation",
    "action",
    ("next", "reward"),
    ("next", "observation"),
    ("next", "done"),
)


def exploration_module(action_spec, exploration_sigma: float) -> TensorDictModule:
    """The exploration added to a source policy while sampling its transitions.

    ``Bounded`` (continuous) actions: additive Gaussian noise of std ``exploration_sigma``, in
    action units, projected back into the bounds (:class:`~torchrl.modules.AdditiveGaussianModule`).
    ``OneHot``/``Categorical`` (discrete) actions: epsilon-greedy with a constant
    ``epsilon = exploration_sigma`` (:class:`~torchrl.modules.EGreedyModule`).
    """
    if isinstance(action_spec, Bounded):
        return AdditiveGaussianModule(
            spec=action_spec, sigma_init=1.0, sigma_end=1.0, mean=0.0, std=exploration_sigma
        )
    if isinstance(action_spec, (OneHot, Categorical)):
        if not 0.0 <= exploration_sigma <= 1.0:
            raise ValueError(
                f"epsilon must lie in [0, 1] for discrete actions, got {exploration_sigma}"
            )
        return EGreedyModule(action_spec, eps_init=exploration_sigma, eps_end=exploration_sigma)
    raise TypeError(f"unsupported action spec {type(action_spec).__name__}")


def collect_transitions(
    make_env: Callable[[], EnvBase],
    policy: TensorDictModule,
    num_samples: int,
    *,
    exploration_sigma: float = 0.1,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> TensorDictBase:
    """Collect ``num_samples`` transitions of ``policy`` acting in ``make_env()``'s task.

    Exploration keeps the data from collapsing onto the policy's own trajectory, so a transition
    model fitted on it also covers nearby states; see :func:`exploration_module` for what
    ``exploration_sigma`` means for continuous (Gaussian std, action units) and discrete
    (epsilon) actions. ``exploration_sigma=0`` samples the policy itself. Episodes run on across
    resets; the torch RNG is forked, so the caller's random state is left unchanged and the same
    ``seed`` gives the same samples.

    Args:
        make_env: builds the task's torchrl env.
        policy: the source policy (reads ``"observation"``, writes ``"action"``); not modified.
        num_samples: number of transitions N.

    Keyword Args:
        exploration_sigma: Gaussian action-noise std (continuous) or epsilon (discrete).
        seed: seeds the exploration noise and the environment.
        max_episode_steps: optional cap on episode length (for envs without a time limit).

    Returns:
        A TensorDict of batch ``[N]`` with keys ``"observation"``, ``"action"``,
        ``("next", "reward")``, ``("next", "observation")``, ``("next", "done")``.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_bpr.policies import make_policy
        >>> policy = make_policy({"kind": "deterministic", "observation_dim": 3, "action_dim": 1,
        ...                       "low": [-2.0], "high": [2.0], "num_cells": [8]})
        >>> data = collect_transitions(lambda: GymEnv("Pendulum-v1"), policy, 50, seed=0)
        >>> data.batch_size, data["next", "observation"].shape
        (torch.Size([50]), torch.Size([50, 3]))
    """
    if num_samples <= 0:
        raise ValueError(f"num_samples must be positive, got {num_samples}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(seed, "collect"))
        env = make_env()
        env.set_seed(derive_seed(seed, "collect_env"))
        explore = TensorDictSequential(
            policy, exploration_module(env.action_spec_unbatched, exploration_sigma)
        )
        collector = Collector(
            env,
            explore,
            frames_per_batch=num_samples,
            total_frames=num_samples,
            max_frames_per_traj=max_episode_steps if max_episode_steps is not None else -1,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
        try:
            with torch.no_grad():
                batch = next(iter(collector))
        finally:
            collector.shutdown()
    return batch.reshape(-1).select(*SAMPLE_KEYS).clone()


def collect_mixed_transitions(
    make_env: Callable[[], EnvBase],
    policies: Sequence[TensorDictModule],
    num_samples: int,
    *,
    exploration_sigma: float = 0.1,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> TensorDictBase:
    """``num_samples`` transitions of a task under every policy of a library, shuffled.

    In a target task the agent acts with whichever source policy its belief favours, so each
    source task's model has to predict well along the paths of *all* source policies, not only
    its own: the samples are split evenly among ``policies`` (each with the exploration of
    :func:`collect_transitions`) and shuffled, so that any prefix is an even mix (the models
    are fitted on the first N).

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_bpr.policies import make_policy
        >>> cfg = {"kind": "deterministic", "observation_dim": 3, "action_dim": 1,
        ...        "low": [-2.0], "high": [2.0], "num_cells": [8]}
        >>> data = collect_mixed_transitions(lambda: GymEnv("Pendulum-v1"),
        ...                                  [make_policy(cfg), make_policy(cfg)], 51)
        >>> data.batch_size
        torch.Size([51])
    """
    if not policies:
        raise ValueError("collect_mixed_transitions needs at least one policy")
    if num_samples < len(policies):
        raise ValueError(f"num_samples={num_samples} is fewer than the {len(policies)} policies")
    share, extra = divmod(num_samples, len(policies))
    parts = [
        collect_transitions(make_env, policy, share + (i < extra),
                            exploration_sigma=exploration_sigma, seed=derive_seed(seed, "mix", i),
                            max_episode_steps=max_episode_steps)
        for i, policy in enumerate(policies)
    ]
    order = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed))
    return torch.cat(parts)[order]
