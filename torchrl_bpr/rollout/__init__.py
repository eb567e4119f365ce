"""Running episodes of a reuse method: the batch of tasks, the one episode loop, evaluations.

- :func:`make_batched_env` (:mod:`~torchrl_bpr.rollout.batched_env`): one torchrl env holding
  many tasks of a domain, the batch the trials of all targets run in.
- :func:`play_episodes` (:mod:`~torchrl_bpr.rollout.episodes`): the episode loop, a torchrl
  ``Collector`` over every env of the batch, calling the method's ``end_episode`` and
  ``begin_episode`` hooks between steps and yielding the finished episodes
  (:class:`EpisodeEnd`). The harness (:func:`run_episodes`) and the continual agent both run
  it.
- :func:`run_episodes`: K episodes on every env, gathered into an :class:`EpisodeLog`.
- :func:`evaluate_policies`: every policy on every task, in one batched env.
- :func:`identification_steps`: steps until a belief trajectory settles on the correct source.
- :func:`fast_paths` (:mod:`~torchrl_bpr.rollout.switch`): the loop's fast paths
  (:mod:`~torchrl_bpr.rollout.fast`: an env that finished its K episodes leaves the batch,
  and the step runs on raw tensors) on, where they apply (the default), or off. Either way
  the numbers are the same, bit for bit.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_bpr.baselines import FixedSelector
    >>> from torchrl_bpr.rollout import make_batched_env, run_episodes
    >>> toward = TensorDictModule(lambda o: (torch.tensor([3.0, 0.0]) - o).clamp(-1, 1),
    ...                           ["observation"], ["action"])
    >>> env = make_batched_env("nav2d", [{"goal": (3.0, 0.0)}] * 2, seed=0)
    >>> log = run_episodes(env, FixedSelector([toward], index=0), episodes=2)
    >>> log.returns, log.lengths
    (tensor([[-3.3000, -3.3000],
            [-3.3000, -3.3000]], dtype=torch.float64), tensor([[3, 3],
            [3, 3]]))
"""

from .batched_env import make_batched_env
from .episodes import evaluate_policies, identification_steps, play_episodes, run_episodes
from .records import EpisodeEnd, EpisodeLog
from .switch import fast_paths, fast_paths_enabled

__all__ = [
    "EpisodeEnd",
    "EpisodeLog",
    "evaluate_policies",
    "fast_paths",
    "fast_paths_enabled",
    "identification_steps",
    "make_batched_env",
    "play_episodes",
    "run_episodes",
]
