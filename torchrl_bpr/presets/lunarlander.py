"""LunarLander with shifted engine commands (the paper's Section V-B): land while the engines
receive ``clip(command + power, -1, 1)``; the dynamics tell the tasks apart.

Task lists from the paper's Experiments section (near targets include the sources).
"""

from __future__ import annotations

from .family import ModelSetting, SourceTraining, TaskFamily
from .rules import MeanReturnAtLeast

# fmt: off
FAMILY = TaskFamily(
    name="lunarlander",
    display_name="LunarLander",
    env_id="torchrl_bpr/LunarLanderPower-v0",
    entry_point="torchrl_bpr.envs.lunarlander:LunarLanderPowerEnv",
    max_steps=1000,
    param_names=("power",),
    sources=[{"power": p} for p in ((0.5, 0.0), (-0.5, 0.0), (0.0, 0.5))],
    near_targets=[
        {"power": p}
        for p in (
            (0.45, 0.0), (-0.45, 0.0), (0.0, 0.45), (0.55, 0.0), (-0.55, 0.0),
            (0.0, 0.55), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5),
        )
    ],
    far_targets=[{"power": (0.5, 0.5)}, {"power": (-0.5, 0.5)}],
    signal=("next_observation",),
    observation_dim=8,
    action_dim=2,
    discrete_actions=False,
    likelihood="gp",
    # gamma 0.98, lr 1e-3 and 10k random frames: rl-baselines3-zoo's tuned TD3 settings for
    # LunarLanderContinuous. Source 2 (no usable left booster) solves on no seed tried: it is
    # retrained from seed offset 2, evaluated every 25k frames and kept at its best.
    paper_model=ModelSetting("gp", {}, samples=2000),  # delta 1, l 2, eps^2 0.1, N 2000
    training=SourceTraining(algo="td3", frames=200_000, max_frames=800_000,
                            extend_frames=25_000, gamma=0.98, lr=1e-3,
                            init_random_frames=10_000, num_cells=(256, 256), samples=2000,
                            model_samples=500, exploration=0.1, eval_episodes=10,
                            keep_best=True, seed_offsets={2: 2},
                            # the step its committed library was trained with (rebuilt bit for bit)
                            td3_update="torchrl"),
    solved=MeanReturnAtLeast(200),
    eps_u=50.0,  # returns span about -200 to +280; a landing's return varies by tens
    novelty_margin=100.0,  # sources solve at 200+, far targets bring them to about -33
    # The engines take clip(command + power, -1, 1): a shift of +-1 leaves the policy half of
    # each engine's command range, +-2 none of it.
    param_ranges={"power": (-1.0, 1.0)},
)
# fmt: on
