"""Humanoid-Navigation: walk to a goal region of a given radius, with a goal bonus of 1000; the
reward tells the tasks apart.

Task lists from the paper's Experiments section (near targets include the sources).
"""

from __future__ import annotations

import dataclasses

from .family import ModelSetting, SourceTraining, TaskFamily
from .rules import SuccessRateAtLeast


def _goal_and_radius(*rows: tuple[float, float, float]) -> list[dict]:
    return [{"goal": (float(x), float(y)), "radius": float(v)} for x, y, v in rows]


# fmt: off
FAMILY = TaskFamily(
    name="humanoid",
    display_name="Humanoid-Navigation",
    env_id="torchrl_bpr/HumanoidNav-v0",
    entry_point="torchrl_bpr.envs.humanoid:HumanoidNavEnv",
    max_steps=1000,
    param_names=("goal", "radius"),
    sources=_goal_and_radius(
        (0.6, 0.6, 0.4), (-0.55, 0.55, 0.35), (0.5, -0.5, 0.3), (-0.45, -0.45, 0.25)
    ),
    near_targets=_goal_and_radius(
        (0.55, 0.55, 0.4), (0.65, 0.65, 0.4), (-0.5, 0.5, 0.35), (-0.6, 0.6, 0.35),
        # (0.55, -0.55, 0.35): radius 0.35 next to a 0.3 source, kept as printed.
        (0.45, -0.45, 0.3), (0.55, -0.55, 0.35), (-0.5, -0.5, 0.25), (-0.4, -0.4, 0.25),
        (0.6, 0.6, 0.4), (-0.55, 0.55, 0.35), (0.5, -0.5, 0.3), (-0.45, -0.45, 0.25),
    ),
    far_targets=_goal_and_radius(
        (0.2, 0.7, 0.3), (-0.65, 0.2, 0.3), (0.25, -0.6, 0.3), (0, -0.8, 0.3)
    ),
    signal=("reward",),
    observation_dim=352,
    action_dim=17,
    discrete_actions=False,
    success_key="is_success",
    likelihood="mlp",
    likelihood_config={"variance": 1.0},  # the paper's xi^2 on Humanoid
    paper_model=ModelSetting("mlp", {"variance": 1.0}),  # xi^2 = 1, MSE fit
    # A source trains 150k frames, then on in steps of 25k (up to 300k) until it reaches its
    # goal in 9 of 10 episodes on its selection seeds and on its held-out seeds; the plain TD3
    # step (the trainer's default). Source 2 trains from seed offset 1: from its first seed it
    # reached its goal in at most 3 of 10 episodes up to 300k frames (its own task's
    # evaluations; docs/results.md).
    training=SourceTraining(algo="td3", frames=150_000, max_frames=300_000,
                            extend_frames=25_000, num_cells=(256, 256),
                            samples=100_000,  # the largest size of the paper's Table 4
                            model_samples=50_000, exploration=0.1, eval_episodes=10,
                            keep_best=True, confirm_heldout=True, seed_offsets={2: 1}),
    solved=SuccessRateAtLeast(0.9),
    eps_u=100.0,  # returns of about 300 to 1300, spread by falls and the goal bonus
    novelty_margin=400.0,  # about 1300 right, 340 with BPR on the far targets (Table 5)
    param_ranges={"goal": (-20.0, 20.0), "radius": (0.01, 10.0)},  # 1 cm: a step's travel
)
# fmt: on

#: The observation model that was tuned while looking at the 12 near targets' results
#: (``--domain torchrl_bpr.presets.humanoid:TARGET_TUNED``), kept as a labelled variant beside
#: the model the selection chooses on source data: 128x128 reward models (a belief update under
#: 10% of an env step), a Huber fit without the episode-ending steps and Student's t noise, under
#: which one step that every model misses (the rare goal bonus of 1000) moves the belief by
#: almost nothing.
TARGET_TUNED = dataclasses.replace(
    FAMILY, name="humanoid-target-tuned",
    display_name="Humanoid-Navigation (target-tuned model)",
    likelihood_config={"variance": 0.01, "df": 1.0, "num_cells": (128, 128),
                       "huber_delta": 0.3, "steps": 30_000, "fit_episode_ends": False})
