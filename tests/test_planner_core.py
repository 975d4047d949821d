"""LocalPlannerCore and GoalMonitor: the decision of one control cycle, without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drl_local_planner.actions import ActionTable
from drl_local_planner.observation import ObservationConfig
from drl_local_planner.planner import (
    GoalMonitor,
    GoalStatus,
    LocalPlannerCore,
    compose,
    invert,
    straight_path,
    transform_path,
)
from drl_local_planner.qnetwork import ArchitectureConfig, NumpyQNetwork, QPolicy
from drl_local_planner.safety import SafetyConfig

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


def core_with(policy) -> LocalPlannerCore:
    return LocalPlannerCore.from_parts(policy, ObservationConfig(), ACTIONS, SafetyConfig())


def empty_grid():
    return np.zeros((60, 60), dtype=np.int8), 0.1, (-3.0, -3.0)


FRESH = {"costmap": 10.0, "odom": 10.0, "plan": 10.0}


def test_greedy_action_becomes_the_command():
    full_ahead = ACTIONS.index_of(0.6, 0.0)
    core = core_with(FixedQ(one_hot(full_ahead)))
    grid, res, origin = empty_grid()
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    decision = core.decide(grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.action == full_ahead
    assert decision.command == pytest.approx((0.6, 0.0))
    assert decision.reasons == []
    assert decision.local_goal == pytest.approx((2.0, 0.0), abs=1e-6)
    assert decision.observation.maps.shape == (3, 60, 60)


def test_obstacle_in_the_stop_zone_zeroes_full_speed():
    core = core_with(FixedQ(one_hot(ACTIONS.index_of(0.6, 0.0))))
    grid, res, origin = empty_grid()
    grid[28:33, 33] = 100  # 0.3-0.4 m ahead of the centre: 0.12 m swept would touch it
    path = straight_path((0.0, 0.0), (2.5, 0.0))
    decision = core.decide(grid, res, origin, (0.0, 0.0, 0.0), path, (0.0, 0.0), 10.0, FRESH)
    assert decision.policy_command == pytest.approx((0.6, 0.0))
    assert decision.command == (0.0, 0.0)
    assert decision.stopped_by_safety


def test_nan_q_values_stop_the_robot():
    q = one_hot(5)
    q[2] = np.nan
    core = core_with(FixedQ(q))
    grid, res, origin = empty_grid()
    decision = core.decide(
        grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, FRESH
    )
    assert decision.command == (0.0, 0.0)
    assert "non-finite Q values" in decision.reasons[0]


def test_stale_costmap_stops_the_robot():
    core = core_with(FixedQ(one_hot(ACTIONS.index_of(0.4, 0.0))))
    grid, res, origin = empty_grid()
    stale = {"costmap": 9.0, "odom": 10.0, "plan": 10.0}  # costmap 1 s old (timeout 0.5 s)
    decision = core.decide(
        grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, stale
    )
    assert decision.command == (0.0, 0.0)
    assert any("costmap" in r for r in decision.reasons)


def test_nan_pose_is_an_observation_error_and_a_stop():
    core = core_with(FixedQ(one_hot(20)))
    grid, res, origin = empty_grid()
    decision = core.decide(
        grid, res, origin, (math.nan, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, FRESH
    )
    assert decision.command == (0.0, 0.0)
    assert decision.reasons[0].startswith("observation:")


def test_history_resets_per_goal():
    policy = FixedQ(one_hot(3))
    core = core_with(policy)
    grid, res, origin = empty_grid()
    path = straight_path((0, 0), (2, 0))
    core.decide(grid, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    grid2 = grid.copy()
    grid2[10, 10] = 100
    second = core.decide(grid2, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    assert not np.array_equal(second.observation.maps[0], second.observation.maps[2])
    core.reset()
    third = core.decide(grid2, res, origin, (0, 0, 0), path, (0, 0), 10.0, FRESH)
    assert np.array_equal(third.observation.maps[0], third.observation.maps[2])


def test_with_the_real_network_the_command_is_an_action_of_the_table():
    import torch

    from drl_local_planner.qnetwork import DuelingQNetwork

    torch.manual_seed(0)
    model = DuelingQNetwork(ArchitectureConfig())
    numpy_model = NumpyQNetwork.from_state_dict(model.state_dict())
    core = core_with(QPolicy(numpy_model, backend="numpy"))
    grid, res, origin = empty_grid()
    decision = core.decide(
        grid, res, origin, (0, 0, 0), straight_path((0, 0), (2, 0)), (0, 0), 10.0, FRESH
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
            core.decide(grid, 0.1, (-3.0, -3.0), pose, path, (0.3, 0.1), 10.05 + 0.2 * k, stamps)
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
