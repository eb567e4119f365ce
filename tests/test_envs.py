"""Tests of the five task families (torchrl_bpr.envs): dynamics, rewards, limits, specs."""

from __future__ import annotations

import math
import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import torchrl_bpr.envs as bpr_envs
from torchrl_bpr.envs import (
    AntNavEnv,
    CartPoleForceEnv,
    HumanoidNavEnv,
    LunarLanderPowerEnv,
    Nav2dEnv,
    get_domain,
    make,
    make_gym,
)
from torchrl_bpr.presets import BUILTIN_NAMES

DOMAIN_NAMES = list(BUILTIN_NAMES)
DOMAINS = {name: get_domain(name) for name in DOMAIN_NAMES}


# --------------------------------------------------------------------------- domains as data


def test_get_domain_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="nav2d.*cartpole.*lunarlander.*ant.*humanoid"):
        get_domain("pendulum")


@pytest.mark.parametrize(
    "name, n_sources, n_near, n_far, max_steps, params, signal",
    [
        ("nav2d", 4, 12, 4, 100, ("goal",), ("reward",)),
        ("cartpole", 2, 6, 2, 100, ("force",), ("next_observation",)),
        ("lunarlander", 3, 9, 2, 1000, ("power",), ("next_observation",)),
        ("ant", 4, 12, 4, 100, ("goal", "gear"), ("reward", "next_observation")),
        ("humanoid", 4, 12, 4, 1000, ("goal", "radius"), ("reward",)),
    ],
)
def test_domain_lists_match_paper(name, n_sources, n_near, n_far, max_steps, params, signal):
    info = get_domain(name)
    assert info.name == name and info.env_id in gym.registry
    assert get_domain(f"torchrl_bpr.presets.{name}:FAMILY") is info
    assert (len(info.sources), len(info.near_targets), len(info.far_targets)) == (
        n_sources,
        n_near,
        n_far,
    )
    assert info.max_steps == max_steps and info.param_names == params and info.signal == signal
    assert gym.spec(info.env_id).max_episode_steps == max_steps
    for task in info.sources + info.near_targets + info.far_targets:
        assert tuple(task) == params
    # Every source is among the paper's near targets, no far target is a source.
    vectors = [info.as_vector(t) for t in info.near_targets]
    for source in info.sources:
        assert info.as_vector(source) in vectors
    for far in info.far_targets:
        assert far not in info.sources


def test_domain_values_spot_checks():
    assert DOMAINS["nav2d"].sources[1] == {"goal": (-9.0, 9.0)}
    assert DOMAINS["nav2d"].far_targets[3] == {"goal": (9.0, 0.0)}
    assert [t["force"] for t in DOMAINS["cartpole"].far_targets] == [8.0, -8.0]
    assert DOMAINS["lunarlander"].sources[2] == {"power": (0.0, 0.5)}
    assert DOMAINS["ant"].near_targets[2] == {"goal": (1.1, -1.1), "gear": 90.0}
    assert DOMAINS["humanoid"].sources[3] == {"goal": (-0.45, -0.45), "radius": 0.25}
    assert DOMAINS["humanoid"].far_targets[3] == {"goal": (0.0, -0.8), "radius": 0.3}
    # Each ant near target is within 0.15 in goal and 10 in gear of one source.
    ant = DOMAINS["ant"]
    for target in ant.near_targets:
        t = np.array(ant.as_vector(target))
        dists = [np.abs(t - np.array(ant.as_vector(s))) for s in ant.sources]
        assert any((d[:2] <= 0.1 + 1e-9).all() and d[2] <= 10 for d in dists), target


def test_registration_is_idempotent():
    bpr_envs.register_envs()
    bpr_envs.register_envs()
    for info in DOMAINS.values():
        assert info.env_id in gym.registry


# --------------------------------------------------------------------------- 2-D navigation


