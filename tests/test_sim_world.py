"""World stepping: time, determinism, drive limits and timeout, collisions, raster."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from box2d_sim.errors import CommandError
from box2d_sim.loaders import load_world
from box2d_sim.plugins import (
    DiffDrive,
    DiffDriveConfig,
    LaserReading,
    LidarConfig,
    MovingObstacles,
    MovingObstaclesConfig,
    OdometryReading,
    PluginSpec,
)
from box2d_sim.world import CircleFootprint, RobotModel, World

PKG = os.path.join(os.path.dirname(__file__), os.pardir, "box2d_sim")
DEFAULT_WORLD = os.path.join(PKG, "worlds", "default.world.yaml")


def _model(lidar_rate: float = 5.0, **drive) -> RobotModel:
    return RobotModel(
        CircleFootprint(0.2),
        [
            PluginSpec("diff_drive", "drive", DiffDriveConfig(**drive)),
            PluginSpec("lidar", "laser", LidarConfig(beams=90, update_rate=lidar_rate)),
        ],
    )


def _open_world(**drive):
    world = World(seed=0)
    robot = world.add_robot("robot", _model(**drive), (0.0, 0.0, 0.0))
    return world, robot, robot.get_plugin(DiffDrive)


def test_time_is_exact_and_dt_must_be_a_substep_multiple():
    world = World(physics_hz=50.0)
    for _ in range(1000):
        world.step(0.2)
    assert world.time == 200.0
    assert world.substep_count == 10000
    with pytest.raises(ValueError, match="multiple"):
        world.step(0.03)
    with pytest.raises(ValueError, match="multiple"):
        world.step(0.0)


def test_readings_per_step_follow_update_rate():
    for rate, expected in [(10.0, 2), (5.0, 1), (0.0, 1)]:
        world = World()
        world.add_robot("robot", _model(lidar_rate=rate), (0.0, 0.0, 0.0))
        report = world.step(0.2)
        scans = report.readings["robot"]["laser"]
        assert len(scans) == expected, rate
        assert all(isinstance(s, LaserReading) for s in scans)
        assert scans[-1].stamp == pytest.approx(0.2)
        odom = report.readings["robot"]["drive"]
        assert len(odom) == 1 and isinstance(odom[0], OdometryReading)
    world = World()
    world.add_robot("robot", _model(lidar_rate=2.5), (0.0, 0.0, 0.0))
    counts = [len(world.step(0.2).readings["robot"]["laser"]) for _ in range(4)]
    assert counts == [0, 1, 0, 1]


def test_accel_limit_from_standstill():
    world, robot, drive = _open_world(max_linear_accel=1.0, max_angular_accel=3.0)
    drive.command(0.6, 0.9)
    world.step(0.2)
    assert drive.v == pytest.approx(0.2)
    assert drive.w == pytest.approx(0.6)
    v, w = robot.velocity
    assert v == pytest.approx(0.2, abs=1e-5) and w == pytest.approx(0.6, abs=1e-5)
    drive.command(0.6, 0.9)
    world.step(0.4)
    assert drive.v == pytest.approx(0.6) and drive.w == pytest.approx(0.9)


def test_clamping_and_non_finite_commands():
    world, robot, drive = _open_world()
    assert drive.command(1e9, 0.0) is True
    assert drive.target == (1.0, 0.0)
    assert drive.command(-1.0, -1e9) is True
    assert drive.target == (0.0, -1.5)  # no reverse by default
    assert drive.command(0.5, 0.3) is False
    world.step(0.2)
    for bad in [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 0.0)]:
        with pytest.raises(CommandError, match="non-finite"):
            drive.command(*bad)
        assert drive.target == (0.0, 0.0)
    world.step(0.02)
    assert drive.v == 0.0 and robot.velocity[0] == 0.0  # a NaN stops the base


def test_drive_stops_within_cmd_timeout_without_new_commands():
    world, robot, drive = _open_world(cmd_timeout=0.5, max_linear_accel=100.0)
    drive.command(1.0, 0.0)  # stamped now: t = 0
    positions = []
    for _ in range(10):
        world.step(0.1)
        positions.append(robot.pose[0])
    # Moving until the timeout, standing still from t = 0.5 on.
    assert positions[3] > positions[2] > 0.0
    assert drive.timed_out and drive.v == 0.0 and robot.velocity == (0.0, 0.0)
    assert positions[4] == pytest.approx(0.5, abs=1e-6)
    assert positions[-1] == positions[4]
    # Fresh commands start it again.
    drive.command(1.0, 0.0)
    world.step(0.1)
    assert robot.pose[0] > positions[-1]


def test_explicit_stamps_decide_staleness():
    world, robot, drive = _open_world(cmd_timeout=0.5)
    world.step(1.0)
    drive.command(0.5, 0.0, stamp=0.2)  # already 0.8 s old
    world.step(0.2)
    assert robot.pose[0] == 0.0


def test_set_pose_teleports_and_stops():
    world, robot, drive = _open_world()
    drive.command(1.0, 1.0)
    world.step(1.0)
    robot.set_pose(3.0, -1.0, 1.0)
    assert robot.pose == pytest.approx((3.0, -1.0, 1.0), abs=1e-6)
    assert robot.velocity == (0.0, 0.0)
    world.step(0.2)
    assert robot.pose == pytest.approx((3.0, -1.0, 1.0), abs=1e-6)


def test_collision_with_wall_reported_once_per_step_with_name_and_point():
    world = World()
    world.add_wall("north_wall", (-5.0, 1.0), (5.0, 1.0), thickness=0.1)
    world.add_circle("pillar", (5.0, 5.0), 0.3)
    robot = world.add_robot("robot", _model(), (0.0, 0.0, math.pi / 2))
    drive = robot.get_plugin(DiffDrive)
    hits_per_step = []
    for _ in range(15):
        drive.command(0.5, 0.0)
        report = world.step(0.2)
        hits_per_step.append(report.collisions)
    first = next(i for i, c in enumerate(hits_per_step) if c)
    assert all(not c for c in hits_per_step[:first])
    # The footprint (r 0.2) reaches the wall face (y 0.95) after 0.75 m: 0.125 m during
    # the 0.5 s ramp to 0.5 m/s, the rest at 0.5 m/s, so at t = 1.75 s (the ninth step).
    assert first == 8
    for collisions in hits_per_step[first:]:
        assert len(collisions) == 1  # once per step, however many substeps touched
        c = collisions[0]
        assert (c.robot, c.hit) == ("robot", "north_wall")
        assert c.point[1] == pytest.approx(0.95, abs=0.03)
        assert abs(c.point[0]) < 0.05
    # The wall holds the robot: it never gets through.
    assert robot.pose[1] < 0.95 - 0.15


def test_collision_with_other_robot_reported_for_both():
    world = World()
    a = world.add_robot("a", _model(), (0.0, 0.0, 0.0))
    world.add_robot("b", _model(), (0.6, 0.0, math.pi))
    a.get_plugin(DiffDrive).command(0.5, 0.0)
    found = set()
    for _ in range(5):
        a.get_plugin(DiffDrive).command(0.5, 0.0)
        found |= {(c.robot, c.hit) for c in world.step(0.2).collisions}
    assert found == {("a", "b"), ("b", "a")}


def _rollout(seed: int, steps: int = 60):
    spec = load_world(DEFAULT_WORLD)
    spec.robots[0].model.plugins[1].config.noise_std = 0.02
    world, robots = spec.build(seed)
    robot = robots["robot"]
    drive = robot.get_plugin(DiffDrive)
    poses, scans, people, collisions = [], [], [], []
    cmd_rng = np.random.default_rng(1234)  # the same actions for every world seed
    for _ in range(steps):
        drive.command(float(cmd_rng.uniform(0.0, 0.8)), float(cmd_rng.uniform(-0.9, 0.9)))
        report = world.step(0.2)
        poses.append(robot.pose)
        scans.append(report.readings["robot"]["laser"][0].ranges)
        people.append(world.moving_circles())
        collisions.append([(c.robot, c.hit, c.point) for c in report.collisions])
    return np.array(poses), np.array(scans), np.array(people), collisions


def test_same_seed_same_rollout_other_seed_different():
    a, b, c = _rollout(5), _rollout(5), _rollout(6)
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(x, y)
    assert a[3] == b[3]
    assert not np.array_equal(a[1], c[1])  # noise and people differ
    assert not np.array_equal(a[2], c[2])


def test_moving_obstacles_walk_inside_bounds_at_bounded_speed():
    world = World(seed=3)
    world.add_box("block", (0.0, 0.0), (1.0, 1.0))
    cfg = MovingObstaclesConfig(count=4, radius=0.25, speed=(0.3, 1.0), bounds=(-3, -3, 3, 3))
    plugin = world.add_plugin(MovingObstacles("people", cfg))
    start = world.moving_circles()
    for x, y, r in start:
        assert world.clearance(x, y) >= r  # spawned in free space
    prev = start
    for _ in range(200):
        world.step(0.2)
        now = world.moving_circles()
        speed = np.hypot(*(now[:, :2] - prev[:, :2]).T) / 0.2
        assert np.all(speed <= 1.0 + 1e-3)
        assert np.all(np.abs(now[:, :2]) <= 3.0 - 0.25 + 1e-4)
        prev = now
    assert np.all(np.hypot(*(prev[:, :2] - start[:, :2]).T) > 0.0)
    assert len(plugin.bodies) == 4


def test_rasterize_marks_cells_of_static_geometry():
    world = World()
    world.add_box("box", (1.05, 0.55), (0.5, 0.3))  # x 0.8..1.3, y 0.4..0.7
    world.add_circle("disc", (0.25, 0.25), 0.08)
    grid = world.rasterize(0.1, (0.0, 0.0), 20, 10)
    assert grid.shape == (10, 20) and grid.dtype == np.uint8
    assert set(np.unique(grid)) <= {0, 100}
    expected = np.zeros((10, 20), np.uint8)
    expected[4:7, 8:13] = 100  # cells whose centres lie inside the box
    expected[2, 1:4] = expected[1:4, 2] = 100  # centre cell and its 4 neighbours (0.1 m)
    np.testing.assert_array_equal(grid, expected)


def test_occupancy_roundtrip_through_geometry():
    rng = np.random.default_rng(0)
    occ = rng.random((30, 40)) < 0.2
    world = World()
    world.add_occupancy(occ, 0.1, (-2.0, 1.0))
    grid = world.rasterize(0.1, (-2.0, 1.0), 40, 30)
    np.testing.assert_array_equal(grid == 100, occ)
    # Row runs and their vertical repeats are merged: far fewer boxes than cells.
    assert len(world.static_geometry().polygons) < occ.sum()
