"""The LocalPlanner interface (D3QN, DWA, VFH, PPO behind one safety layer), GoalMonitor and
ReplanSchedule: the decision of one control cycle, without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drl_local_planner.actions import ActionTable
from drl_local_planner.d3qn_planner import D3QNPlanner
from drl_local_planner.local_planner import (
    Decision,
    LocalPlanner,
    PlannerInputs,
    SafeLocalPlanner,
    ScanView,
    make_local_planner,
)
from drl_local_planner.observation import ObservationConfig
from drl_local_planner.planner import (
    GoalMonitor,
    GoalStatus,
    ReplanSchedule,
    compose,
    invert,
    straight_path,
    transform_path,
)
from drl_local_planner.qnetwork import ArchitectureConfig, NumpyQNetwork, QPolicy
from drl_local_planner.safety import SafetyConfig, SafetyLayer

ACTIONS = ActionTable()


class FixedQ:
    """A policy double whose Q values are set by the test (the network is tested elsewhere)."""

    def __init__(self, q):
        self.q = np.asarray(q, dtype=np.float32)
        self.seen = []

    def q_values(self, observation):
        self.seen.append(observation)
        return self.q


def one_hot(index: int) -> np.ndarray:
    q = np.zeros(ACTIONS.n_actions)
    q[index] = 1.0
    return q


def core_with(policy) -> SafeLocalPlanner:
    planner = D3QNPlanner(policy, ACTIONS, ObservationConfig())
    return SafeLocalPlanner(planner, SafetyLayer(SafetyConfig()))


def cycle(core, grid, res, origin, pose, path, velocity, now, stamps, scan=None) -> Decision:
    return core.decide(PlannerInputs(grid, res, origin, pose, velocity, path, now, stamps, scan))


def empty_grid():
    return np.zeros((60, 60), dtype=np.int8), 0.1, (-3.0, -3.0)


FRESH = {"costmap": 10.0, "odom": 10.0, "plan": 10.0}


def test_greedy_action_becomes_the_command():
    full_ahead = ACTIONS.index_of(0.6, 0.0)
    core = core_with(FixedQ(one_hot(full_ahead)))
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    decision = cycle(core, grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.action == full_ahead
    assert decision.command == pytest.approx((0.6, 0.0))
    assert decision.reasons == []
    assert decision.local_goal == pytest.approx((2.0, 0.0), abs=1e-6)
    assert decision.observation.maps.shape == (3, 60, 60)


def test_turn_hysteresis_keeps_the_last_turn_among_near_best_actions():
    left, right = ACTIONS.index_of(0.0, 0.9), ACTIONS.index_of(0.0, -0.9)
    ahead_left = ACTIONS.index_of(0.4, 0.6)
    policy = FixedQ(np.full(ACTIONS.n_actions, -50.0))
    q = policy.q  # the values both planners read, set below
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    plain = D3QNPlanner(policy, ACTIONS, ObservationConfig())
    sticky = D3QNPlanner(policy, ACTIONS, ObservationConfig(), turn_hysteresis=3.0)
    inputs = PlannerInputs(grid, res, origin, (0.0, 0.0, 0.0), (0.0, 0.0), path, 10.0, FRESH)
    chosen = {"plain": [], "sticky": []}
    # Q values that flip between turning left and right by 1 (the stall's 2-cycle), with a
    # moving action 2 below: argmax alternates; with a margin of 3 the first turn is kept.
    for i in range(6):
        q[:] = -50.0
        q[left], q[right] = (-40.0, -41.0) if i % 2 == 0 else (-41.0, -40.0)
        q[ahead_left] = -42.0
        chosen["plain"].append(plain.decide(inputs).action)
        chosen["sticky"].append(sticky.decide(inputs).action)
    assert chosen["plain"] == [left, right] * 3
    assert chosen["sticky"] == [left] * 6
    # Outside the margin the best action wins whatever was turned before.
    q[:] = -50.0
    q[right] = -30.0
    assert sticky.decide(inputs).action == right
    # A new goal forgets the last turn.
    sticky.reset((2.5, 0.0), path)
    q[left], q[right] = -31.0, -30.0
    assert sticky.decide(inputs).action == right
    with pytest.raises(ValueError, match="turn_hysteresis"):
        D3QNPlanner(policy, ACTIONS, ObservationConfig(), turn_hysteresis=-1.0)


def test_obstacle_in_the_stop_zone_zeroes_full_speed():
    core = core_with(FixedQ(one_hot(ACTIONS.index_of(0.6, 0.0))))
    grid, res, origin = empty_grid()
    grid[28:33, 33] = 100  # 0.3-0.4 m ahead of the centre: 0.12 m swept would touch it
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    decision = cycle(core, grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.policy_command == pytest.approx((0.6, 0.0))
    assert decision.command == (0.0, 0.0)
    assert decision.stopped_by_safety


def test_nan_q_values_stop_the_robot():
    q = one_hot(5)
    q[2] = np.nan
    core = core_with(FixedQ(q))
    grid, res, origin = empty_grid()
    decision = cycle(
        core, grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, FRESH
    )
    assert decision.command == (0.0, 0.0)
    assert "non-finite Q values" in decision.reasons[0]


def test_stale_costmap_stops_the_robot():
    core = core_with(FixedQ(one_hot(ACTIONS.index_of(0.4, 0.0))))
    grid, res, origin = empty_grid()
    stale = {"costmap": 9.0, "odom": 10.0, "plan": 10.0}  # costmap 1 s old (timeout 0.5 s)
    decision = cycle(
        core, grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, stale
    )
    assert decision.command == (0.0, 0.0)
    assert any("costmap" in r for r in decision.reasons)


def test_nan_pose_is_an_observation_error_and_a_stop():
    core = core_with(FixedQ(one_hot(20)))
    grid, res, origin = empty_grid()
    decision = cycle(
        core,
        grid,
        res,
        origin,
        (math.nan, 0, 0),
        straight_path((0, 0), (2, 0)),
        (0, 0),
        10.0,
        FRESH,
    )
    assert decision.command == (0.0, 0.0)
    assert decision.reasons[0].startswith("observation:")


def test_history_resets_per_goal():
    policy = FixedQ(one_hot(3))
    core = core_with(policy)
    grid, res, origin = empty_grid()
    path = straight_path((0, 0), (2, 0))
    cycle(core, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    grid2 = grid.copy()
    grid2[10, 10] = 100
    second = cycle(core, grid2, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    assert not np.array_equal(second.observation.maps[0], second.observation.maps[2])
    core.reset((2.0, 0.0), path)
    third = cycle(core, grid2, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    assert np.array_equal(third.observation.maps[0], third.observation.maps[2])


def test_with_the_real_network_the_command_is_an_action_of_the_table():
    import torch

    from drl_local_planner.qnetwork import DuelingQNetwork

    torch.manual_seed(0)
    model = DuelingQNetwork(ArchitectureConfig())
    numpy_model = NumpyQNetwork.from_state_dict(model.state_dict())
    core = core_with(QPolicy(numpy_model, backend="numpy"))
    grid, res, origin = empty_grid()
    decision = cycle(
        core, grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, FRESH
    )
    assert tuple(decision.policy_command) in {tuple(a) for a in ACTIONS.as_array().tolist()}


def test_the_optimised_torch_policy_gives_the_same_decisions_as_the_module():
    """The node's policy (frozen trace, from a checkpoint) against the plain module, over a
    drive through random costmaps: the same actions, commands and safety stops."""
    import torch

    from drl_local_planner.qnetwork import DuelingQNetwork

    torch.manual_seed(1)
    model = DuelingQNetwork(ArchitectureConfig()).eval()
    optimised = QPolicy(model, backend="torch", optimize=True)
    assert optimised.optimized
    cores = [core_with(optimised), core_with(QPolicy(model, backend="torch"))]
    rng = np.random.default_rng(3)
    path = straight_path((0.0, 0.0), (4.0, 1.0))
    for k in range(15):
        grid = np.where(rng.random((60, 60)) < 0.05, 100, 0).astype(np.int8)
        pose = (0.1 * k, 0.02 * k, 0.1 * math.sin(k))
        stamps = {"costmap": 10.0 + 0.2 * k, "odom": 10.0 + 0.2 * k, "plan": 10.0}
        a, b = (
            cycle(core, grid, 0.1, (-3.0, -3.0), pose, path, (0.3, 0.1), 10.05 + 0.2 * k, stamps)
            for core in cores
        )
        assert np.abs(a.q_values - b.q_values).max() < 1e-5
        assert (a.action, a.command, a.reasons) == (b.action, b.command, b.reasons)


def test_goal_monitor_success_patience_and_time_limit():
    monitor = GoalMonitor((5.0, 0.0), 0.0, xy_tolerance=0.2, patience=3.0, time_limit=100.0)
    assert monitor.update(0.0, (0.0, 0.0)) == GoalStatus.ACTIVE
    assert monitor.update(1.0, (1.0, 0.0)) == GoalStatus.ACTIVE
    # Standing still for more than the patience aborts, with the reason.
    assert monitor.update(3.9, (1.0, 0.0)) == GoalStatus.ACTIVE
    assert monitor.update(4.1, (1.05, 0.0)) == GoalStatus.ABORTED
    assert "no progress for 3.1 s" in monitor.reason

    monitor = GoalMonitor((5.0, 0.0), 0.0, xy_tolerance=0.2, patience=3.0, time_limit=2.0)
    assert monitor.update(1.0, (1.0, 0.0)) == GoalStatus.ACTIVE
    assert monitor.update(2.5, (2.0, 0.0)) == GoalStatus.ABORTED
    assert "within 2 s" in monitor.reason

    monitor = GoalMonitor((5.0, 0.0), 0.0, xy_tolerance=0.2, patience=3.0, time_limit=100.0)
    assert monitor.update(1.0, (4.85, 0.05)) == GoalStatus.SUCCEEDED
    assert monitor.reason.startswith("goal reached")


def test_straight_path_and_transform():
    path = straight_path((0.0, 0.0), (1.0, 0.0), spacing=0.25)
    assert path.shape == (5, 2)
    np.testing.assert_allclose(path[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    moved = transform_path(path, (1.0, 2.0, math.pi / 2))
    np.testing.assert_allclose(moved[-1], [1.0, 3.0], atol=1e-12)


def test_compose_and_invert_2d_poses():
    a, b = (1.0, 2.0, 0.7), (0.3, -0.4, 0.2)
    np.testing.assert_allclose(compose(invert(a), compose(a, b)), b, atol=1e-12)
    # Robot 1 m ahead of a frame that sits at (2, 0) turned by 90 degrees: at (2, 1).
    np.testing.assert_allclose(
        compose((2.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0)), (2.0, 1.0, math.pi / 2), atol=1e-12
    )


# --- one interface, many planners -------------------------------------------------------------


def free_scan(beams: int = 360) -> ScanView:
    increment = math.pi / (beams - 1)
    ranges = np.full(beams, np.inf, dtype=np.float32)
    return ScanView(-math.pi / 2, increment, 0.05, 10.0, ranges, (0.0, 0.0, 0.0), 10.0)


@pytest.mark.parametrize("kind", ["d3qn", "dwa", "vfh", "ppo"])
def test_every_planner_drives_towards_a_free_goal_through_the_same_interface(kind):
    planner = make_local_planner(kind)
    assert isinstance(planner, SafeLocalPlanner) and isinstance(planner.planner, LocalPlanner)
    assert planner.name == kind
    assert planner.needs_scan == (kind in ("vfh", "ppo"))
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (3.0, 0.0))
    planner.reset((3.0, 0.0), path)
    stamps = {"costmap": 10.0, "odom": 10.0, "scan": 10.0, "plan": 10.0}
    decision = cycle(planner, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, stamps, free_scan())
    assert decision.reasons == []
    v, w = decision.command
    assert 0.0 < v <= 0.6 and abs(w) <= 0.9


@pytest.mark.parametrize("kind", ["dwa", "vfh", "ppo"])
def test_the_safety_layer_wraps_every_planner_the_same_way(kind):
    planner = make_local_planner(kind)
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (3.0, 0.0))
    planner.reset((3.0, 0.0), path)
    stale = {"costmap": 9.0, "odom": 10.0, "scan": 10.0, "plan": 10.0}
    decision = cycle(planner, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, stale, free_scan())
    assert decision.command == (0.0, 0.0)
    assert any("costmap is 1.000 s old" in r for r in decision.reasons)
    # A wall right ahead: whatever the planner asks, the stop zone zeroes forward motion.
    grid[:, 32:34] = 100
    fresh = {"costmap": 10.0, "odom": 10.0, "scan": 10.0, "plan": 10.0}
    decision = cycle(planner, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, fresh, free_scan())
    if decision.policy_command is not None and decision.policy_command[0] > 0:
        assert decision.command == (0.0, 0.0) and decision.stopped_by_safety


def test_scan_planners_stop_without_a_scan():
    for kind in ("vfh", "ppo"):
        planner = make_local_planner(kind)
        grid, res, origin = empty_grid()
        path = straight_path((0.0, 0.0), (3.0, 0.0))
        decision = cycle(planner, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
        assert decision.command == (0.0, 0.0)
        assert decision.reasons == [f"{kind}: no laser scan"]


def test_a_planner_that_raises_stops_the_robot_and_the_limiter_ramps_from_zero():
    class Broken(LocalPlanner):
        name = "broken"

        def decide(self, inputs):
            raise RuntimeError("boom")

    planner = SafeLocalPlanner(Broken())
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (3.0, 0.0))
    planner.safety.previous = (0.6, 0.0)
    decision = cycle(planner, grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    assert decision.command == (0.0, 0.0)
    assert decision.reasons == ["broken planner error: RuntimeError: boom"]
    assert planner.safety.previous == (0.0, 0.0)


def test_make_local_planner_names_what_is_wrong():
    with pytest.raises(ValueError, match="unknown planner 'teb'; known: d3qn, dwa, vfh, ppo"):
        make_local_planner("teb")
    with pytest.raises(ValueError, match="planner 'dwa' takes no model"):
        make_local_planner("dwa", model="x.pt")
    with pytest.raises(ValueError, match=r"dwa\.sim_tim"):
        make_local_planner("dwa", sim_tim=2.0)


def test_replan_schedule_is_the_nodes_planner_frequency():
    schedule = ReplanSchedule(0.5, start_time=10.0)
    due = [t for t in np.arange(10.2, 20.01, 0.2) if schedule.due(round(float(t), 6))]
    assert due == pytest.approx([12.0, 14.0, 16.0, 18.0, 20.0])
    never = ReplanSchedule(0.0, start_time=0.0)
    assert not any(never.due(t) for t in range(1000))
    with pytest.raises(ValueError, match="planner frequency"):
        ReplanSchedule(-1.0, 0.0)


def test_goal_monitor_limits_without_a_pose_and_after_a_clock_jump():
    monitor = GoalMonitor((5.0, 0.0), 100.0, 0.2, patience=3.0, time_limit=10.0)
    assert monitor.check_time(102.9) == GoalStatus.ACTIVE
    assert monitor.check_time(103.1) == GoalStatus.ABORTED
    assert "no progress for 3.1 s" in monitor.reason and "inputs were missing" in monitor.reason
    monitor = GoalMonitor((5.0, 0.0), 100.0, 0.2, patience=30.0, time_limit=10.0)
    assert monitor.check_time(110.1) == GoalStatus.ABORTED
    assert "not reached within 10 s" in monitor.reason
    # The clock jumps back 100 s at t = 104: the 4 s already spent stay counted.
    monitor = GoalMonitor((5.0, 0.0), 100.0, 0.2, patience=30.0, time_limit=10.0)
    monitor.shift_time(-100.0)
    assert monitor.check_time(9.9) == GoalStatus.ACTIVE
    assert monitor.check_time(10.1) == GoalStatus.ABORTED
    replan = ReplanSchedule(0.5, 100.0)
    replan.shift_time(-100.0)
    assert not replan.due(1.9) and replan.due(2.0)


def test_disc_blocked_reads_cells_within_the_radius():
    from drl_local_planner.planner import disc_blocked

    grid = np.zeros((20, 20), dtype=np.int8)
    grid[10, 10] = 100  # cell centre (1.05, 1.05) at 0.1 m from origin (0, 0)
    assert disc_blocked(grid, 0.1, (0.0, 0.0), (1.05, 1.05), 0.0, 99)
    assert disc_blocked(grid, 0.1, (0.0, 0.0), (1.3, 1.05), 0.3, 99)
    assert not disc_blocked(grid, 0.1, (0.0, 0.0), (1.4, 1.05), 0.3, 99)
    assert not disc_blocked(grid, 0.1, (0.0, 0.0), (1.05, 1.05), 0.0, 101)
    assert not disc_blocked(grid, 0.1, (0.0, 0.0), (-5.0, 1.0), 0.3, 99)  # off the grid


def test_goal_monitor_yaw_tolerance_latches_the_position_then_waits_for_the_heading():
    monitor = GoalMonitor(
        (1.0, 0.0), 0.0, 0.2, 15.0, 100.0, goal_yaw=math.pi / 2, yaw_tolerance=0.1
    )
    assert monitor.update(1.0, (0.5, 0.0), 0.0) == GoalStatus.ACTIVE and not monitor.xy_reached
    assert monitor.update(2.0, (0.9, 0.0), 0.0) == GoalStatus.ACTIVE and monitor.xy_reached
    assert monitor.yaw_error == pytest.approx(math.pi / 2)
    # Latched: a drift out of the xy tolerance while turning does not undo it.
    assert monitor.update(3.0, (0.75, 0.0), 1.0) == GoalStatus.ACTIVE
    assert monitor.update(4.0, (0.75, 0.0), math.pi / 2 - 0.05) == GoalStatus.SUCCEEDED
    assert "heading 0.050 rad off" in monitor.reason
    # The default (pi) ignores the heading, as before.
    plain = GoalMonitor((1.0, 0.0), 0.0, 0.2, 15.0, 100.0, goal_yaw=math.pi / 2)
    assert plain.update(1.0, (0.9, 0.0), 0.0) == GoalStatus.SUCCEEDED


def test_turn_to_yaw_is_proportional_bounded_and_never_stalls():
    from drl_local_planner.planner import turn_to_yaw

    assert turn_to_yaw(0.2, 0.9) == pytest.approx(0.4)
    assert turn_to_yaw(-2.0, 0.9) == pytest.approx(-0.9)
    assert turn_to_yaw(0.01, 0.9) == pytest.approx(0.2)
    assert turn_to_yaw(0.0, 0.9) == 0.0


def test_the_node_runs_the_d3qn_with_its_turn_hysteresis():
    from drl_local_planner.planner_config import ConfigError, PlannerNodeConfig, build_planner

    assert build_planner(PlannerNodeConfig()).planner.turn_hysteresis == 3.0
    assert build_planner(PlannerNodeConfig(turn_hysteresis=0.0)).planner.turn_hysteresis == 0.0
    with pytest.raises(ConfigError, match="turn_hysteresis"):
        PlannerNodeConfig(turn_hysteresis=-1.0)


def test_safe_action_fallback_sends_the_best_action_the_stop_zone_allows():
    full_ahead, left = ACTIONS.index_of(0.6, 0.0), ACTIONS.index_of(0.0, 0.9)
    q = np.linspace(-60.0, -40.0, ACTIONS.n_actions)  # higher index, higher Q
    q[full_ahead], q[left] = 0.0, -1.0  # best: drive ahead; second: turn left in place
    grid, res, origin = empty_grid()
    grid[25:36, 33] = 100  # a wall 0.3-0.4 m ahead: every forward arc touches it
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    planner = D3QNPlanner(FixedQ(q), ACTIONS, ObservationConfig(), turn_hysteresis=3.0)
    off = SafeLocalPlanner(planner, SafetyLayer(SafetyConfig()))
    decision = cycle(off, grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.command == (0.0, 0.0) and decision.stopped_by_safety
    assert decision.fallback_from is None
    # The alternatives are the rest of the table, best Q first.
    ranked = [a for a, _ in decision.alternatives]
    assert sorted(ranked) == sorted(set(range(ACTIONS.n_actions)) - {full_ahead})
    assert ranked[0] == left and list(q[ranked]) == sorted(q[ranked], reverse=True)

    on = SafeLocalPlanner(planner, SafetyLayer(SafetyConfig()), safe_action_fallback=True)
    decision = cycle(on, grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.fallback_from == full_ahead and decision.action == left
    assert decision.command == pytest.approx((0.0, 0.9)) and decision.reasons == []
    assert decision.policy_command == pytest.approx((0.6, 0.0))
    assert planner._previous_w == pytest.approx(0.9)  # the hysteresis keeps what went out
    # Stale input still stops, fallback or not.
    stale = {**FRESH, "costmap": 9.0}
    decision = cycle(on, grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, stale)
    assert decision.command == (0.0, 0.0) and decision.fallback_from is None
    assert "costmap" in decision.reasons[0]


def test_the_node_passes_safe_action_fallback_to_the_planner():
    from drl_local_planner.planner_config import PlannerNodeConfig, build_planner

    assert build_planner(PlannerNodeConfig()).safe_action_fallback is False
    node = PlannerNodeConfig(safe_action_fallback=True)
    assert build_planner(node).safe_action_fallback is True
