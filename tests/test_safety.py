"""Safety filters, each alone, then composed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drl_local_planner.safety import (
    ZERO_TWIST,
    CostmapView,
    SafetyConfig,
    SafetyError,
    SafetyLayer,
    StalenessGuard,
    StopZone,
    VelocityLimiter,
    finite_guard,
)

# 5 x 5 m grid at 0.05 m, origin (0, 0); cell mx covers x in [0.05 mx, 0.05 (mx + 1)).
# The round robot (r = 0.2 m) stands at (2.0, 2.5) facing +x: its front is at x = 2.2.
RES = 0.05
POSE = (2.0, 2.5, 0.0)


def grid_with(cells=()):
    grid = np.zeros((100, 100), dtype=np.int8)
    for my, mx in cells:
        grid[my, mx] = 100
    return grid


def wall_ahead():
    # lethal cells at x in [2.30, 2.35): 0.1 m ahead of the footprint, y from 2.25 to 2.80
    return grid_with((my, 46) for my in range(45, 56))


def view(grid, pose=POSE):
    return CostmapView(grid=grid, resolution=RES, origin_xy=(0.0, 0.0), robot_pose=pose)


# --------------------------------------------------------------------------- staleness


def test_staleness_guard():
    guard = StalenessGuard({"costmap": 0.5, "odom": 0.3})
    assert guard.check(10.0, {"costmap": 9.6, "odom": 9.8}) is None
    assert guard.check(10.0, {"costmap": 9.4, "odom": 9.8}) == (
        "costmap is 0.600 s old (timeout 0.500 s)"
    )
    assert guard.check(10.0, {"costmap": 9.9}) == "no odom received yet"
    assert guard.check(10.0, {"costmap": 9.9, "odom": None}) == "no odom received yet"
    reason = guard.check(10.0, {"costmap": 11.0, "odom": 10.0})
    assert reason is not None and "in the future" in reason
    assert "not finite" in guard.check(10.0, {"costmap": float("nan"), "odom": 10.0})
    assert "not finite" in guard.check(float("inf"), {"costmap": 10.0, "odom": 10.0})
    # fresh again after stale
    assert guard.check(20.0, {"costmap": 19.9, "odom": 19.9}) is None
    with pytest.raises(SafetyError, match="timeout of odom"):
        StalenessGuard({"odom": 0.0})


# --------------------------------------------------------------------------- finite guard


def test_finite_guard():
    assert finite_guard((0.2, -0.3)) is None
    assert finite_guard((0.2, float("nan"))) == "command holds 1 non-finite value(s)"
    q = np.zeros(28)
    q[[3, 5]] = [np.inf, -np.inf]
    assert finite_guard(q, "Q values") == "Q values holds 2 non-finite value(s)"
    assert finite_guard(np.zeros((3, 60, 60), np.float32), "observation") is None
    assert finite_guard("fast", "command") == "command is not numeric"
    assert finite_guard([], "command") == "command is empty"


# --------------------------------------------------------------------------- limiter


def test_velocity_limiter_clamps_speed():
    lim = VelocityLimiter(max_v=0.6, min_v=0.0, max_w=0.9, max_acc_v=100.0, max_acc_w=100.0)
    assert lim.limit((1.0, 2.0), (0.6, 0.9), 0.2) == (0.6, 0.9)
    assert lim.limit((-0.5, -2.0), (0.0, 0.0), 0.2) == (0.0, -0.9)
    assert lim.limit((0.3, 0.1), (0.0, 0.0), 0.2) == (0.3, 0.1)


def test_velocity_limiter_clamps_acceleration():
    lim = VelocityLimiter(max_v=0.6, min_v=-0.2, max_w=0.9, max_acc_v=0.5, max_acc_w=1.0)
    # 0.5 m/s^2 * 0.2 s = 0.1 m/s; 1 rad/s^2 * 0.2 s = 0.2 rad/s
    v, w = lim.limit((0.6, -0.9), (0.0, 0.9), 0.2)
    assert (v, w) == pytest.approx((0.1, 0.7))
    v, w = lim.limit((-0.2, 0.9), (0.3, 0.0), 0.2)
    assert (v, w) == pytest.approx((0.2, 0.2))
    # no time passed (or time went back): no change at all
    assert lim.limit((0.6, 0.9), (0.3, 0.1), 0.0) == pytest.approx((0.3, 0.1))
    assert lim.limit((0.6, 0.9), (0.3, 0.1), -1.0) == pytest.approx((0.3, 0.1))
    with pytest.raises(SafetyError, match=r"min_v 0\.5 > max_v 0\.2"):
        VelocityLimiter(max_v=0.2, min_v=0.5)
    with pytest.raises(SafetyError, match="max_acc_v must be finite and > 0"):
        VelocityLimiter(max_acc_v=0.0)


def test_default_limits_let_every_training_action_through():
    lim = VelocityLimiter()
    # the policy may jump from (0, -0.9) to (0.6, 0.9) in one 0.2 s period, as in training
    assert lim.limit((0.6, 0.9), (0.0, -0.9), 0.2) == pytest.approx((0.6, 0.9))


# --------------------------------------------------------------------------- stop zone


def test_stop_zone_obstacle_ahead_stops_full_speed():
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    grid = wall_ahead()
    # 0.6 m/s for 0.2 s: front at 2.32 >= 2.30 -> stop
    reason = zone.check(view(grid), (0.6, 0.0))
    assert reason is not None and "lethal" in reason
    # 0.4 m/s: front at 2.28 < 2.30 -> allowed
    assert zone.check(view(grid), (0.4, 0.0)) is None
    # rotating in place does not move a round footprint
    assert zone.check(view(grid), (0.0, 0.9)) is None
    assert zone.check(view(grid), (0.0, -0.9)) is None


def test_stop_zone_keeps_room_to_brake():
    # A base braking at 1 m/s^2 from 0.4 m/s still travels 0.08 m after the period's 0.08 m:
    # front at 2.36 >= 2.30. One period alone (front at 2.28) lets it through.
    grid = wall_ahead()
    assert StopZone(0.2, horizon=0.2).check(view(grid), (0.4, 0.0)) is None
    braking = StopZone(0.2, horizon=0.2, brake_decel=1.0)
    assert braking.sweep_time((0.4, 0.0)) == pytest.approx(0.4)
    reason = braking.check(view(grid), (0.4, 0.0))
    assert reason is not None and "lethal" in reason
    # 0.2 m/s: 0.04 m in the period, 0.02 m braking, front at 2.26: through.
    assert braking.check(view(grid), (0.2, 0.0)) is None
    assert braking.check(view(grid), (0.0, 0.9)) is None
    layer = SafetyLayer(SafetyConfig(timeouts={}, stop_zone_decel=1.0))
    (v, w), reasons = layer.filter((0.4, 0.0), 0.0, {}, view(grid))
    assert (v, w) == ZERO_TWIST and layer.stopped_by_stop_zone, reasons
    with pytest.raises(SafetyError, match="brake_decel"):
        StopZone(0.2, brake_decel=-1.0)


def test_stop_zone_ignores_obstacles_behind_and_beside():
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    behind = grid_with((my, 34) for my in range(45, 56))  # x in [1.70, 1.75)
    assert zone.check(view(behind), (0.6, 0.0)) is None
    # beside: y in [2.75, 2.80), the footprint reaches 2.70
    beside = grid_with((55, mx) for mx in range(30, 60))
    assert zone.check(view(beside), (0.6, 0.0)) is None
    # turning towards it: 0.6 m/s at 0.9 rad/s for 0.2 s drifts left by only 0.011 m
    assert zone.check(view(beside), (0.6, 0.9)) is None
    assert zone.check(view(grid_with()), (0.6, 0.9)) is None


def test_stop_zone_follows_the_robot_heading():
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    # facing +y, the wall at x = 2.30 is on the right: no stop
    assert zone.check(view(wall_ahead(), (2.0, 2.5, math.pi / 2)), (0.6, 0.0)) is None
    # a wall 0.1 m beyond the front when facing +y: y in [2.80, 2.85)
    north = grid_with((56, mx) for mx in range(30, 50))
    assert zone.check(view(north, (2.0, 2.5, math.pi / 2)), (0.6, 0.0)) is not None


def test_stop_zone_rectangular_footprint_turning_into_a_wall():
    rect = [[0.3, 0.1], [0.3, -0.1], [-0.3, -0.1], [-0.3, 0.1]]
    zone = StopZone(footprint=rect, horizon=0.2)
    # wall at y in [2.65, 2.70); the long side is at y = 2.6
    wall = grid_with((53, mx) for mx in range(30, 60))
    assert zone.check(view(wall), (0.0, 0.0)) is None
    assert zone.check(view(wall), (0.6, 0.0)) is None
    # turning 0.9 rad/s for 0.2 s lifts the front-left corner to y = 2.652 -> stop
    assert zone.check(view(wall), (0.0, 0.9)) is not None
    # 0.3 rad/s: corner at 2.618 -> fine
    assert zone.check(view(wall), (0.0, 0.3)) is None


def test_stop_zone_in_contact_lets_the_robot_move_away_only():
    """Finding 6: 2 cm into a table corner, the old zone blocked every command for ever."""
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    grid = grid_with([(50, 43)])  # x in [2.15, 2.20): inside the footprint now
    assert zone.in_contact(view(grid)) and not zone.in_contact(view(grid_with()))
    pressing = zone.check(view(grid), (0.3, 0.0))
    assert pressing is not None and "press further in" in pressing
    assert zone.check(view(grid), (-0.1, 0.0)) is None  # backing away
    # Away from one contact but into another lethal cell: still stopped.
    two = grid_with([(50, 43), (50, 35)])  # the second just behind the footprint
    reason = zone.check(view(two), (-0.3, 0.0))
    assert reason is not None and "another lethal cell" in reason


def test_a_round_robot_grazing_an_obstacle_may_turn_in_place():
    """Found by the 2,000-goal soak: the robot stood for 8 goals in a row with "rotation
    blocked by the stop zone both ways" and "not in contact: no back-off". The footprint is
    sampled at points; turned, its edge points fell in a lethal cell the unturned ones
    missed. A disc turning about its centre covers no new cell, so a pure rotation passes."""
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    pose = (2.469412977289079, 2.5026022248617874, 0.1472447348455197)

    def costmap(cell):  # the local costmap's 0.1 m cells
        grid = np.zeros((60, 60), dtype=np.int8)
        grid[cell] = 100
        return CostmapView(grid=grid, resolution=0.1, origin_xy=(0.0, 0.0), robot_pose=pose)

    grazed = costmap((23, 22))  # the cell x in [2.2, 2.3), y in [2.3, 2.4), at the edge
    assert not zone.in_contact(grazed)
    assert zone.check(grazed, (0.0, 0.9)) is None
    assert zone.check(grazed, (0.0, -0.9)) is None
    # Any motion of the centre is still checked along its arc.
    assert zone.check(grazed, (-0.6, 0.0)) is not None  # backing towards the cell
    # In contact, turning in place is let through too (it presses no further in).
    touching = costmap((25, 26))
    assert zone.in_contact(touching)
    assert zone.check(touching, (0.0, 0.9)) is None


def test_stop_zone_arc_matches_the_unicycle():
    zone = StopZone(footprint_radius=0.2, horizon=0.2)
    poses = zone.arc_poses((1.0, 2.0, 0.5), (0.6, 0.9), 0.025)
    th = 0.5 + 0.9 * 0.2
    r = 0.6 / 0.9
    assert poses[0] == pytest.approx([1.0, 2.0, 0.5])
    assert poses[-1] == pytest.approx(
        [1.0 + r * (math.sin(th) - math.sin(0.5)), 2.0 - r * (math.cos(th) - math.cos(0.5)), th]
    )
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert steps.max() <= 0.025 + 1e-9


def test_stop_zone_bad_inputs_stop():
    zone = StopZone()
    assert zone.check(view(grid_with(), (float("nan"), 2.5, 0.0)), (0.1, 0.0)) is not None
    bad = CostmapView(grid=grid_with(), resolution=0.0, origin_xy=(0.0, 0.0), robot_pose=POSE)
    assert zone.check(bad, (0.1, 0.0)) is not None
    # outside the grid nothing is lethal
    assert zone.check(view(grid_with(), (-5.0, -5.0, 0.0)), (0.6, 0.0)) is None


# --------------------------------------------------------------------------- composed


def fresh(now=10.0):
    return {"costmap": now - 0.1, "odom": now - 0.05, "plan": now - 1.0}


def test_safety_layer_passes_a_good_command():
    layer = SafetyLayer()
    cmd, reasons = layer.filter((0.4, 0.3), 10.0, fresh(), view(grid_with()))
    assert cmd == pytest.approx((0.4, 0.3)) and reasons == []


def test_safety_layer_stops_on_each_fault():
    layer = SafetyLayer()
    free = view(grid_with())
    cmd, reasons = layer.filter((0.6, 0.0), 10.0, {**fresh(), "odom": 9.0}, free)
    assert cmd == ZERO_TWIST and reasons == ["odom is 1.000 s old (timeout 0.500 s)"]
    cmd, reasons = layer.filter((0.6, 0.0), 10.0, fresh(), free, {"Q values": [0.0, np.nan]})
    assert cmd == ZERO_TWIST and reasons == ["Q values holds 1 non-finite value(s)"]
    cmd, reasons = layer.filter((np.inf, 0.0), 10.0, fresh(), free)
    assert cmd == ZERO_TWIST and "command holds" in reasons[0]
    cmd, reasons = layer.filter((0.6, 0.0), 10.0, fresh(), view(wall_ahead()))
    assert cmd == ZERO_TWIST and "stop zone" in reasons[0]
    cmd, reasons = layer.filter((0.6, 0.0), 10.0, fresh(), None)
    assert cmd == ZERO_TWIST and reasons == ["stop zone: no costmap"]
    cmd, reasons = layer.filter((0.6, 0.0, 1.0), 10.0, fresh(), free)
    assert cmd == ZERO_TWIST and "(v, w)" in reasons[0]
    cmd, reasons = layer.filter("go", 10.0, fresh(), free)
    assert cmd == ZERO_TWIST and reasons


def test_safety_layer_stop_is_immediate_then_ramps_up():
    cfg = SafetyConfig(max_acc_v=1.0, max_acc_w=2.0)  # 0.2 m/s and 0.4 rad/s per period
    layer = SafetyLayer(cfg)
    free = view(grid_with())
    speeds = [
        layer.filter((0.6, 0.0), 10.0 + 0.2 * k, fresh(10.0 + 0.2 * k), free)[0][0]
        for k in range(4)
    ]
    assert speeds == pytest.approx([0.2, 0.4, 0.6, 0.6])
    # an obstacle appears: zero at once, not 0.4
    cmd, _ = layer.filter((0.6, 0.0), 11.0, fresh(11.0), view(wall_ahead()))
    assert cmd == ZERO_TWIST
    cmd, _ = layer.filter((0.6, 0.0), 11.2, fresh(11.2), free)
    assert cmd == pytest.approx((0.2, 0.0))


def test_safety_layer_allows_rotation_in_front_of_a_wall():
    layer = SafetyLayer()
    cmd, reasons = layer.filter((0.0, 0.9), 10.0, fresh(), view(wall_ahead()))
    assert cmd == pytest.approx((0.0, 0.9)) and reasons == []


def test_safety_config_unknown_key():
    with pytest.raises(SafetyError, match=r"unknown safety config key.*max_speed"):
        SafetyConfig.from_dict({"max_speed": 1.0})
    assert SafetyConfig.from_dict({"max_v": 0.4}).max_v == 0.4


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None)
@given(
    commands=st.lists(st.tuples(any_float, any_float), min_size=1, max_size=8),
    ages=st.lists(st.floats(-1.0, 2.0), min_size=8, max_size=8),
)
def test_safety_layer_output_is_always_finite_and_limited(commands, ages):
    cfg = SafetyConfig(max_acc_v=1.0, max_acc_w=2.0)
    layer = SafetyLayer(cfg)
    free = view(grid_with())
    prev = ZERO_TWIST
    for k, command in enumerate(commands):
        now = 10.0 + 0.2 * k
        stamps = {"costmap": now - ages[k], "odom": now - 0.01, "plan": now}
        (v, w), reasons = layer.filter(command, now, stamps, free)
        assert math.isfinite(v) and math.isfinite(w)
        assert cfg.min_v <= v <= cfg.max_v and abs(w) <= cfg.max_w
        if (v, w) != ZERO_TWIST:
            assert not reasons
            assert abs(v - prev[0]) <= 0.2 + 1e-9 and abs(w - prev[1]) <= 0.4 + 1e-9
        prev = (v, w)


def test_clock_watchdog_stall_and_jump():
    from drl_local_planner.safety import ClockWatchdog

    dog = ClockWatchdog(timeout=0.5)
    assert dog.stalled(100.0) is None  # nothing heard yet: nothing to judge
    assert dog.observe(10.0, 100.0) is None
    assert dog.observe(10.2, 100.2) is None
    assert dog.stalled(100.6) is None  # 0.4 s of wall time since the last advance
    assert dog.observe(10.2, 100.75) is None  # the same reading is no advance
    reason = dog.stalled(100.75)
    assert reason is not None and "clock stopped" in reason and "0.55 s" in reason
    assert dog.stalled_for(100.75) == pytest.approx(0.55)
    assert dog.observe(10.4, 100.8) is None and dog.stalled(100.8) is None  # runs again
    assert dog.observe(3.0, 100.9) == pytest.approx(-7.4)  # a restart: the jump, once
    assert dog.jumps == 1 and dog.observe(3.2, 101.0) is None
    with pytest.raises(SafetyError, match="clock timeout"):
        ClockWatchdog(timeout=0.0)


def test_fallback_sends_the_first_alternative_the_stop_zone_allows():
    layer = SafetyLayer()
    blocked = view(wall_ahead())
    # Full ahead and 0.6 m/s with a little turn both reach the wall; an in-place turn does not.
    alternatives = [(0.6, 0.3), (0.0, 0.9), (0.2, 0.0)]
    cmd, reasons, index = layer.filter_with_fallback(
        (0.6, 0.0), alternatives, 10.0, fresh(), blocked
    )
    assert (cmd, reasons, index) == (pytest.approx((0.0, 0.9)), [], 1)
    assert layer.previous == pytest.approx((0.0, 0.9))  # the limiter's reference is what went out
    # With the way free the planner's own command goes out and no alternative is looked at.
    free = view(grid_with())
    cmd, reasons, index = layer.filter_with_fallback((0.6, 0.0), alternatives, 10.0, fresh(), free)
    assert (cmd, reasons, index) == (pytest.approx((0.6, 0.0)), [], None)


def test_fallback_never_overrides_a_stop_for_bad_or_stale_input():
    layer = SafetyLayer()
    turn = [(0.0, 0.9)]
    stale = {**fresh(), "odom": 9.0}
    for args in (
        ((0.6, 0.0), turn, 10.0, stale, view(wall_ahead())),  # stale odometry
        ((0.6, 0.0), turn, 10.0, fresh(), None),  # no costmap
        ((np.nan, 0.0), turn, 10.0, fresh(), view(wall_ahead())),  # a non-finite command
    ):
        cmd, reasons, index = layer.filter_with_fallback(*args)
        assert cmd == ZERO_TWIST and reasons and index is None
    cmd, reasons, index = layer.filter_with_fallback(
        (0.6, 0.0), turn, 10.0, fresh(), view(wall_ahead()), {"Q values": [np.inf]}
    )
    assert cmd == ZERO_TWIST and "Q values" in reasons[0] and index is None
    # Alternatives that all hit the wall (or are not finite) leave the stop standing.
    cmd, reasons, index = layer.filter_with_fallback(
        (0.6, 0.0), [(0.6, 0.3), (np.nan, 0.0)], 10.0, fresh(), view(wall_ahead())
    )
    assert cmd == ZERO_TWIST and "stop zone" in reasons[0] and index is None
    assert layer.previous == ZERO_TWIST


def test_fallback_alternatives_are_acceleration_limited_from_the_last_command():
    layer = SafetyLayer(SafetyConfig(max_acc_w=2.0))  # 0.4 rad/s per period
    layer.filter((0.0, -0.4), 10.0, fresh(), view(grid_with()))
    cmd, reasons, index = layer.filter_with_fallback(
        (0.6, 0.0), [(0.0, 0.9)], 10.2, fresh(10.2), view(wall_ahead())
    )
    assert index == 0 and reasons == [] and cmd == pytest.approx((0.0, 0.0))  # -0.4 + 0.4
