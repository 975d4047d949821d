"""The in-process Gym env: the env contract, determinism, reward and termination."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from drl_local_planner.safety import CostmapView, StopZone
from training.envs import InProcessNavEnv, NavEnvConfig, NavTask, RewardConfig, make_vec_env

SMALL = NavEnvConfig(
    sim={
        "generate": True,
        "num_static_obstacles": 6,
        "num_moving_obstacles": 2,
        "max_goal_distance": 4.0,
    }
)


def test_check_env_passes():
    check_env(InProcessNavEnv(SMALL), skip_render_check=True)


def _rollout(seed: int, steps: int = 40):
    env = InProcessNavEnv(SMALL)
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(99)
    trace = [(obs["maps"].copy(), obs["vector"].copy())]
    rewards, flags = [], []
    for _ in range(steps):
        obs, reward, term, trunc, step_info = env.step(int(rng.integers(28)))
        trace.append((obs["maps"].copy(), obs["vector"].copy()))
        rewards.append(reward)
        flags.append((term, trunc, step_info["pose"]))
        if term or trunc:
            obs, _ = env.reset()
    return info["world_id"], trace, rewards, flags


def test_same_seed_same_episode_other_seed_differs():
    a, b, c = _rollout(3), _rollout(3), _rollout(4)
    assert a[0] == b[0]
    for (ma, va), (mb, vb) in zip(a[1], b[1]):
        np.testing.assert_array_equal(ma, mb)
        np.testing.assert_array_equal(va, vb)
    assert a[2] == b[2] and a[3] == b[3]
    assert a[0] != c[0]


def test_observation_is_in_range_and_goal_in_robot_frame():
    env = InProcessNavEnv(SMALL)
    obs, info = env.reset(seed=1)
    assert obs["maps"].shape == (3, 60, 60) and obs["maps"].dtype == np.float32
    assert obs["maps"].min() >= 0.0 and obs["maps"].max() <= 1.0
    # At reset the three history frames are the same frame.
    np.testing.assert_array_equal(obs["maps"][0], obs["maps"][2])
    gx, gy = obs["vector"][:2]
    distance = np.hypot(info["goal"][0] - info["start"][0], info["goal"][1] - info["start"][1])
    # The local goal is at the look-ahead (2 m) along the path or the goal itself if closer.
    assert np.hypot(gx, gy) <= max(2.0, distance) + 1e-3


def test_reward_by_hand():
    task = NavTask(RewardConfig(progress_per_metre=100.0), max_steps=3)
    task.start((0.0, 0.0), (1.0, 0.0))
    reward, term, trunc, facts = task.step((0.1, 0.0), collided=False)
    assert reward == pytest.approx(-5.0 + 100.0 * 0.1)
    assert (term, trunc) == (False, False)
    reward, term, trunc, facts = task.step((0.85, 0.0), collided=False)
    assert reward == pytest.approx(-5.0 + 100.0 * 0.75 + 500.0)
    assert term and not trunc and facts["arrived"]

    task.start((0.0, 0.0), (1.0, 0.0))
    reward, term, trunc, facts = task.step((0.05, 0.0), collided=True)
    assert reward == pytest.approx(-5.0 + 5.0 - 500.0)
    assert term and not trunc and facts["collision"] and not facts["arrived"]


def test_truncated_at_the_step_limit_not_terminated():
    task = NavTask(RewardConfig(), max_steps=2)
    task.start((0.0, 0.0), (5.0, 0.0))
    assert task.step((0.0, 0.0), False)[1:3] == (False, False)
    _, term, trunc, facts = task.step((0.0, 0.0), False)
    assert (term, trunc) == (False, True) and facts["timeout"]


def test_vec_env_auto_resets_and_reports_episodes():
    vec = make_vec_env(2, seed=0, sim=dict(SMALL.sim), max_steps=5)
    obs, _ = vec.reset(seed=0)
    assert obs["maps"].shape == (2, 3, 60, 60)
    finished = []
    for _ in range(6):
        *_, infos = vec.step(np.array([3, 3]))  # (v, w) = (0, 0)
        finished += [info["episode"] for info in infos if "episode" in info]
    assert finished and all(e["length"] <= 5 for e in finished)
    assert any(e["timeout"] for e in finished)


def test_curriculum_params_apply_at_reset():
    env = InProcessNavEnv(SMALL)
    env.set_curriculum(
        {
            "num_static_obstacles": 0,
            "num_moving_obstacles": 0,
            "min_goal_distance": 1.0,
            "max_goal_distance": 1.5,
        }
    )
    _, info = env.reset(seed=0)
    assert "static0_moving0" in info["world_id"]
    distance = np.hypot(info["goal"][0] - info["start"][0], info["goal"][1] - info["start"][1])
    assert 1.0 - 1e-6 <= distance <= 1.5 + 1e-6
    with pytest.raises(ValueError, match="unknown scenario key"):
        env.set_curriculum({"obstacles": 3})


def _facing_a_wall(tmp_path, stop_zone: bool = False, **config) -> InProcessNavEnv:
    """The robot 0.55 m in front of a wall (its edge 0.35 m from it), goal behind the wall;
    ``config``: further NavEnvConfig fields."""
    model = Path(__file__).resolve().parents[1] / "box2d_sim/models/robot.model.yaml"
    world = tmp_path / "wall.world.yaml"
    world.write_text(
        "bounds: [0.0, 0.0, 4.0, 4.0]\n"
        "obstacles:\n"
        "  - {type: wall, name: wall, start: [1.5, 0.8], end: [1.5, 3.2], thickness: 0.1}\n"
        f"robots:\n  - {{name: robot, model: {model}, pose: [0.9, 2.0, 0.0]}}\n"
    )
    env = InProcessNavEnv(
        NavEnvConfig(sim={"world_file": str(world)}, stop_zone=stop_zone, **config)
    )
    env.reset(seed=0, options={"task": {"start": (0.9, 2.0, 0.0), "goal": (3.0, 2.0)}})
    return env


def test_training_through_the_stop_zone_holds_the_robot_short_of_a_wall(tmp_path):
    full_ahead, turn_left = 24, 6  # (0.6, 0.0) and (0.0, 0.9) in the action table
    plain = _facing_a_wall(tmp_path, stop_zone=False)
    for _ in range(10):
        _, _, terminated, _, info = plain.step(full_ahead)
        if terminated:
            break
    assert info["collision"], "without the stop zone the robot drives into the wall"
    assert info["stop_zone"] is None

    guarded = _facing_a_wall(tmp_path, stop_zone=True)
    reasons = []
    for _ in range(10):
        _, reward, terminated, _, info = guarded.step(full_ahead)
        reasons.append(info["stop_zone"])
        assert not terminated
    assert reasons[0] is None and "lethal" in reasons[-1], reasons
    held = info["pose"]
    _, _, _, _, info = guarded.step(full_ahead)
    assert info["pose"] == pytest.approx(held, abs=1e-3), "a stopped action moves nothing"
    assert reward < 0.0, "standing still at the wall costs the step penalty"
    _, _, _, _, info = guarded.step(turn_left)
    assert info["stop_zone"] is None, "turning in place is let through"
    assert info["pose"][2] > held[2] + 0.03


def test_a_one_period_stop_zone_leaves_a_braking_base_too_little_room(tmp_path):
    """Why ~stop_zone_decel exists: the shipped base brakes at 1 m/s^2, so a command zeroed
    by a stop zone that looks one period ahead still ends in the wall."""
    env = _facing_a_wall(tmp_path, stop_zone=False)
    zone = StopZone(env.sim.footprint_radius(), horizon=env.sim.control_period)
    zeroed_at = None
    for _ in range(10):
        grid, resolution, origin = env.costmap_view()
        view = CostmapView(grid, resolution, tuple(origin), env.robot_pose())
        blocked = zone.check(view, (0.6, 0.0)) is not None
        if blocked and zeroed_at is None:
            zeroed_at = (env.robot_pose()[0], env.robot_velocity()[0])
        _, _, terminated, _, info = env.step_velocity(0.0 if blocked else 0.6, 0.0)
        if terminated:
            break
    assert zeroed_at is not None, "the stop zone zeroed the command"
    assert info["collision"], f"zeroed at x, v = {zeroed_at}, and still hit the wall"


def test_no_progress_reward_scales_with_the_time_since_progress():
    task = NavTask(RewardConfig(no_progress=-5.0), max_steps=10)
    task.start((0.0, 0.0), (5.0, 0.0))
    assert task.step((0.0, 0.0), False, without_progress=0.0)[0] == pytest.approx(-5.0)
    assert task.step((0.0, 0.0), False, without_progress=0.5)[0] == pytest.approx(-7.5)
    assert task.step((0.0, 0.0), False, without_progress=1.0)[0] == pytest.approx(-10.0)
    # The paper's reward (the default) has no such term, whatever the time since progress.
    plain = NavTask(RewardConfig(), max_steps=10)
    plain.start((0.0, 0.0), (5.0, 0.0))
    assert plain.step((0.0, 0.0), False, without_progress=1.0)[0] == pytest.approx(-5.0)


def test_no_progress_reward_needs_the_time_since_progress_in_the_observation():
    with pytest.raises(ValueError, match=r"reward\.no_progress.*progress_horizon > 0"):
        NavEnvConfig.from_dict({"reward": {"no_progress": -5.0}})
    config = NavEnvConfig.from_dict(
        {"reward": {"no_progress": -5.0}, "observation": {"progress_horizon": 4}}
    )
    assert config.reward.no_progress == -5.0


def test_standing_still_costs_more_the_longer_it_lasts(tmp_path):
    """The robot stands in front of the wall: the step reward falls over the horizon, then
    stays at step + no_progress; the observation's last value is what it is scaled by."""
    env = _facing_a_wall(
        tmp_path,
        observation={"progress_horizon": 4},
        reward=RewardConfig(no_progress=-5.0),
    )
    stand = 3  # (v, w) = (0, 0)
    rewards, scaled_by = [], []
    for _ in range(7):
        obs, reward, terminated, _, _ = env.step(stand)
        assert not terminated
        rewards.append(reward)
        scaled_by.append(float(obs["vector"][4]))
    assert scaled_by == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0, 1.0])
    assert rewards == pytest.approx([-5.0 - 5.0 * s for s in scaled_by], abs=1e-3)
