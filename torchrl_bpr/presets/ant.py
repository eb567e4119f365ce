"""Ant-Navigation (the paper's Section V-B): walk to a goal with a given actuator gear; reward
and dynamics both tell the tasks apart.

The paper's prose pairs goals (1,1), (-1,1), (-1,-1), (1,-1) with gears 50..200, but its target
list is built around (1,1,50), (1,-1,100), (-1,1,150), (-1,-1,200); the sources follow the
target list, so that every near target has a close source task (``docs/envs.md``).
"""

from __future__ import annotations

from .family import ModelSetting, SourceTraining, TaskFamily
from .rules import SuccessRateAtLeast


def _goal_and_gear(*rows: tuple[float, float, float]) -> list[dict]:
    return [{"goal": (float(x), float(y)), "gear": float(v)} for x, y, v in rows]


# fmt: off
FAMILY = TaskFamily(
    name="ant",
    display_name="Ant-Navigation",
    env_id="torchrl_bpr/AntNav-v0",
    entry_point="torchrl_bpr.envs.ant:AntNavEnv",
    max_steps=100,
    param_names=("goal", "gear"),
    sources=_goal_and_gear((1, 1, 50), (1, -1, 100), (-1, 1, 150), (-1, -1, 200)),
    near_targets=_goal_and_gear(
        (1.1, 1.1, 60), (0.9, 0.9, 40), (1.1, -1.1, 90), (0.9, -0.9, 110),
        (-1.1, 1.1, 160), (-0.9, 0.9, 140), (-1.1, -1.1, 190), (-0.9, -0.9, 210),
        (1, 1, 50), (1, -1, 100), (-1, 1, 150), (-1, -1, 200),
    ),
    far_targets=_goal_and_gear((1, 0, 50), (-0.9, 0, 100), (0, -0.8, 150), (0, 0.9, 200)),
    signal=("reward", "next_observation"),
    observation_dim=109,
    action_dim=8,
    discrete_actions=False,
    success_key="is_success",
    likelihood="mlp",
    likelihood_config={"variance": 0.1},  # the paper's xi^2 on Ant
    # The paper gives no budget. A source trains 100k frames, then on in steps of 25k (up to
    # 300k) until it reaches the goal in 9 of 10 episodes on its selection seeds and on its
    # held-out seeds; the plain TD3 step (the trainer's default).
    paper_model=ModelSetting("mlp", {"variance": 0.1}),  # xi^2 = 0.1, MSE fit
    training=SourceTraining(algo="td3", frames=100_000, max_frames=300_000,
                            extend_frames=25_000, num_cells=(256, 256),
                            samples=100_000,  # the largest size of the paper's Table 4
                            model_samples=50_000, exploration=0.1, eval_episodes=10,
                            keep_best=True, confirm_heldout=True),
    solved=SuccessRateAtLeast(0.9),
    eps_u=20.0,  # returns about -50 (right policy) to -300 (wrong), as the paper's Table 3
    novelty_margin=100.0,  # not measured yet: check against the library's near and far returns
    param_ranges={"goal": (-20.0, 20.0), "gear": (1.0, 1000.0)},  # gymnasium's Ant: gear 150
)
# fmt: on
