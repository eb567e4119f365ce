"""CartPole with an extra horizontal force (the paper's Section V-B): balance for 100 steps while
a constant force ``F'`` pushes the cart; the dynamics tell the tasks apart.

Task lists from the paper's Experiments section (near targets include the sources).
"""

from __future__ import annotations

from .family import ModelSetting, SourceTraining, TaskFamily
from .rules import MeanReturnAtLeast

FAMILY = TaskFamily(
    name="cartpole",
    display_name="CartPole",
    env_id="torchrl_bpr/CartPoleForce-v0",
    entry_point="torchrl_bpr.envs.cartpole:CartPoleForceEnv",
    max_steps=100,
    param_names=("force",),
    sources=[{"force": 5.0}, {"force": -5.0}],
    near_targets=[{"force": f} for f in (4.5, 5.0, 5.5, -5.5, -5.0, -4.5)],
    far_targets=[{"force": 8.0}, {"force": -8.0}],
    signal=("next_observation",),
    observation_dim=4,
    action_dim=2,
    discrete_actions=True,
    likelihood="gp",
    paper_model=ModelSetting("gp", {}, samples=2000),  # delta 1, l 2, eps^2 0.1, N 2000
    training=SourceTraining(algo="dqn", frames=40_000, max_frames=100_000, num_cells=(64, 64),
                            samples=2000, model_samples=200, exploration=0.1, eval_episodes=10),
    solved=MeanReturnAtLeast(95),  # of 100
    eps_u=10.0,  # returns in [0, 100]; a 0.5 N change moves a good policy by a few steps
    novelty_margin=25.0,  # near targets return 92-100, far ones 29-78 per episode
    # Twice the cart's own push (force_mag 10 N): past +-10 N no action stops the cart; beyond
    # +-20 N every episode ends within a few steps whatever the policy does.
    param_ranges={"force": (-20.0, 20.0)},
)
