"""LunarLanderContinuous with an additive constant engine power and a fixed terrain.

The paper's third domain (Section V-A-3): gymnasium's ``LunarLander-v3`` with
``continuous=True``; each task adds a constant ``power = (main, lateral)`` to the engine
command, so tasks differ in the transition function. The paper fixes the environment's random
seed so that the moon surface is the same in every episode and the dynamics are learnable;
here only the terrain is fixed (from its own RNG), and the random initial push of the lander
still follows the reset seed.

Examples:
    >>> import numpy as np
    >>> from torchrl_bpr.envs import LunarLanderPowerEnv
    >>> env = LunarLanderPowerEnv(power=(0.5, 0.0))
    >>> obs, _ = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    >>> info["applied_action"].tolist()
    [0.5, 0.0]
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils import EzPickle

from ._checks import non_negative_int, vector
from ._extras import missing_extra

try:
    from gymnasium.envs.box2d import lunar_lander as _ll
    from gymnasium.envs.box2d.lunar_lander import LunarLander
except (ImportError, DependencyNotInstalled) as _err:  # no Box2D
    raise missing_extra("LunarLander", "box2d", _err) from _err

__all__ = ["LunarLanderPowerEnv"]


class LunarLanderPowerEnv(LunarLander):
    """Continuous LunarLander whose engines receive ``clip(clip(a, -1, 1) + power, -1, 1)``.

    The action keeps gymnasium's meaning: ``a[0]`` is the main-engine throttle (off below 0,
    50%..100% from 0 to 1), ``a[1]`` the lateral booster (off in ``(-0.5, 0.5)``, left below,
    right above). ``power`` shifts that command before gymnasium interprets it, so e.g.
    ``power=(0.5, 0)`` fires the main engine at 75% when the agent commands 0 and makes it fire
    from ``a[0] > -0.5`` on, and ``power=(-0.5, 0)`` keeps it off until ``a[0] > 0.5``. The fuel
    cost in the reward is charged on the engines that actually fire. Observation (8) and reward
    are gymnasium's. The 1000-step limit is the ``TimeLimit`` of the registered id
    ``"torchrl_bpr/LunarLanderPower-v0"``.

    The terrain (the 11 random chunk heights of the moon surface) is drawn from
    ``numpy.random.default_rng(terrain_seed)`` at every reset, so it is identical in every
    episode and every task; gymnasium's own draws are left in place, so the initial random
    force, and the engine dispersion noise, follow the reset seed exactly as in
    ``LunarLander-v3``. The one physics step gymnasium takes inside ``reset`` is taken
    without the extra power, so the initial-state distribution is the same for all tasks.

    Args:
        power: the additive constant ``(main, lateral)`` engine command, the task parameter.

    Keyword Args:
        terrain_seed: seed of the fixed terrain.
        render_mode: as gymnasium's LunarLander.

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_bpr.envs  # registers the ids
        >>> env = gym.make("torchrl_bpr/LunarLanderPower-v0", power=(0.0, 0.5))
        >>> env.action_space.shape, env.spec.max_episode_steps
        ((2,), 1000)
    """

    def __init__(
        self,
        power: tuple[float, float] = (0.0, 0.0),
        *,
        terrain_seed: int = 0,
        render_mode: str | None = None,
    ) -> None:
        checked_power = vector("power", power, 2)
        checked_seed = non_negative_int("terrain_seed", terrain_seed)
        LunarLander.__init__(self, render_mode=render_mode, continuous=True)
        EzPickle.__init__(self, power, terrain_seed=terrain_seed, render_mode=render_mode)
        self.power = checked_power
        self.terrain_seed = checked_seed
        self._in_reset = False
        self._terrain = np.zeros(11)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self._in_reset = True
        try:
            obs, info = super().reset(seed=seed, options=options)
        finally:
            self._in_reset = False
        # gymnasium drew a random terrain from np_random; replace it by the fixed one. The lander
        # starts at the top of the viewport, far above any terrain, so the one physics step
        # taken inside reset cannot have touched the discarded surface.
        self._rebuild_terrain()
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        command = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        applied = command if self._in_reset else np.clip(command + self.power, -1.0, 1.0)
        obs, reward, terminated, truncated, info = super().step(applied)
        info = {**info, "applied_action": applied.astype(np.float32)}
        return obs, reward, terminated, truncated, info

    @property
    def terrain(self) -> np.ndarray:
        """The surface heights at the 11 chunk edges (world units), fixed by ``terrain_seed``."""
        return self._terrain.copy()

    def _rebuild_terrain(self) -> None:
        # Same construction as gymnasium's LunarLander.reset, with the heights from a fixed RNG.
        W = _ll.VIEWPORT_W / _ll.SCALE
        H = _ll.VIEWPORT_H / _ll.SCALE
        chunks = 11
        height = np.random.default_rng(self.terrain_seed).uniform(0, H / 2, size=(chunks + 1,))
        chunk_x = [W / (chunks - 1) * i for i in range(chunks)]
        for k in range(chunks // 2 - 2, chunks // 2 + 3):  # the flat landing pad
            height[k] = self.helipad_y
        smooth_y = [0.33 * (height[i - 1] + height[i + 0] + height[i + 1]) for i in range(chunks)]
        self._terrain = np.asarray(smooth_y, dtype=np.float64)
        self.world.DestroyBody(self.moon)
        self.moon = self.world.CreateStaticBody(shapes=_ll.edgeShape(vertices=[(0, 0), (W, 0)]))
        self.sky_polys = []
        for i in range(chunks - 1):
            p1 = (chunk_x[i], smooth_y[i])
            p2 = (chunk_x[i + 1], smooth_y[i + 1])
            self.moon.CreateEdgeFixture(vertices=[p1, p2], density=0, friction=0.1)
            self.sky_polys.append([p1, p2, (p2[0], H), (p1[0], H)])
        self.moon.color1 = (0.0, 0.0, 0.0)
        self.moon.color2 = (0.0, 0.0, 0.0)