def test_nav2d_known_actions_positions_rewards_and_goal_termination():
    env = Nav2dEnv(goal=(3.0, 4.0))
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.tolist() == [0.0, 0.0]
    # Out-of-range actions are clipped to [-1, 1].
    actions = [(1.0, 1.0), (5.0, 1.0), (1.0, 0.5), (0.0, 1.0)]
    expected_pos = [(1.0, 1.0), (2.0, 2.0), (3.0, 2.5), (3.0, 3.5)]
    for i, (action, pos) in enumerate(zip(actions, expected_pos)):
        obs, reward, terminated, truncated, _ = env.step(np.array(action, dtype=np.float32))
        clipped = np.clip(action, -1, 1)
        expected_reward = -math.dist(pos, (3.0, 4.0)) - 0.1 * float(np.sum(np.square(clipped)))
        np.testing.assert_allclose(obs, pos)
        assert reward == pytest.approx(expected_reward)
        # Only the last position (3, 3.5) is within 0.5 of the goal.
        assert terminated == (i == 3) and not truncated


def _nav2d_step_numpy(position, goal, action, ctrl_cost_weight=0.1, goal_tolerance=0.5):
    """The dynamics and reward of Nav2dEnv's docstring in numpy expressions."""
    action = np.clip(np.asarray(action, dtype=np.float32).reshape(2), -1.0, 1.0)
    position = (position + action).astype(np.float32)
    distance = float(np.linalg.norm(position.astype(np.float64) - goal))
    ctrl_cost = ctrl_cost_weight * float(np.sum(np.square(action, dtype=np.float64)))
    return position, -distance - ctrl_cost, distance <= goal_tolerance, distance


