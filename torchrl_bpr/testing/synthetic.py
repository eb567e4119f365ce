"""Synthetic tasks with known linear-Gaussian dynamics, for tests and the tutorial.

Task j: ``s' = s + A_j a + noise_std * eps`` with ``eps ~ N(0, I)``, reward ``-|s'|``. The
belief over such tasks must concentrate on the generating one: a check of the whole pipeline
whose right answer is known.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["LinearGaussianEnv", "linear_gaussian_transitions"]


def linear_gaussian_transitions(
    A: torch.Tensor, num_samples: int, *, noise_std: float = 0.05, seed: int = 0
) -> TensorDict:
    """``num_samples`` transitions of the task with matrix ``A`` ``[d, a]``, batch ``[N]``."""
    g = torch.Generator().manual_seed(seed)
    d, a = A.shape
    s = torch.rand(num_samples, d, generator=g) * 4 - 2
    act = torch.rand(num_samples, a, generator=g) * 2 - 1
    nxt = s + act @ A.mT + noise_std * torch.randn(num_samples, d, generator=g)
    return TensorDict(
        observation=s, action=act,
        next=TensorDict(observation=nxt, reward=-nxt.norm(dim=-1, keepdim=True),
                        done=torch.zeros(num_samples, 1, dtype=torch.bool),
                        batch_size=[num_samples]),
        batch_size=[num_samples],
    )


class LinearGaussianEnv(EnvBase):
    """A torchrl env with linear-Gaussian dynamics ``s' = s + A a + noise``.

    Args:
        A: ``[obs_dim, action_dim]`` dynamics matrix.

    Keyword Args:
        noise_std: transition noise.
        max_steps: episode length (truncation).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = LinearGaussianEnv(torch.eye(2))
        >>> check_env_specs(env, seed=0)
    """

    def __init__(self, A: torch.Tensor, *, noise_std: float = 0.05, max_steps: int = 20):
        super().__init__(batch_size=torch.Size([]))
        self.A = torch.as_tensor(A, dtype=torch.float32)
        d, a = self.A.shape
        self.noise_std = noise_std
        self.max_steps = max_steps
        self.observation_spec = Composite(
            observation=Unbounded(shape=(d,)), step_count=Unbounded(shape=(1,), dtype=torch.int64)
        )
        self.state_spec = Composite(step_count=Unbounded(shape=(1,), dtype=torch.int64))
        self.action_spec = Bounded(-1.0, 1.0, shape=(a,))
        self.reward_spec = Unbounded(shape=(1,))
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())
        self._gen = torch.Generator()

    def _reset(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        d = self.A.shape[0]
        obs = torch.rand(d, generator=self._gen) * 2 - 1
        return TensorDict(
            observation=obs, step_count=torch.zeros(1, dtype=torch.int64),
            done=torch.zeros(1, dtype=torch.bool), terminated=torch.zeros(1, dtype=torch.bool),
            truncated=torch.zeros(1, dtype=torch.bool),
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        s, a = tensordict["observation"], tensordict["action"]
        nxt = s + self.A @ a + self.noise_std * torch.randn(s.shape, generator=self._gen)
        count = tensordict["step_count"] + 1
        truncated = count >= self.max_steps
        return TensorDict(
            observation=nxt, step_count=count, reward=-nxt.norm(dim=-1, keepdim=True),
            done=truncated.clone(), terminated=torch.zeros(1, dtype=torch.bool),
            truncated=truncated,
        )

    def _set_seed(self, seed: int | None):
        self._gen.manual_seed(0 if seed is None else int(seed))
