"""Lidar ranges against hand-computed geometry and against Box2D's own ray casts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from box2d_sim.lidar import beam_angles, front_facing, ray_circle_ranges, ray_segment_ranges
from box2d_sim.plugins import Lidar, LidarConfig, PluginSpec, cast_rays_box2d
from box2d_sim.world import CircleFootprint, PolygonFootprint, RobotModel, World


def _model(offset=(0.0, 0.0, 0.0), radius=0.2, **lidar) -> RobotModel:
    cfg = LidarConfig(offset=offset, fov=math.pi, beams=361, **lidar)
    return RobotModel(CircleFootprint(radius), [PluginSpec("lidar", "laser", cfg)])


def _scan(world: World, robot_name: str = "robot") -> np.ndarray:
    return world.robots[robot_name].get_plugin(Lidar).scan().ranges


def test_beam_angles_follow_laserscan_convention():
    a = beam_angles(math.pi, 361)
    assert a[0] == pytest.approx(-math.pi / 2)
    assert a[-1] == pytest.approx(math.pi / 2)
    assert a[180] == pytest.approx(0.0, abs=1e-6)
    assert np.diff(a) == pytest.approx(np.full(360, math.pi / 360))
    # Cast along the angles a LaserScan message carries (float32), so that whoever rebuilds
    # the rays from the message gets the sim's rays to the bit.
    assert float(np.float32(a[0])) == a[0]
    assert a[1] - a[0] == float(np.float32(math.pi / 360))


def test_wall_ahead_reads_distance_minus_offset():
    world = World()
    world.add_box("wall", (2.5, 0.0), (1.0, 10.0))  # face at x = 2
    world.add_robot("robot", _model(offset=(0.1, 0.0, 0.0)), (0.0, 0.0, 0.0))
    reading = world.robots["robot"].get_plugin(Lidar).scan()
    assert reading.angle_min == pytest.approx(-math.pi / 2)
    assert reading.angle_max == pytest.approx(math.pi / 2)
    assert reading.ranges.dtype == np.float32
    assert reading.ranges[180] == pytest.approx(1.9, abs=1e-5)  # 0 degrees
    assert reading.ranges[270] == pytest.approx(1.9 / math.cos(math.pi / 4), abs=1e-5)  # +45
    assert reading.ranges[90] == pytest.approx(1.9 / math.cos(math.pi / 4), abs=1e-5)  # -45
    assert math.isinf(reading.ranges[360])  # +90 degrees: parallel to the face, misses
    assert reading.laser_pose == pytest.approx((0.1, 0.0, 0.0))


def test_rotated_robot_rotates_the_scan():
    world = World()
    world.add_box("wall", (0.0, 3.5), (10.0, 1.0))  # face at y = 3
    world.add_robot("robot", _model(offset=(0.1, 0.0, 0.0)), (0.0, 0.0, math.pi / 2))
    assert _scan(world)[180] == pytest.approx(2.9, abs=1e-5)


def test_circle_ahead_reads_distance_minus_radius():
    world = World()
    world.add_circle("pillar", (3.0, 0.0), 0.4)
    world.add_robot("robot", _model(), (0.0, 0.0, 0.0))
    ranges = _scan(world)
    assert ranges[180] == pytest.approx(2.6, abs=1e-5)
    # A beam tangent-adjacent to the circle: elevation angle asin(r / d) bounds the hits.
    half_width = math.asin(0.4 / 3.0)
    angles = beam_angles(math.pi, 361)
    assert np.all(np.isfinite(ranges[np.abs(angles) < half_width - 1e-3]))
    assert np.all(np.isinf(ranges[np.abs(angles) > half_width + 1e-3]))


def test_misses_are_inf_and_own_footprint_is_never_seen():
    world = World()
    world.add_robot("robot", _model(offset=(0.0, 0.0, 0.0)), (0.0, 0.0, 0.0))
    assert np.all(np.isinf(_scan(world)))


def test_other_robots_are_seen():
    world = World()
    world.add_robot("robot", _model(), (0.0, 0.0, 0.0))
    square = RobotModel(PolygonFootprint(((-0.3, -0.3), (0.3, -0.3), (0.3, 0.3), (-0.3, 0.3))))
    world.add_robot("other", square, (2.0, 0.0, 0.0))
    round_model = RobotModel(CircleFootprint(0.25))
    world.add_robot("third", round_model, (0.0, 3.0, 0.0))
    ranges = _scan(world)
    assert ranges[180] == pytest.approx(1.7, abs=1e-5)
    assert ranges[360] == pytest.approx(2.75, abs=1e-5)


def test_beyond_range_max_is_inf_and_short_hits_clip_to_range_min():
    world = World()
    world.add_box("far", (12.0, 0.0), (1.0, 10.0))
    world.add_circle("near", (0.0, 0.3), 0.05)  # surface 0.25 m: beyond the footprint
    world.add_robot("robot", _model(range_min=0.3), (0.0, 0.0, 0.0))
    ranges = _scan(world)
    assert math.isinf(ranges[180])
    assert ranges[360] == pytest.approx(0.3)


def test_noise_is_seeded_clipped_and_keeps_misses_inf():
    def noisy_scan(seed: int) -> np.ndarray:
        world = World(seed=seed)
        world.add_box("wall", (2.5, 0.0), (1.0, 3.0))
        world.add_robot("robot", _model(noise_std=0.5, range_min=1.5, range_max=2.5), (0, 0, 0))
        return _scan(world)

    a, b, c = noisy_scan(7), noisy_scan(7), noisy_scan(8)
    np.testing.assert_array_equal(a, b)
    hit = np.isfinite(a)
    assert hit.sum() > 50
    assert not np.array_equal(a[hit], c[hit])
    assert np.all((a[hit] >= 1.5) & (a[hit] <= 2.5))
    assert np.any(a[hit] == np.float32(1.5)) and np.any(a[hit] == np.float32(2.5))
    # Misses stay misses whatever the noise: the same beams miss in every run.
    np.testing.assert_array_equal(np.isinf(a), np.isinf(c))


def test_pure_ray_functions_on_simple_cases():
    cos_a = np.array([1.0, 0.0, -1.0])
    sin_a = np.array([0.0, 1.0, 0.0])
    starts = np.array([[2.0, -1.0]])
    edges = np.array([[0.0, 2.0]])
    r = ray_segment_ranges((0.0, 0.0), cos_a, sin_a, starts, edges, 10.0)
    assert r[0] == pytest.approx(2.0) and math.isinf(r[1]) and math.isinf(r[2])
    assert math.isinf(ray_segment_ranges((0.0, 0.0), cos_a, sin_a, starts, edges, 1.5)[0])
    c = ray_circle_ranges((0.0, 0.0), cos_a, sin_a, np.array([[0.0, 5.0]]), np.array([1.0]), 10.0)
    assert math.isinf(c[0]) and c[1] == pytest.approx(4.0) and math.isinf(c[2])
    inside = ray_circle_ranges(
        (0.0, 0.0), cos_a, sin_a, np.array([[0.0, 0.0]]), np.array([1.0]), 10.0
    )
    assert np.all(np.isinf(inside))  # like Box2D: rays from inside a circle see nothing


def _cluttered_world(seed: int):
    rng = np.random.default_rng(seed)
    world = World(seed=seed)
    for i in range(12):
        kind = i % 3
        center = tuple(rng.uniform(-5.0, 5.0, 2))
        if kind == 0:
            world.add_box(f"box{i}", center, tuple(rng.uniform(0.1, 1.0, 2)), rng.uniform(-3, 3))
        elif kind == 1:
            world.add_circle(f"circle{i}", center, float(rng.uniform(0.05, 0.6)))
        else:
            k = int(rng.integers(3, 8))
            phis = np.sort(rng.uniform(0, 2 * math.pi, k))
            radius = rng.uniform(0.2, 0.7)
            pts = [
                (center[0] + radius * math.cos(p), center[1] + radius * math.sin(p)) for p in phis
            ]
            try:
                world.add_polygon(f"poly{i}", pts)
            except Exception:
                world.add_circle(f"poly{i}", center, radius)
    for i in range(3):
        world.add_moving_disc(f"person{i}", tuple(rng.uniform(-5.0, 5.0, 2)), 0.25)
    square = RobotModel(PolygonFootprint(((-0.3, -0.2), (0.3, -0.2), (0.3, 0.2), (-0.3, 0.2))))
    world.add_robot("other", square, (*rng.uniform(-4, 4, 2), rng.uniform(-3, 3)))
    model = _model(offset=(0.1, 0.05, 0.2), radius=0.15, range_max=8.0)
    world.add_robot("robot", model, (*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)))
    return world


@pytest.mark.parametrize("seed", range(25))
def test_vectorised_scan_agrees_with_box2d_raycast(seed):
    world = _cluttered_world(seed)
    reading = world.robots["robot"].get_plugin(Lidar).scan()
    lx, ly, lyaw = reading.laser_pose
    angles = lyaw + reading.angle_min + reading.angle_increment * np.arange(len(reading.ranges))
    normals = np.zeros((len(angles), 2))
    ref = cast_rays_box2d(world, (lx, ly), angles, 8.0, exclude_robot="robot", normals=normals)
    ours = reading.ranges.astype(np.float64)
    np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
    hit = np.isfinite(ref) & (ref >= 0.05)
    cos_inc = np.abs(np.cos(angles[hit]) * normals[hit, 0] + np.sin(angles[hit]) * normals[hit, 1])
    err = np.abs(ours[hit] - ref[hit])
    # Box2D works in float32; its error grows as 1 / cos(incidence) on grazing rays.
    assert np.all(err <= np.maximum(1e-5, 1e-6 / np.maximum(cos_inc, 1e-3))), err.max()


def _unculled_ranges(world: World, reading) -> np.ndarray:
    """The scan's ranges from every front-facing edge and every circle (nothing skipped)."""
    robot = world.robots["robot"]
    lidar = robot.get_plugin(Lidar)
    lx, ly, lyaw = reading.laser_pose
    angles = lidar._angles + lyaw
    cos_a, sin_a = np.cos(angles), np.sin(angles)
    geo = world.static_geometry()
    starts, edges, normals = geo.starts, geo.edges, geo.normals
    circles = [geo.circles, world.moving_circles()]
    for other in world.robots.values():
        if other is robot:
            continue
        circle, poly = other.footprint_world()
        if circle is not None:
            circles.append(circle[None, :])
        else:
            o_edges = np.roll(poly, -1, axis=0) - poly
            starts = np.concatenate([starts, poly])
            edges = np.concatenate([edges, o_edges])
            normals = np.concatenate([normals, np.column_stack([o_edges[:, 1], -o_edges[:, 0]])])
    visible = front_facing((lx, ly), starts, normals)
    rmax = lidar.config.range_max
    ranges = ray_segment_ranges((lx, ly), cos_a, sin_a, starts[visible], edges[visible], rmax)
    allc = np.concatenate(circles)
    ranges = np.minimum(
        ranges, ray_circle_ranges((lx, ly), cos_a, sin_a, allc[:, :2], allc[:, 2], rmax)
    )
    hit = np.isfinite(ranges)
    ranges[hit] = np.clip(ranges[hit], lidar.config.range_min, rmax)
    return ranges.astype(np.float32)


@pytest.mark.parametrize("seed", range(10))
def test_skipping_shapes_behind_the_laser_changes_no_range(seed):
    # A 180-degree scan skips shapes wholly behind the laser: the ranges stay bit-identical.
    world = _cluttered_world(seed)
    robot = world.robots["robot"]
    rng = np.random.default_rng(seed)
    for _ in range(8):
        robot.set_pose(*rng.uniform(-5, 5, 2), rng.uniform(-4, 4))
        reading = robot.get_plugin(Lidar).scan()
        np.testing.assert_array_equal(reading.ranges, _unculled_ranges(world, reading))
