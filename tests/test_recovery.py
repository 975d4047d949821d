"""Recovery behaviours (move_base style) and the oscillation check, without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drl_local_planner.recovery import (
    OscillationDetector,
    RecoveryConfig,
    RecoveryError,
    RecoveryRunner,
    recovery_command,
)
from drl_local_planner.safety import CostmapView, SafetyConfig, SafetyLayer

RES = 0.05


def _view(cells=(), pose=(2.0, 2.5, 0.0)):
    grid = np.zeros((100, 100), dtype=np.int8)
    for my, mx in cells:
        grid[my, mx] = 100
    return CostmapView(grid=grid, resolution=RES, origin_xy=(0.0, 0.0), robot_pose=pose)


def test_config_names_what_is_wrong():
    with pytest.raises(RecoveryError, match="unknown recovery behaviour 'spin'"):
        RecoveryConfig(behaviors=["spin"])
    with pytest.raises(RecoveryError, match="back_off_speed: must be"):
        RecoveryConfig(back_off_speed=0.0)
    with pytest.raises(RecoveryError, match="oscillation_timeout"):
        RecoveryConfig(oscillation_timeout=-1.0)


def test_oscillation_detector_by_hand():
    det = OscillationDetector(timeout=5.0, distance=0.5)
    assert not det.update(0.0, (0.0, 0.0))
    assert not det.update(4.0, (0.3, 0.0))
    assert det.update(5.1, (0.2, 0.1))  # 5.1 s within 0.5 m of (0, 0)
    assert not det.update(6.0, (0.6, 0.0))  # got away: the clock starts again there
    assert not det.update(10.9, (0.6, 0.4)) and det.update(11.1, (0.6, 0.4))
    assert not OscillationDetector(0.0, 0.5).update(100.0, (0.0, 0.0))  # 0 = off


def _run(runner, layer, view, cycles=100):
    steps = []
    for _ in range(cycles):
        step, reasons = recovery_command(runner, layer, view, 10.0, {"costmap": 10.0})
        assert not reasons
        steps.append(step)
        if step.done:
            break
    return steps


def test_behaviours_in_order_then_exhausted():
    runner = RecoveryRunner(RecoveryConfig(), period=0.2)
    layer = SafetyLayer(SafetyConfig(timeouts={"costmap": 0.5}))
    free = _view()
    assert runner.start(last_v=0.3) == "clear_costmap"
    steps = _run(runner, layer, free)
    assert len(steps) == 1 and steps[0].clear_costmap and steps[0].command == (0.0, 0.0)
    assert runner.start() == "rotate"
    steps = _run(runner, layer, free)
    turned = sum(abs(s.command[1]) * 0.2 for s in steps)
    assert turned == pytest.approx(2 * math.pi, abs=0.6 * 0.2 + 1e-9)
    assert steps[-1].done and steps[-1].note == "turned once in place"
    assert runner.start() == "back_off"
    steps = _run(runner, layer, free)  # not in contact: nothing to back off from
    assert len(steps) == 1 and "not in contact" in steps[0].note
    assert runner.exhausted and runner.start() is None
    assert runner.history == ["clear_costmap", "rotate", "back_off"]


def test_back_off_reverses_the_last_motion_until_free():
    """2 cm into a corner ahead: the policy's command is stopped, the back-off is let out."""
    runner = RecoveryRunner(RecoveryConfig(behaviors=["back_off"]), period=0.2)
    layer = SafetyLayer(SafetyConfig(timeouts={"costmap": 0.5}))
    contact = [(50, 43)]  # x in [2.15, 2.20): inside the 0.2 m footprint at x = 2.0
    runner.start(last_v=0.4)
    pose = [2.0, 2.5, 0.0]
    commands = []
    for _ in range(10):
        step, _ = recovery_command(
            runner, layer, _view(contact, tuple(pose)), 10.0, {"costmap": 10.0}
        )
        if step.done:
            break
        commands.append(step.command)
        pose[0] += step.command[0] * 0.2
    assert commands and all(v == pytest.approx(-0.1) and w == 0.0 for v, w in commands)
    assert "free of contact" in step.note
    assert not layer.stop_zone.in_contact(_view(contact, tuple(pose)))


