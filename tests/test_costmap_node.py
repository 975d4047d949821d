"""costmap_node through a real rosmaster, driven by sim_node in lock-step.

The world has a wall whose near face is 0.95 m ahead of the robot (laser 0.1 m ahead of the
base), so with the window centred on the robot at (0, 0) the wall's first cells are column 39
of the 60 x 60 grid (origin (-3, -3), 0.1 m cells).
"""

from __future__ import annotations

import math
import threading
import time
from typing import List, Optional, Tuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from tests.message_strategies import Context, laser_scans
from tests.test_sim_node import SimClient, _wait_for, _write_world

pytestmark = pytest.mark.ros

WALL_AHEAD = """
bounds: [-1.0, -2.0, 3.0, 2.0]
obstacles:
  - {type: wall, name: front_wall, start: [1.0, -1.5], end: [1.0, 1.5], thickness: 0.1}
robots:
  - {name: robot, model: MODEL, pose: [0.0, 0.0, 0.0]}
"""

# Published values in the robot's row from the wall's first cell (column 39) back towards the
# robot, one cell (0.1 m) per entry. costmap_2d: lethal 254 -> 100; d <= inscribed radius 0.2
# -> 253 -> 99; else floor(252 * exp(-10 * (d - 0.2))) = 92, 34, 12 for d = 0.3, 0.4, 0.5,
# published as 1 + 97 * (c - 1) // 251 = 36, 13, 5; beyond inflation_radius 0.55 -> 0.
WALL_ROW = [100, 99, 99, 36, 13, 5, 0]
WALL_COLUMN = 39


class CostmapWatcher:
    """The consumer side: full grids and updates folded into one Grid, as a planner would."""

    def __init__(self, rospy, namespace: str) -> None:
        from map_msgs.msg import OccupancyGridUpdate
        from nav_msgs.msg import OccupancyGrid

        self.grid = None
        self.fulls: List = []
        self.updates: List = []
        self.errors: List[str] = []
        self._lock = threading.Lock()
        prefix = f"{namespace}/move_base/local_costmap"
        self._subs = [
            rospy.Subscriber(f"{prefix}/costmap", OccupancyGrid, self._on_full, queue_size=50),
            rospy.Subscriber(
                f"{prefix}/costmap_updates", OccupancyGridUpdate, self._on_update, queue_size=50
            ),
        ]

    def _on_full(self, msg) -> None:
        from drl_local_planner.ros_grid import grid_from_msg

        with self._lock:
            self.fulls.append(msg)
            self.grid = grid_from_msg(msg, known_frames={"odom"})

    def _on_update(self, msg) -> None:
        from drl_local_planner.ros_grid import GridError, apply_update

        with self._lock:
            self.updates.append(msg)
            if self.grid is not None:
                try:
                    self.grid = apply_update(self.grid, msg)
                except GridError as exc:
                    self.errors.append(str(exc))

    def connected(self) -> bool:
        return all(s.get_num_connections() > 0 for s in self._subs)

    def grid_at(self, stamp) -> Optional[object]:
        with self._lock:
            if self.grid is not None and self.grid.stamp == stamp.to_sec():
                return self.grid
        return None

    def wait_grid_at(self, stamp, process, timeout: float = 5.0):
        _wait_for(lambda: self.grid_at(stamp) is not None, timeout, f"grid at {stamp}", process)
        return self.grid_at(stamp)

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()


def _subscribed(topic: str, node_suffix: str) -> bool:
    import rosgraph

    try:
        _, subscribers, _ = rosgraph.Master("/pytest_probe").getSystemState()
    except Exception:
        return False
    return any(
        t == topic and any(n.endswith(node_suffix) for n in nodes) for t, nodes in subscribers
    )


def rosrun_costmap_node(ros_nodes, *costmap_args: str):
    """costmap_node in the test's namespace, its tf and clock remapped to the sim's there."""
    ns = ros_nodes.namespace
    return ros_nodes.rosrun(
        "drl_local_planner",
        "costmap_node",
        f"/tf:={ns}/tf",
        f"/tf_static:={ns}/tf_static",
        f"/clock:={ns}/clock",
        *costmap_args,
    )


