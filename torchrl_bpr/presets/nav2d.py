"""2-D Navigation (the paper's Section V-A): reach a goal in the plane; tasks differ in the goal,
so only the reward tells them apart.

Task lists from the paper's Experiments section; the near targets include the sources, as the
paper lists them. ``docs/envs.md`` describes the env, ``docs/settings.md`` how the settings
were chosen.
"""

from __future__ import annotations

from .family import ModelSetting, SourceTraining, TaskFamily
from .rules import TerminatedRateAtLeast


def _goals(*goals: tuple[float, float]) -> list[dict]:
    return [{"goal": (float(x), float(y))} for x, y in goals]


# fmt: off
FAMILY = TaskFamily(
    name="nav2d",
    display_name="2-D Navigation",
    env_id="torchrl_bpr/Nav2d-v0",
    entry_point="torchrl_bpr.envs.nav2d:Nav2dEnv",
    max_steps=100,
    param_names=("goal",),
    sources=_goals((10, 10), (-9, 9), (-7, -7), (8, -8)),
    near_targets=_goals(
        (10.5, 10), (10, 9.5), (-8.5, 9), (-9, 9.5), (-6.5, -7), (-7, -7.5),
        (7.5, -8), (8, -7.5), (10, 10), (-9, 9), (-7, -7), (8, -8),
    ),
    far_targets=_goals((0, 10), (0, -9), (-8, 0), (9, 0)),
    signal=("reward",),  # tasks differ only in the reward function: (s, a, r)
    observation_dim=2,
    action_dim=2,
    discrete_actions=False,
    success_key="is_success",
    likelihood="gp",
    # The paper's fixed GP hyperparameters are overconfident on rewards of size ~10 far from the
    # zero prior mean; fitted by marginal likelihood they identify the goal in ~1.5 steps.
    likelihood_config={"fit_hyperparameters": True, "fit_iterations": 200},
    # lr 1e-3 with 128x128 networks keeps the goal once found (3e-4 with 256x256 lost it).
    paper_model=ModelSetting("gp", {}, samples=2000),  # delta 1, l 2, eps^2 0.1, N 2000
    training=SourceTraining(algo="td3", frames=8_000, max_frames=32_000, lr=1e-3,
                            num_cells=(128, 128), samples=2000, model_samples=200,
                            exploration=0.3, eval_episodes=10,
                            # the step its committed library was trained with (rebuilt bit for bit)
                            td3_update="torchrl"),
    solved=TerminatedRateAtLeast(1.0),  # reaches the goal in every episode
    # Returns run from about -40 (right policy) to -1500 (wrong); a target 0.5 off its source
    # moves the right policy's return by a few tens.
    eps_u=50.0,
    # Near targets cost the library at most ~230 below U_min, far ones ~600 or more.
    novelty_margin=250.0,
    # A step moves at most 1 per axis from (0, 0): in 100 steps the agent reaches |x|, |y| <= 100.
    param_ranges={"goal": (-100.0, 100.0)},
)
# fmt: on