def test_nav2d_step_is_bit_for_bit_its_numpy_expressions():
    rng = np.random.default_rng(0)
    for episode in range(40):
        goal = rng.uniform(-12, 12, 2)
        env = Nav2dEnv(goal=tuple(goal))
        env.reset(seed=episode)
        position = np.zeros(2, dtype=np.float32)
        for t in range(100):
            action = (rng.normal(size=2) * rng.choice([1e-3, 1.0, 3.0])).astype(np.float32)
            if t == 30 and episode % 4 == 0:
                action[episode % 8 // 4] = np.inf if episode % 8 else -np.inf
            obs, reward, terminated, truncated, info = env.step(action)
            position, want_reward, want_terminated, distance = _nav2d_step_numpy(
                position, goal, action)
            assert obs.dtype == np.float32 and np.array_equal(obs, position)
            assert type(reward) is float and reward == want_reward
            assert type(terminated) is bool and terminated == want_terminated
            assert info["distance"] == distance and not truncated
    # NaN actions propagate as numpy's clip propagates them.
    env = Nav2dEnv(goal=(3.0, 4.0))
    env.reset(seed=0)
    obs, reward, terminated, _, _ = env.step(np.array([np.nan, 0.5], dtype=np.float32))
    assert np.isnan(obs[0]) and obs[1] == 0.5 and math.isnan(reward) and not terminated


def test_nav2d_truncates_at_100_steps():
    env = make_gym("nav2d", goal=(10.0, 10.0))
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        assert truncated == (t == 100)


# --------------------------------------------------------------------------- CartPole


def _cartpole_at(env: CartPoleEnv, state) -> CartPoleEnv:
    env.reset(seed=0)
    env.state = np.array(state, dtype=np.float64)
    return env


@pytest.mark.parametrize("action", [0, 1])
@pytest.mark.parametrize("force", [5.0, -8.0])
def test_cartpole_extra_force_changes_transition(force, action):
    state = (0.1, -0.2, 0.03, 0.1)
    obs0, *_ = _cartpole_at(CartPoleForceEnv(force=0.0), state).step(action)
    obs1, *_ = _cartpole_at(CartPoleForceEnv(force=force), state).step(action)
    # Same as gymnasium's CartPole driven by the total force (+-10 + F').
    ref = CartPoleEnv()
    ref.force_mag = abs((10.0 if action == 1 else -10.0) + force)
    ref_action = int((10.0 if action == 1 else -10.0) + force > 0)
    ref_obs, *_ = _cartpole_at(ref, state).step(ref_action)
    np.testing.assert_allclose(obs1, ref_obs, rtol=0, atol=1e-6)
    # Positions integrate the old velocities (Euler): unchanged by F' in one step.
    assert obs1[0] == pytest.approx(obs0[0]) and obs1[2] == pytest.approx(obs0[2])
    assert abs(obs1[1] - obs0[1]) > 1e-3


def test_cartpole_step_is_bit_for_bit_gymnasiums_under_the_total_force():
    rng = np.random.default_rng(0)
    for episode, force in enumerate((0.0, 5.0, -8.0, 3.3)):
        env, ref = CartPoleForceEnv(force=force), CartPoleEnv()
        env.reset(seed=episode)
        ref.reset(seed=episode)
        for t in range(300):
            theta, theta_dot = env.state[2], env.state[3]
            # a balancing push most of the time, a random one otherwise; int and numpy ints
            action = int(theta + 0.5 * theta_dot > 0) if rng.random() < 0.8 else int(
                rng.integers(2))
            action = (action, np.int64(action), np.int32(action))[t % 3]
            total = (10.0 if action == 1 else -10.0) + force
            ref.force_mag = abs(total)
            obs, reward, terminated, _, info = env.step(action)
            ref_obs, _, ref_terminated, _, _ = ref.step(int(total > 0))
            assert np.array_equal(env.state, ref.state) and env.state.dtype == np.float64
            assert obs.dtype == np.float32 and np.array_equal(obs, ref_obs)
            assert terminated == ref_terminated and info["applied_force"] == total
            assert reward == (1.0 if abs(env.state[2]) < env.reward_angle else 0.0)
            if terminated:
                break
    for bad in (2, -1, 0.5, "1"):
        with pytest.raises(AssertionError, match="invalid"):
            _cartpole_at(CartPoleForceEnv(), (0.0, 0.0, 0.0, 0.0)).step(bad)


def test_cartpole_velocity_difference_matches_force_over_mass():
    # Pole upright and at rest: the extra force accelerates the cart by
    # F' / (M (1 - m / (4/3 M))) (cart-pole equations at theta = 0), over tau = 0.02 s.
    state = (0.0, 0.0, 0.0, 0.0)
    force = 5.0
    a, *_ = _cartpole_at(CartPoleForceEnv(force=0.0), state).step(1)
    b, *_ = _cartpole_at(CartPoleForceEnv(force=force), state).step(1)
    env = CartPoleForceEnv()
    m, big_m, tau = env.masspole, env.total_mass, env.tau
    expected = force / big_m * (1 + m / (4.0 / 3.0 * big_m - m)) * tau
    assert b[1] - a[1] == pytest.approx(expected, rel=1e-5)
    assert expected == pytest.approx(force / big_m * tau, rel=0.1)  # the F'/M tau leading term


def test_cartpole_reward_is_angle_threshold_and_fall_terminates():
    env = CartPoleForceEnv(force=5.0)
    _, reward, terminated, *_ = _cartpole_at(env, (0, 0, 0.05, 0)).step(0)
    assert reward == 1.0 and not terminated
    # Between the reward threshold (6 deg) and the fall angle (12 deg): no reward, no end.
    _, reward, terminated, *_ = _cartpole_at(env, (0, 0, 0.15, 0)).step(0)
    assert reward == 0.0 and not terminated
    _, reward, terminated, *_ = _cartpole_at(env, (0, 0, 0.25, 0)).step(0)
    assert reward == 0.0 and terminated
    _, _, terminated, *_ = _cartpole_at(env, (2.5, 0, 0, 0)).step(0)
    assert terminated


def test_cartpole_balancing_policy_truncates_at_100_with_return_100():
    env = make_gym("cartpole", force=5.0)
    obs, _ = env.reset(seed=0)
    total = 0.0
    for t in range(1, 101):
        obs, reward, terminated, truncated, _ = env.step(int(obs[2] + 0.5 * obs[3] > 0))
        total += reward
        assert not terminated
        assert truncated == (t == 100)
    assert total == 100.0


# --------------------------------------------------------------------------- LunarLander


def test_lunarlander_terrain_fixed_across_seeds_and_tasks():
    env = LunarLanderPowerEnv(power=(0.5, 0.0))
    first_obs, _ = env.reset(seed=1)
    terrain = env.terrain
    vertices = [tuple(f.shape.vertices) for f in env.moon.fixtures]
    second_obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(env.terrain, terrain)
    assert [tuple(f.shape.vertices) for f in env.moon.fixtures] == vertices
    # The random initial push still follows the reset seed.
    assert not np.allclose(first_obs, second_obs)
    other = LunarLanderPowerEnv(power=(0.0, 0.5))
    other.reset(seed=3)
    np.testing.assert_array_equal(other.terrain, terrain)
    # The terrain is chosen by terrain_seed alone.
    reseeded = LunarLanderPowerEnv(power=(0.5, 0.0), terrain_seed=1)
    reseeded.reset(seed=1)
    assert not np.allclose(reseeded.terrain, terrain)


def test_lunarlander_initial_state_is_task_independent():
    a, _ = LunarLanderPowerEnv(power=(0.5, 0.0)).reset(seed=4)
    b, _ = LunarLanderPowerEnv(power=(-0.5, 0.0)).reset(seed=4)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("power", [(0.5, 0.0), (-0.5, 0.0), (0.0, 0.5)])
def test_lunarlander_power_changes_transitions(power):
    base = LunarLanderPowerEnv(power=(0.0, 0.0))
    shifted = LunarLanderPowerEnv(power=power)
    obs_a, _ = base.reset(seed=0)
    obs_b, _ = shifted.reset(seed=0)
    np.testing.assert_array_equal(obs_a, obs_b)
    # A command that the shift moves across an engine's dead band.
    command = {(0.5, 0.0): (0.0, 0.0), (-0.5, 0.0): (0.4, 0.0), (0.0, 0.5): (0.0, 0.3)}[power]
    action = np.array(command, dtype=np.float32)
    for _ in range(5):
        obs_a, *_ = base.step(action)
        obs_b, _, _, _, info = shifted.step(action)
    np.testing.assert_allclose(info["applied_action"], np.clip(action + power, -1, 1))
    assert np.abs(obs_a[:6] - obs_b[:6]).max() > 1e-3


def test_lunarlander_applied_action_is_clipped_sum():
    env = LunarLanderPowerEnv(power=(0.5, -0.5))
    env.reset(seed=0)
    *_, info = env.step(np.array([0.8, -0.2], dtype=np.float32))
    np.testing.assert_allclose(info["applied_action"], [1.0, -0.7], atol=1e-6)


def test_lunarlander_heuristic_recipe_lands_where_the_power_only_shifts_the_command(tmp_path):
    """recipes/lunarlander_heuristic.py: gymnasium's controller, with the power subtracted
    from its command, lands under main +0.5 as in LunarLander-v3 (>= 200 on seed 0); the
    recipe covers every source and target power once."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).parents[1] / "recipes" / "lunarlander_heuristic.py"
    spec = importlib.util.spec_from_file_location("lunarlander_heuristic", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    out = tmp_path / "heuristic.json"
    result = recipe.main(["--episodes", "1", "--out", str(out)])
    by_power = {tuple(row["power"]): row for row in json.loads(out.read_text())["powers"]}
    assert len(by_power) == len(result["powers"]) == 11
    assert by_power[(0.5, 0.0)]["mean_return"] >= 200
    assert by_power[(0.5, 0.0)]["returns"] == recipe.controller_returns((0.5, 0.0), 1)


# --------------------------------------------------------------------------- Ant-Navigation


@pytest.mark.parametrize("gear", [50.0, 210.0])
def test_ant_gear_reaches_mujoco_model_and_goal_in_obs(gear):
    env = make_gym("ant", goal=(-0.9, 0.9), gear=gear)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.unwrapped.model.actuator_gear[:, 0], np.full(8, gear))
    assert obs.shape == (109,) and env.observation_space.shape == (109,)
    np.testing.assert_array_equal(obs[-2:], [-0.9, 0.9])
    np.testing.assert_allclose(obs[:2], env.unwrapped.data.qpos[:2])  # torso x-y is observed
    assert env.action_space.shape == (8,)


def test_ant_goal_can_be_left_out_of_obs():
    env = AntNavEnv(goal=(1.0, 1.0), gear=50.0, goal_in_observation=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (107,) == env.observation_space.shape


def test_ant_reward_and_goal_termination():
    env = AntNavEnv(goal=(1.0, -1.0), gear=100.0)
    env.reset(seed=0)
    action = np.full(8, 2.0, dtype=np.float32)  # clipped to 1
    _, reward, terminated, _, info = env.step(action)
    assert not terminated and not info["is_success"]
    assert info["reward_ctrl"] == pytest.approx(-0.5 * 8)
    assert reward == pytest.approx(-info["distance"] + info["reward_ctrl"] + info["reward_contact"])
    # Torso placed on the goal: within 0.2 after one step, so the episode ends.
    qpos, qvel = env.init_qpos.copy(), np.zeros(env.model.nv)
    qpos[:2] = env.goal
    env.set_state(qpos, qvel)
    _, _, terminated, _, info = env.step(np.zeros(8, dtype=np.float32))
    assert terminated and info["is_success"] and info["distance"] <= 0.2


@pytest.mark.parametrize("terminate", [False, True])
def test_ant_unhealthy_terminates_only_when_asked(terminate):
    kwargs = {"terminate_when_unhealthy": True} if terminate else {}  # default: no termination
    env = AntNavEnv(goal=(1.0, 1.0), gear=150.0, **kwargs)
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[2] = 1.5  # torso above the healthy range (0.2, 1.0)
    env.set_state(qpos, np.zeros(env.model.nv))
    _, reward, terminated, _, info = env.step(np.zeros(8, dtype=np.float32))
    assert not info["is_healthy"] and not info["is_success"] and reward < 0
    assert terminated == terminate


# --------------------------------------------------------------------------- Humanoid-Navigation


def test_humanoid_action_bounds_and_goal_in_obs():
    env = make_gym("humanoid", goal=(0.5, -0.5), radius=0.3)
    obs, _ = env.reset(seed=0)
    space = env.action_space
    assert space.shape == (17,)
    np.testing.assert_array_equal(space.low, np.full(17, -0.4, dtype=np.float32))
    np.testing.assert_array_equal(space.high, np.full(17, 0.4, dtype=np.float32))
    assert obs.shape == (352,) == env.observation_space.shape
    np.testing.assert_array_equal(obs[-2:], [0.5, -0.5])


def test_humanoid_clips_actions():
    env = HumanoidNavEnv(goal=(0.6, 0.6), radius=0.4)
    env.reset(seed=0)
    *_, info = env.step(np.ones(17, dtype=np.float32))
    assert info["reward_ctrl"] == pytest.approx(-0.1 * 17 * 0.4**2, rel=1e-6)


@pytest.mark.parametrize("offset, reached", [(0.0, True), (0.2, True), (0.45, False)])
def test_humanoid_radius_termination_and_bonus(offset, reached):
    env = HumanoidNavEnv(goal=(0.6, 0.6), radius=0.3)
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[:2] = env.goal + np.array([offset, 0.0])
    env.set_state(qpos, np.zeros(env.model.nv))
    _, reward, terminated, _, info = env.step(np.zeros(17, dtype=np.float32))
    assert info["is_success"] == reached == env.reached()
    assert info["is_healthy"]  # standing: only the goal can end the episode here
    assert terminated == reached
    expected = 5.0 - info["distance"] + (1000.0 if reached else 0.0) + info["reward_contact"]
    assert reward == pytest.approx(expected + info["reward_ctrl"])


def test_humanoid_fall_terminates():
    env = HumanoidNavEnv(goal=(0.6, 0.6), radius=0.4)
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[2] = 0.5
    env.set_state(qpos, np.zeros(env.model.nv))
    _, reward, terminated, _, info = env.step(np.zeros(17, dtype=np.float32))
    assert terminated and not info["is_healthy"] and info["reward_survive"] == 0.0


# --------------------------------------------------------------------------- API checks


@pytest.mark.filterwarnings("ignore:.*Box observation space .*infinity")
@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_gymnasium_check_env(name):
    env = make_gym(name, **DOMAINS[name].sources[0])
    # Rendering is skipped: "human" needs a display, which CI machines lack.
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_torchrl_check_env_specs(name):
    env = make(name, **DOMAINS[name].sources[0])
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_make_returns_float32_and_paper_dims(name):
    info = DOMAINS[name]
    torch.manual_seed(0)
    env = make(name, **info.near_targets[0], seed=0)
    assert env.observation_spec["observation"].dtype == torch.float32
    td = env.rollout(3)
    assert td["observation"].dtype == torch.float32
    assert td["next", "observation"].dtype == torch.float32
    assert td["next", "reward"].dtype == torch.float32
    assert td["observation"].shape[-1] == info.observation_dim
    assert env.action_spec.shape[-1] == info.action_dim
    if info.discrete_actions:  # one-hot, as torchrl's default GymEnv for Discrete
        assert (td["action"].sum(-1) == 1).all()


def test_make_is_seeded():
    def first_obs(seed):
        return make("lunarlander", power=(0.5, 0.0), seed=seed).reset()["observation"]

    torch.testing.assert_close(first_obs(3), first_obs(3))
    assert not torch.equal(first_obs(3), first_obs(4))


def test_make_requires_all_task_params():
    with pytest.raises(TypeError, match="gear"):
        make("ant", goal=(1.0, 1.0))
    with pytest.raises(ValueError, match="valid domains"):
        make("walker", goal=(1.0, 1.0))


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("cls, kwargs, name", [
    (Nav2dEnv, {"goal": (NAN, 0.0)}, "goal"),
    (Nav2dEnv, {"goal": (1.0, 2.0, 3.0)}, "goal"),
    (Nav2dEnv, {"goal": "far"}, "goal"),
    (Nav2dEnv, {"goal_tolerance": -0.5}, "goal_tolerance"),
    (Nav2dEnv, {"ctrl_cost_weight": INF}, "ctrl_cost_weight"),
    (CartPoleForceEnv, {"force": INF}, "force"),
    (CartPoleForceEnv, {"force": NAN}, "force"),
    (CartPoleForceEnv, {"reward_angle": 0.0}, "reward_angle"),
    (LunarLanderPowerEnv, {"power": (NAN, 0.0)}, "power"),
    (LunarLanderPowerEnv, {"power": (0.0, -INF)}, "power"),
    (LunarLanderPowerEnv, {"terrain_seed": -1}, "terrain_seed"),
    (AntNavEnv, {"gear": 0.0}, "gear"),
    (AntNavEnv, {"gear": -50.0}, "gear"),
    (AntNavEnv, {"goal": (INF, 1.0)}, "goal"),
    (AntNavEnv, {"healthy_z_range": (1.0, 0.2)}, "healthy_z_range"),
    (AntNavEnv, {"reset_noise_scale": -0.1}, "reset_noise_scale"),
    (HumanoidNavEnv, {"radius": -1.0}, "radius"),
    (HumanoidNavEnv, {"radius": NAN}, "radius"),
    (HumanoidNavEnv, {"goal": (0.6,)}, "goal"),
    (HumanoidNavEnv, {"goal_bonus": INF}, "goal_bonus"),
    (HumanoidNavEnv, {"contact_cost_weight": -1.0}, "contact_cost_weight"),
])
def test_constructors_refuse_meaningless_parameters(cls, kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name} must be .*got {re.escape(repr(kwargs[name]))}"):
        cls(**kwargs)


def test_factory_refuses_bad_parameters_at_construction():
    with pytest.raises(ValueError, match="gear must be a finite number > 0"):
        make_gym("ant", goal=(1.0, 1.0), gear=-1.0)
    with pytest.raises(ValueError, match="goal must be 2 finite numbers"):
        make("nav2d", goal=(NAN, 1.0))


def test_check_task_refuses_unknown_missing_and_non_finite_parameters():
    nav = get_domain("nav2d")
    assert nav.check_task({"goal": [1, 2]}) == {"goal": (1, 2)}
    with pytest.raises(ValueError, match=r"unknown \['gaol'\]"):
        nav.check_task({"goal": [1, 2], "gaol": 3})
    with pytest.raises(ValueError, match=r"unknown \['goal_tolerance'\]"):
        nav.check_task({"goal": [1, 2], "goal_tolerance": 3})
    with pytest.raises(ValueError, match=r"missing \['gear'\]"):
        get_domain("ant").check_task({"goal": [1, 1]})
    with pytest.raises(ValueError, match="'goal' must be 2 finite numbers"):
        nav.check_task({"goal": [NAN, 1]})
    with pytest.raises(ValueError, match="'force' must be a finite number"):
        get_domain("cartpole").check_task({"force": [5.0]})
    for info in DOMAINS.values():
        for task in info.sources + info.near_targets + info.far_targets:
            assert info.check_task(task) == task


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


def test_a_transform_on_a_float32_domain_nests_no_transformed_env():
    """torchrl warns about a TransformedEnv inside a TransformedEnv: make gives a plain env."""
    import warnings

    from torchrl.envs import TransformedEnv
    from torchrl.envs.transforms import StepCounter

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = TransformedEnv(make("nav2d", goal=(10.5, 10.0)), StepCounter())
    assert not [w for w in caught if "Nested TransformedEnv" in str(w.message)]
    assert env.rollout(2)["next", "step_count"].reshape(-1).tolist() == [1, 2]