def _start(ros_nodes, rospy_client, tmp_path, *costmap_args: str) -> Tuple[SimClient, object]:
    world = _write_world(tmp_path, WALL_AHEAD)
    sim = ros_nodes.rosrun("box2d_sim", "sim_node", "_mode:=lockstep", f"_world_file:={world}")
    client = SimClient(rospy_client, ros_nodes.namespace, sim)
    ns = ros_nodes.namespace
    costmap = rosrun_costmap_node(ros_nodes, *costmap_args)
    _wait_for(lambda: _subscribed(f"{ns}/scan", "/costmap"), 30.0, "costmap_node", costmap)
    _wait_for(lambda: _subscribed(f"{ns}/tf", "/costmap"), 10.0, "costmap tf", costmap)
    return client, costmap


def _scan_msg(stamp, angles: Tuple[float, float], n: int, ranges: List[float], frame="laser"):
    from sensor_msgs.msg import LaserScan

    msg = LaserScan()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.angle_min, msg.angle_max = angles
    msg.angle_increment = (angles[1] - angles[0]) / (n - 1)
    msg.range_min, msg.range_max = 0.05, 10.0
    msg.ranges = ranges
    return msg


def _publisher(rospy, topic: str, process):
    from sensor_msgs.msg import LaserScan

    pub = rospy.Publisher(topic, LaserScan, queue_size=10)
    _wait_for(lambda: pub.get_num_connections() > 0, 10.0, f"{topic} link", process)
    return pub


def _wall_cells_ok(grid, robot_x: float = 0.0) -> None:
    ox, oy = grid.origin
    wall_col = math.floor((0.95 - ox) / 0.1)
    robot_row = math.floor((0.0 - oy) / 0.1)
    row = grid.data[robot_row, wall_col - 6 : wall_col + 1][::-1].tolist()
    assert row == WALL_ROW, (row, grid.origin, robot_x)
    # The whole visible face of the wall is lethal (ends left out: beams graze them).
    rows = slice(robot_row - 10, robot_row + 11)
    assert (grid.data[rows, wall_col] == 100).all()


def test_wall_grid_then_updates_then_rolling(ros_nodes, rospy_client, tmp_path):
    client, costmap = _start(ros_nodes, rospy_client, tmp_path)
    watcher = CostmapWatcher(rospy_client, ros_nodes.namespace)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        first = client.step(0.0, 0.0)
        grid = watcher.wait_grid_at(first.stamp, costmap)
        assert len(watcher.fulls) == 1 and not watcher.updates
        full = watcher.fulls[0]
        assert full.header.frame_id == "odom" and full.header.stamp == first.stamp
        assert (full.info.width, full.info.height) == (60, 60)
        assert full.info.resolution == pytest.approx(0.1)
        assert grid.origin == pytest.approx((-3.0, -3.0))  # centred on the robot at (0, 0)
        assert math.floor((0.95 + 3.0) / 0.1) == WALL_COLUMN
        _wall_cells_ok(grid)
        assert grid.data[30, 30] == 0

        # Not moving: no new full grid, an update stamped with the step's scan.
        second = client.step(0.0, 0.0)
        grid = watcher.wait_grid_at(second.stamp, costmap)
        assert len(watcher.fulls) == 1 and len(watcher.updates) == 1
        update = watcher.updates[0]
        assert update.header.frame_id == "odom"
        assert update.width * update.height == len(update.data)  # empty: nothing changed
        _wall_cells_ok(grid)

        # Drive forward: full grids whenever the robot crosses a cell, updates otherwise; the
        # consumer's grid (full + updates) keeps the wall where the world has it.
        crossed = False
        for _ in range(4):
            before = len(watcher.fulls)
            answer = client.step(0.5, 0.0)
            grid = watcher.wait_grid_at(answer.stamp, costmap)
            expected_ox = -3.0 + 0.1 * int(answer.pose.x / 0.1 + 1e-9)
            assert grid.origin[0] == pytest.approx(expected_ox, abs=1e-6)
            assert grid.origin[1] == pytest.approx(-3.0)
            if grid.origin[0] > -3.0 + 1e-6 and not crossed:
                crossed = True
                assert len(watcher.fulls) == before + 1
            _wall_cells_ok(grid, answer.pose.x)
        assert crossed, answer.pose
        assert not watcher.errors

        # A late subscriber gets the current full grid at once (costmap_2d's on-connect).
        # rospy shares one connection per topic and process: drop ours first, so that the
        # late subscriber makes a new one.
        watcher.close()
        time.sleep(0.2)
        late = CostmapWatcher(rospy_client, ros_nodes.namespace)
        try:
            late_grid = late.wait_grid_at(answer.stamp, costmap)
            np.testing.assert_array_equal(late_grid.data, grid.data)
            assert late_grid.origin == grid.origin
        finally:
            late.close()
        assert costmap.alive()
    finally:
        watcher.close()
        client.close()