def test_a_back_off_the_base_does_not_follow_says_so():
    """Found in a soak: the sim's robot cannot reverse (min_linear 0), so the back-off's
    -0.1 m/s was clamped to 0, yet it reported "backed off 0.26 m" from the commands alone
    and the robot stood in contact for good. The note now says what the robot did (a base
    that follows is `test_back_off_reverses_the_last_motion_until_free`)."""
    layer = SafetyLayer(SafetyConfig(timeouts={"costmap": 0.5}))
    runner = RecoveryRunner(RecoveryConfig(behaviors=["back_off"]), period=0.2)
    runner.start(last_v=0.4)
    view = _view([(50, 43)], (2.0, 2.5, 0.0))  # in contact, and the robot never moves
    commands = []
    for _ in range(40):
        step, _ = recovery_command(runner, layer, view, 10.0, {"costmap": 10.0})
        if step.done:
            break
        commands.append(step.command)
    assert step.done and step.failed, step
    assert len(commands) == 13 and all(v == pytest.approx(-0.1) for v, _ in commands)
    assert "robot moved 0.00 m" in step.note and "does not drive backwards" in step.note


def test_rotation_blocked_both_ways_is_skipped_and_staleness_stops():
    rect = [[0.3, 0.1], [0.3, -0.1], [-0.3, -0.1], [-0.3, 0.1]]
    layer = SafetyLayer(SafetyConfig(timeouts={"costmap": 0.5}, footprint=rect))
    walls = [(53, mx) for mx in range(30, 60)] + [(46, mx) for mx in range(30, 60)]
    # 0.9 rad/s for 0.2 s lifts a corner to y = 2.652 (wall from 2.65), or down to 2.348.
    runner = RecoveryRunner(RecoveryConfig(behaviors=["rotate"], rotate_speed=0.9), period=0.2)
    runner.start()
    step, _ = recovery_command(runner, layer, _view(walls), 10.0, {"costmap": 10.0})
    assert step.done and "blocked" in step.note and step.command == (0.0, 0.0)
    runner = RecoveryRunner(RecoveryConfig(behaviors=["rotate"]), period=0.2)
    runner.start()
    step, reasons = recovery_command(runner, layer, _view(), 10.0, {"costmap": 9.0})
    assert step.command == (0.0, 0.0) and reasons and "old" in reasons[0]
    assert runner.active  # the behaviour waits for fresh data


def test_goal_recovery_turns_patience_aborts_into_behaviours_then_aborts():
    from drl_local_planner.planner import GoalMonitor, GoalStatus
    from drl_local_planner.recovery import GoalRecovery

    cfg = RecoveryConfig(behaviors=["clear_costmap"], oscillation_timeout=3.0)
    recovery = GoalRecovery(cfg, period=0.2)
    monitor = GoalMonitor((5.0, 0.0), 0.0, 0.2, patience=2.0, time_limit=100.0)
    layer = SafetyLayer(SafetyConfig(timeouts={"costmap": 0.5}))
    assert recovery.gate(monitor.update(0.0, (0.0, 0.0)), monitor, 0.0, (0.0, 0.0)) == "active"
    status = monitor.update(2.5, (0.0, 0.0))
    assert status == GoalStatus.ABORTED and monitor.stalled
    assert recovery.gate(status, monitor, 2.5, (0.0, 0.0)) == GoalStatus.ACTIVE
    assert recovery.started == "clear_costmap" and recovery.active
    step, _ = recovery.cycle(layer, _view(), 2.5, {"costmap": 2.5}, monitor)
    assert step.clear_costmap and step.done and not recovery.active
    # Patience counts afresh from the next pose (3.0 s); past it, all behaviours are used up.
    assert recovery.gate(monitor.update(3.0, (0.0, 0.0)), monitor, 3.0, (0.0, 0.0)) == "active"
    assert recovery.gate(monitor.update(4.9, (0.0, 0.0)), monitor, 4.9, (0.0, 0.0)) == "active"
    status = recovery.gate(monitor.update(5.1, (0.0, 0.0)), monitor, 5.1, (0.0, 0.0))
    assert status == GoalStatus.ABORTED
    assert "recovery behaviours tried: clear_costmap" in monitor.reason
    # Oscillation starts recovery too (here none is left to run): the reason says so.
    recovery = GoalRecovery(RecoveryConfig(behaviors=[], oscillation_timeout=3.0), 0.2)
    monitor = GoalMonitor((5.0, 0.0), 0.0, 0.2, patience=100.0, time_limit=100.0)
    for t in (0.0, 1.0, 2.0, 3.0):
        assert recovery.gate(monitor.update(t, (0.1 * t, 0.0)), monitor, t, (0.1 * t, 0.0)) == (
            GoalStatus.ACTIVE
        )
    status = recovery.gate(monitor.update(3.2, (0.3, 0.0)), monitor, 3.2, (0.3, 0.0))
    assert status == GoalStatus.ABORTED and monitor.reason.startswith("oscillating")