def test_publish_frequency_publishes_on_a_timer(ros_nodes, rospy_client, tmp_path):
    client, costmap = _start(ros_nodes, rospy_client, tmp_path, "_publish_frequency:=10.0")
    watcher = CostmapWatcher(rospy_client, ros_nodes.namespace)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        stamps = []
        for _ in range(4):
            stamps.append(client.step(0.0, 0.0).stamp.to_sec())
            time.sleep(0.1)  # let the timer (ROS time) see the clock advance
        _wait_for(lambda: watcher.grid is not None, 5.0, "a grid on the timer", costmap)
        assert watcher.grid.stamp in stamps
        _wall_cells_ok(watcher.grid)
        assert len(watcher.fulls) + len(watcher.updates) <= len(stamps)
    finally:
        watcher.close()
        client.close()


def test_two_sensors_bad_scans_and_faults(ros_nodes, rospy_client, tmp_path):
    client, costmap = _start(ros_nodes, rospy_client, tmp_path, "_sensors:=[scan, scan2]")
    ns = ros_nodes.namespace
    watcher = CostmapWatcher(rospy_client, ns)
    scan2 = _publisher(rospy_client, f"{ns}/scan2", costmap)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        first = client.step(0.0, 0.0)
        _wall_cells_ok(watcher.wait_grid_at(first.stamp, costmap))

        # Malformed scans on the second sensor: rejected with a reason, node alive.
        bad = _scan_msg(first.stamp, (-0.5, 0.5), 3, [1.0, 1.0, 1.0])
        bad.range_max = 0.01
        scan2.publish(bad)
        _wait_for(lambda: "scan2 rejected" in costmap.log(), 5.0, "rejection", costmap)
        assert "range_max" in costmap.log()

        # Fusion: scan2 (in the laser frame) sees an obstacle behind the robot, which the
        # 180-degree front laser cannot see: one grid holds both.
        behind = _scan_msg(first.stamp, (math.pi - 0.1, math.pi + 0.1), 3, [1.05] * 3)
        scan2.publish(behind)

        def fused():
            g = watcher.grid
            return g is not None and g.data[30, 20] == 100

        _wait_for(fused, 5.0, "scan2's obstacle in the grid", costmap)
        second = client.step(0.0, 0.0)
        grid = watcher.wait_grid_at(second.stamp, costmap)
        _wall_cells_ok(grid)
        assert grid.data[30, 20] == 100  # x = 0.1 - 1.05 -> column floor(2.05 / 0.1)
        assert grid.data[30, 21] == 99  # and it is inflated

        # scan2 goes silent for longer than sensor_timeout (1 s): warned, left out.
        for _ in range(7):
            last = client.step(0.0, 0.0)
        watcher.wait_grid_at(last.stamp, costmap)
        _wait_for(lambda: "sensor scan2" in costmap.log(), 5.0, "stale sensor warning", costmap)

        # Random LaserScans on the second sensor: the node stays alive (the strategy is the
        # fuzz suite's, tests/test_fuzz.py, which throws 500 per input at every node).
        ctx = Context(now=lambda: last.stamp)

        @settings(
            max_examples=30,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(msg=laser_scans(ctx))
        def fuzz(msg):
            scan2.publish(msg)
            time.sleep(0.01)

        fuzz()
        time.sleep(0.3)
        assert costmap.alive(), costmap.log()
        after = client.step(0.0, 0.0)
        # Accepted random scans leave their own marks (and scan2's last one is re-applied
        # until it times out), so only the wall itself is checked here.
        grid = watcher.wait_grid_at(after.stamp, costmap)
        assert (grid.data[20:41, WALL_COLUMN] == 100).all()
        log = costmap.log()
        assert "Traceback" not in log and "update failed" not in log, log

        # The simulator dies: no more tf. A scan then is skipped with a warning, node alive.
        scan = _publisher(rospy_client, f"{ns}/scan", costmap)
        client.close()
        client.process.stop()
        late = after.stamp + rospy_client.Duration(2.0)
        scan.publish(_scan_msg(late, (-0.5, 0.5), 3, [1.0, 1.0, 1.0]))
        _wait_for(lambda: "scan skipped" in costmap.log(), 5.0, "stale transform warning", costmap)
        assert "transform_tolerance" in costmap.log()
        assert watcher.grid_at(late) is None  # nothing published for it
        time.sleep(0.2)
        assert costmap.alive()
        scan.unregister()
    finally:
        scan2.unregister()
        watcher.close()
        client.close()


def test_unknown_parameter_fails_naming_it(ros_nodes):
    process = ros_nodes.rosrun("drl_local_planner", "costmap_node", "_robot_raduis:=0.3")
    _wait_for(lambda: not process.alive(), 30.0, "costmap_node to exit")
    assert process.popen.returncode != 0
    assert "robot_raduis" in process.log()


def test_footprint_is_published_latched(ros_nodes, rospy_client):
    from geometry_msgs.msg import PolygonStamped

    process = ros_nodes.rosrun(
        "drl_local_planner", "costmap_node", "_footprint:=[[0.3, 0.2], [-0.3, 0.2], [-0.3, -0.2]]"
    )
    got: List = []
    sub = rospy_client.Subscriber(
        f"{ros_nodes.namespace}/move_base/local_costmap/footprint", PolygonStamped, got.append
    )
    try:
        _wait_for(lambda: got, 30.0, "footprint", process)
        points = np.array([[p.x, p.y] for p in got[0].polygon.points])
        np.testing.assert_allclose(points, [[0.3, 0.2], [-0.3, 0.2], [-0.3, -0.2]], atol=1e-6)
        assert got[0].header.frame_id == "base_link"
    finally:
        sub.unregister()


def test_a_scan_slightly_older_than_the_last_is_dropped_not_a_wipe(
    ros_nodes, rospy_client, tmp_path
):
    """Finding 2: a scan stamped 0.2 s before the last one (reordered) must not clear the
    grid; only a real jump back (more than ~sensor_timeout, or the clock) does."""
    client, costmap = _start(ros_nodes, rospy_client, tmp_path)
    ns = ros_nodes.namespace
    watcher = CostmapWatcher(rospy_client, ns)
    scan = _publisher(rospy_client, f"{ns}/scan", costmap)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        for _ in range(10):  # 2 s of sim time, so that there is a past to go back to
            second = client.step(0.0, 0.0)
        _wall_cells_ok(watcher.wait_grid_at(second.stamp, costmap))
        time.sleep(0.5)  # whatever is still on the way on either topic
        count = len(watcher.fulls) + len(watcher.updates)
        # No returns at all (every ray clears): were it taken as a restart, the published
        # grid would lose the wall.
        older = second.stamp - rospy_client.Duration(0.2)
        scan.publish(_scan_msg(older, (-math.pi / 2, math.pi / 2), 181, [math.inf] * 181))
        time.sleep(1.0)
        assert len(watcher.fulls) + len(watcher.updates) == count, "the old scan was used"
        _wall_cells_ok(watcher.grid)
        _wait_for(lambda: "out of order" in costmap.log(), 5.0, "the drop log", costmap)
        # Time really going back (a new run, beyond sensor_timeout) still starts afresh.
        earlier = second.stamp - rospy_client.Duration(1.6)
        scan.publish(_scan_msg(earlier, (-math.pi / 2, math.pi / 2), 181, [math.inf] * 181))
        _wait_for(lambda: "went back in time" in costmap.log(), 5.0, "the restart", costmap)
        assert costmap.alive()
    finally:
        scan.unregister()
        watcher.close()
        client.close()


def test_tf_stamp_problem_names_the_reason():
    from drl_local_planner.ros_time import LATEST_TF_STAMP_S, tf_stamp_problem

    assert tf_stamp_problem(100.0, 100.0, 5.0) == ""
    assert tf_stamp_problem(104.0, 100.0, 5.0) == ""
    assert "in the future" in tf_stamp_problem(106.0, 100.0, 5.0)
    assert tf_stamp_problem(106.0, 0.0, 5.0) == ""  # no clock yet: nothing to compare with
    assert tf_stamp_problem(106.0, 100.0, None) == ""  # None: only the range is checked
    assert "32-bit" in tf_stamp_problem(LATEST_TF_STAMP_S + 1.0, 0.0, None)


def test_transforms_stamped_far_ahead_are_dropped_not_fatal(ros_nodes, rospy_client, tmp_path):
    """Found by tests/test_fuzz.py: one tf stamped at the end of the 32-bit time range
    terminated costmap_node inside tf2 ("Time is out of dual 32-bit range"); one stamped a
    while ahead became its frame's newest entry, after which tf2 refused every real one. Both
    are dropped with a warning; the grid keeps following the simulator's transforms."""
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    client, costmap = _start(ros_nodes, rospy_client, tmp_path)
    ns = ros_nodes.namespace
    watcher = CostmapWatcher(rospy_client, ns)
    tf_pub = rospy_client.Publisher(f"{ns}/tf", TFMessage, queue_size=10)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        _wait_for(lambda: tf_pub.get_num_connections() > 0, 10.0, "tf link", costmap)
        first = client.step(0.0, 0.0)
        watcher.wait_grid_at(first.stamp, costmap)
        for secs, nsecs in ((2**32 - 1, 999_999_998), (first.stamp.secs + 100, 0)):
            t = TransformStamped(child_frame_id="base_link")
            t.header.frame_id, t.header.stamp = "odom", rospy_client.Time(secs, nsecs)
            t.transform.translation.x, t.transform.rotation.w = 3.0, 1.0
            tf_pub.publish(TFMessage(transforms=[t]))
        _wait_for(lambda: "dropped" in costmap.log(), 5.0, "the drop warning", costmap)
        time.sleep(0.3)
        assert costmap.alive(), costmap.log()
        later = client.step(0.0, 0.0)
        # The robot is still at the origin: the transform 3 m ahead was not used.
        _wall_cells_ok(watcher.wait_grid_at(later.stamp, costmap))
    finally:
        tf_pub.unregister()
        watcher.close()
        client.close()


def test_a_transform_that_follows_its_scan_is_waited_for(ros_nodes, rospy_client, tmp_path):
    """Found by CI (a lock-step bridge reset timed out): tf and the scan come over two
    connections, so on a loaded machine the transform at a scan's stamp can come tens of ms
    after the scan. The callback waited 0.05 s, then took the newest transform within
    transform_tolerance: the previous step's pose, silently (or, at the first scan, skipped
    it). A transform 0.08 s late is now used; a fallback is warned about."""
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    client, costmap = _start(ros_nodes, rospy_client, tmp_path)
    ns = ros_nodes.namespace
    watcher = CostmapWatcher(rospy_client, ns)
    tf_pub = rospy_client.Publisher(f"{ns}/tf", TFMessage, queue_size=10)
    scan = _publisher(rospy_client, f"{ns}/scan", costmap)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        _wait_for(lambda: tf_pub.get_num_connections() > 0, 10.0, "tf link", costmap)
        first = client.step(0.0, 0.0)
        assert watcher.wait_grid_at(first.stamp, costmap).origin[0] == pytest.approx(-3.0)
        later = first.stamp + rospy_client.Duration(0.2)  # within transform_tolerance (0.3 s)
        scan.publish(_scan_msg(later, (-0.5, 0.5), 3, [1.05, 1.05, 1.05]))
        time.sleep(0.08)
        moved = TransformStamped(child_frame_id="base_link")
        moved.header.frame_id, moved.header.stamp = "odom", later
        moved.transform.translation.x, moved.transform.rotation.w = 0.5, 1.0
        tf_pub.publish(TFMessage(transforms=[moved]))
        # The window is centred on the robot where the late transform puts it, 0.5 m ahead,
        # and the hit ahead is marked from the laser there: 0.5 + 0.1 + 1.05 = 1.65 m, column
        # 41 of the window from -2.5 m (from the old pose, it would be at 1.15 m).
        grid = watcher.wait_grid_at(later, costmap)
        assert grid.origin == pytest.approx((-2.5, -3.0)), grid.origin
        assert grid.data[30, 41] == 100 and grid.data[30, 36] < 99
        assert "used the newest" not in costmap.log()
        assert costmap.alive()
    finally:
        scan.unregister()
        tf_pub.unregister()
        watcher.close()
        client.close()
