"""Faults of the whole graph (sim_node + costmap_node + planner_node) through a real master.

While the robot drives to a goal: a node killed with SIGKILL, the simulator paused (SIGSTOP),
tf dropped or late, the master restarted. The simulated robot must stop, and drive again once
the fault is gone where the graph can recover by itself.

One graph serves the tests that share the session's master (nodes a test kills are started
again by the next one); the master restart gets a private master of its own. planner_node
hears tf through a relay in this process, which can drop or delay it; costmap_node reads the
simulator's tf directly.
"""

from __future__ import annotations

import collections
import math
import os
import signal
import sys
import textwrap
import threading
import time
import xmlrpc.client
from typing import List, Tuple

import pytest

from box2d_sim.master_watch import lookup_node
from tests.conftest import NodeLauncher
from tests.rosgraph_harness import RosGraph
from tests.test_sim_node import _wait_for

pytestmark = pytest.mark.ros

PERIOD = 0.2  # planner_node's control period and sim_node's step [s]
CMD_TIMEOUT = 0.5  # the robot model's cmd_timeout [s of sim time]
CLOCK_TIMEOUT = 0.5  # planner_node's ~clock_timeout [wall s]
TRANSFORM_TOLERANCE = 0.3  # planner_node's ~transform_tolerance [s]

# A 20 m corridor: the robot drives along it for the whole module, end to end.
CORRIDOR = """
bounds: [0.0, 0.0, 20.0, 4.0]
obstacles:
  - {type: wall, name: south, start: [0.0, 0.0], end: [20.0, 0.0], thickness: 0.1}
  - {type: wall, name: east, start: [20.0, 0.0], end: [20.0, 4.0], thickness: 0.1}
  - {type: wall, name: north, start: [20.0, 4.0], end: [0.0, 4.0], thickness: 0.1}
  - {type: wall, name: west, start: [0.0, 4.0], end: [0.0, 0.0], thickness: 0.1}
robots:
  - {name: robot, model: MODEL, pose: [1.0, 2.0, 0.0]}
"""
ENDS = ((18.5, 2.0), (1.5, 2.0))


def _corridor_file(directory) -> str:
    from box2d_sim.simulation import default_model_file

    path = directory / "corridor.world.yaml"
    path.write_text(CORRIDOR.replace("MODEL", default_model_file()))
    return str(path)


def _zero(v: float, w: float) -> bool:
    return v == 0.0 and w == 0.0


def _signal_group(process, sig: int) -> None:
    os.killpg(process.pid, sig)


def _sigkill(process) -> None:
    _signal_group(process, signal.SIGKILL)
    process.popen.wait(timeout=10.0)


class TfRelay:
    """Forwards `{ns}/tf` to `{ns}/tf_relay`: "pass", "drop" everything, or "late" (each
    message `delay` wall seconds after it came)."""

    def __init__(self, rospy, ns: str, delay: float = 0.8) -> None:
        from tf2_msgs.msg import TFMessage

        self.mode = "pass"
        self.delay = delay
        self._held: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.pub = rospy.Publisher(f"{ns}/tf_relay", TFMessage, queue_size=50)
        self.sub = rospy.Subscriber(f"{ns}/tf", TFMessage, self._on_tf, queue_size=50)
        self._thread = threading.Thread(target=self._release, daemon=True)
        self._thread.start()

    def set_mode(self, mode: str) -> None:
        with self._lock:
            self.mode = mode
            self._held.clear()  # older than what passes from now on

    def _on_tf(self, msg) -> None:
        with self._lock:
            mode = self.mode
            if mode == "late":
                self._held.append((time.monotonic() + self.delay, msg))
        if mode == "pass":
            self.pub.publish(msg)

    def _release(self) -> None:
        while not self._stop.is_set():
            with self._lock:  # a mode change in between would let an old one overtake
                while self._held and self._held[0][0] <= time.monotonic():
                    self.pub.publish(self._held.popleft()[1])
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sub.unregister()
        self.pub.unregister()


class FaultGraph:
    """sim_node (free run, real time) in the corridor, costmap_node and planner_node, all in
    one namespace of the session's master; records cmd_vel and odom with wall times."""

    def __init__(self, rospy, launcher: NodeLauncher, world: str) -> None:
        from geometry_msgs.msg import Twist
        from move_base_msgs.msg import MoveBaseAction
        from nav_msgs.msg import Odometry

        from drl_local_planner.planner_node import QuietSimpleActionClient

        self.rospy = rospy
        self.launcher = launcher
        self.ns = ns = launcher.namespace
        self.world = world
        self.sim = self.costmap = self.planner = None
        self.cmds: List[Tuple[float, float, float]] = []  # (wall, v, w)
        self.odoms: List[Tuple[float, float, float, float, float, float]] = []
        # ^ (wall, stamp, x, y, v, w)
        self.relay = TfRelay(rospy, ns)
        self._subs = [
            rospy.Subscriber(f"{ns}/cmd_vel", Twist, self._on_cmd, queue_size=100),
            rospy.Subscriber(f"{ns}/odom", Odometry, self._on_odom, queue_size=100),
        ]
        self.client = QuietSimpleActionClient(f"{ns}/move_base", MoveBaseAction)

    def _on_cmd(self, msg) -> None:
        self.cmds.append((time.monotonic(), msg.linear.x, msg.angular.z))

    def _on_odom(self, msg) -> None:
        p, t = msg.pose.pose.position, msg.twist.twist
        stamp = msg.header.stamp.to_sec()
        self.odoms.append((time.monotonic(), stamp, p.x, p.y, t.linear.x, t.angular.z))

    # --- nodes ---------------------------------------------------------------------------

    def _remaps(self, tf_topic: str) -> List[str]:
        ns = self.ns
        return [f"/tf:={ns}/{tf_topic}", f"/tf_static:={ns}/tf_static", f"/clock:={ns}/clock"]

    def start_sim(self) -> None:
        count = len(self.odoms)
        self.sim = self.launcher.rosrun(
            "box2d_sim", "sim_node", f"_world_file:={self.world}", "_real_time_factor:=1.0"
        )
        _wait_for(lambda: len(self.odoms) > count, 60.0, "odom from sim_node", self.sim)

    def start_costmap(self) -> None:
        # Every node reads /use_sim_time once, at start; other suites share the master.
        self.rospy.set_param("/use_sim_time", True)
        self.costmap = self.launcher.rosrun(
            "drl_local_planner", "costmap_node", *self._remaps("tf")
        )

    def start_planner(self) -> None:
        self.rospy.set_param("/use_sim_time", True)
        self.planner = self.launcher.rosrun(
            "drl_local_planner", "planner_node", *self._remaps("tf_relay"), "_backend:=numpy"
        )
        deadline = time.monotonic() + 60.0
        while not self.client.wait_for_server(self.rospy.Duration(0.5)):
            if not self.planner.alive() or time.monotonic() > deadline:
                raise AssertionError(f"planner_node did not come up:\n{self.planner.log()}")

    def ensure(self) -> None:
        """Every node running (a test before may have killed one); tf passing."""
        self.relay.set_mode("pass")
        if self.sim is None or not self.sim.alive():
            # A new simulator starts its clock at 0: start the others afresh as well.
            for process in (self.planner, self.costmap):
                if process is not None:
                    process.stop()
            self.start_sim()
            self.costmap = self.planner = None
        if self.costmap is None or not self.costmap.alive():
            self.start_costmap()
        if self.planner is None or not self.planner.alive():
            self.start_planner()

    # --- driving -------------------------------------------------------------------------

    def pose(self) -> Tuple[float, float]:
        _wait_for(lambda: self.odoms, 10.0, "odom", self.sim)
        return self.odoms[-1][2], self.odoms[-1][3]

    def drive(self) -> None:
        """A goal at the far end of the corridor; returns once the robot moves."""
        from tests.test_planner_node import _goal

        self.ensure()
        x, _ = self.pose()
        self.client.send_goal(_goal(*ENDS[1 if x > 10.0 else 0]))
        self.wait_moving(time.monotonic(), "the robot driving to its goal")

    def wait_moving(self, since: float, what: str, timeout: float = 40.0) -> None:
        """Until a non-zero command after `since` has the robot moving at > 0.1 m/s."""

        def moving() -> bool:
            commanded = any(t > since and not _zero(v, w) for t, v, w in self.cmds[-20:])
            fast = self.odoms and self.odoms[-1][0] > since and abs(self.odoms[-1][4]) > 0.1
            return commanded and fast

        try:
            _wait_for(moving, timeout, what, self.planner)
        except AssertionError as err:
            state = self.client.get_state() if self.client.gh is not None else None
            last = f"goal state {state}, cmds {self.cmds[-3:]}, odom {self.odoms[-1:]}"
            raise AssertionError(f"{err}\n{last}") from None

    def cmds_after(self, t: float) -> List[Tuple[float, float, float]]:
        return [c for c in list(self.cmds) if c[0] > t]

    def stop_goal(self) -> None:
        """Cancel this goal and wait for its end. (A cancel-all could overtake: it travels
        on another topic than the next goal, and would cancel that one too.)"""
        if self.client.gh is None or self.planner is None or not self.planner.alive():
            return
        self.client.cancel_goal()
        assert self.client.wait_for_result(self.rospy.Duration(10.0)), "the cancel unanswered"

    def close(self) -> None:
        self.stop_goal()
        self.relay.close()
        for sub in self._subs:
            sub.unregister()
        self.launcher.stop_all()


@pytest.fixture(scope="module")
def graph(ros_master, rospy_client, tmp_path_factory):
    world = _corridor_file(tmp_path_factory.mktemp("faults"))
    use_sim_time = rospy_client.get_param("/use_sim_time", False)
    faults = FaultGraph(rospy_client, NodeLauncher(ros_master), world)
    try:
        yield faults
    finally:
        faults.close()
        rospy_client.set_param("/use_sim_time", use_sim_time)


def _assert_stopped_within(graph: FaultGraph, fault_at: float, within: float) -> None:
    """After the fault at most one more non-zero command (a cycle under way may end with
    its own), a zero within `within` wall seconds, and from then on zero every period."""
    after = graph.cmds_after(fault_at)
    moving = [c for c in after if not _zero(c[1], c[2])]
    assert len(moving) <= 1, f"commands on old data after the fault: {moving}"
    assert all(t < fault_at + within for t, _, _ in moving), f"driving on: {moving}"
    assert any(t < fault_at + within and _zero(v, w) for t, v, w in after), (
        f"no zero twist within {within} s: {after}"
    )
    late = [c for c in after if c[0] >= fault_at + within]
    assert len(late) >= 3, f"not one zero twist per period: {after}"


# --------------------------------------------------------------------------------- tf


@pytest.mark.parametrize("fault", ["drop", "late"])
def test_tf_dropped_or_late_gives_zero_twist_and_driving_resumes(graph, fault):
    """No odom -> base_link for planner_node, or each transform 0.8 s late (tolerance
    0.3 s): zero twist within tolerance + one period (+ slack), no crash; fresh tf again and
    the robot drives on."""
    graph.drive()
    graph.relay.set_mode(fault)
    fault_at = time.monotonic()
    time.sleep(2.0)
    late = graph.cmds_after(fault_at + TRANSFORM_TOLERANCE + PERIOD + 0.4)
    assert len(late) >= 3, "planner_node went silent instead of sending zero twists"
    assert all(_zero(v, w) for _, v, w in late), late
    # (The warning is throttled: the second case may find only the first one's.)
    assert "s old (> 0.3 s): zero twist" in graph.planner.log()
    assert graph.planner.alive()
    graph.relay.set_mode("pass")
    graph.wait_moving(time.monotonic(), "driving again with fresh tf")
    graph.stop_goal()


# ----------------------------------------------------------------------------- the clock


def test_simulator_paused_gives_zero_twist_in_wall_time_then_drives_on(graph):
    """The whole simulator process stops (SIGSTOP: clock, scans and odom freeze, its links
    stay up), so every input stays as fresh as it was in sim time: the wall-clock watchdog
    must stop the robot, within ~clock_timeout + one period (+ slack), and keep sending zero
    each period. The fake-robot version of this is test_planner_node.py::
    test_stopped_sim_clock_gives_zero_twist_in_wall_time."""
    graph.drive()
    _signal_group(graph.sim, signal.SIGSTOP)
    paused_at = time.monotonic()
    try:
        time.sleep(2.0)
        _assert_stopped_within(graph, paused_at, CLOCK_TIMEOUT + PERIOD + 0.5)
        assert "clock stopped" in graph.planner.log()
    finally:
        _signal_group(graph.sim, signal.SIGCONT)
    graph.wait_moving(time.monotonic(), "driving again once the simulator runs")
    graph.stop_goal()


# ----------------------------------------------------------------------- killed nodes


def test_costmap_node_killed_zero_twist_then_driving_again_after_restart(graph):
    """costmap_node dies: its link drops, the next cycle sends zero (well before the 0.5 s
    costmap timeout); a new costmap_node and the robot drives on."""
    graph.drive()
    _sigkill(graph.costmap)
    killed_at = time.monotonic()
    time.sleep(1.5)
    # One period (0.2 s) + slack, under the costmap timeout (0.5 s) that alone would stop it.
    _assert_stopped_within(graph, killed_at, 0.45)
    assert "no publisher connected on move_base/local_costmap/costmap" in graph.planner.log()
    graph.start_costmap()
    restarted = time.monotonic()
    start = graph.pose()
    graph.wait_moving(restarted, "driving again after costmap_node restarted")
    _wait_for(lambda: math.dist(graph.pose(), start) > 0.1, 20.0, "progress", graph.planner)
    graph.stop_goal()


def test_planner_node_killed_the_base_stops_within_cmd_timeout(graph):
    """kill -9 planner_node: no zero twist is sent, so sim_node's cmd_timeout (0.5 s of sim
    time) alone must stop the base."""
    graph.drive()
    _wait_for(lambda: abs(graph.odoms[-1][4]) > 0.2, 20.0, "speed", graph.planner)
    sim_at_kill = graph.odoms[-1][1]
    _sigkill(graph.planner)
    time.sleep(2.0)
    # The last command may reach the sim up to one step after the odom we saw; the drive
    # stops at the first step at least cmd_timeout after it.
    deadline = sim_at_kill + PERIOD + CMD_TIMEOUT + PERIOD
    at_rest = [o for o in list(graph.odoms) if o[1] >= deadline]
    assert len(at_rest) >= 3, "sim_node stopped publishing odom"
    assert all(_zero(o[4], o[5]) for o in at_rest), at_rest[:3]
    assert len({(o[2], o[3]) for o in at_rest}) == 1, "the base still moves"


def test_simulator_killed_gives_zero_twist_within_one_wall_period(graph):
    """kill -9 sim_node: the clock stops for good and its publisher is gone; planner_node
    sends zero within one period of wall time, and every period after."""
    graph.drive()
    _sigkill(graph.sim)
    killed_at = time.monotonic()
    time.sleep(1.5)
    _assert_stopped_within(graph, killed_at, 0.45)
    assert "no /clock publisher connected" in graph.planner.log()
    assert graph.planner.alive()
    graph.stop_goal()


# ------------------------------------------------------------------------- the master


def test_master_watch_says_lost_only_once_the_master_knew_the_node():
    from box2d_sim.master_watch import MasterWatch

    watch = MasterWatch("/planner", "http://robot:4000/", "http://robot:11311/")
    assert watch.observe("") is None  # registration may still be under way
    assert watch.observe(None) is None and not watch.answering  # no master: links work on
    assert watch.observe("http://robot:4000/") is None and watch.answering and watch.seen
    assert watch.observe(None) is None  # down for a moment: no loss by itself
    lost = watch.observe("")  # answering again, without us: a new master
    assert lost and "no longer knows this node (/planner" in lost and "11311" in lost
    other = watch.observe("http://elsewhere:5000/")
    assert other and "holds another node as /planner" in other


def test_lookup_node_asks_the_master(ros_master, rospy_client):
    from drl_local_planner.processes import free_port

    me = rospy_client.get_name()
    assert lookup_node(ros_master.uri, me) == rospy_client.get_node_uri()
    assert lookup_node(ros_master.uri, "/no_such_node") == ""
    assert lookup_node(f"http://127.0.0.1:{free_port()}/", me, timeout=0.5) is None
    # A node the master knows by a parameter subscription alone (what rospy's logging
    # sends a new master) holds no topic there: not registered.
    master = xmlrpc.client.ServerProxy(ros_master.uri)
    ghost, ghost_uri = "/ghost_of_a_restart", f"http://127.0.0.1:{free_port()}/"
    master.subscribeParam(ghost, ghost_uri, "/rosout_disable_topics_generation")
    try:
        assert master.lookupNode("/test", ghost)[2] == ghost_uri
        assert lookup_node(ros_master.uri, ghost) == ""
    finally:
        master.unsubscribeParam(ghost, ghost_uri, "/rosout_disable_topics_generation")


OBSERVER = textwrap.dedent(
    """
    # Sends one goal and records, with wall (monotonic) times: cmd_vel, odom, the result.
    import sys
    import threading
    import time

    import rospy
    from geometry_msgs.msg import Twist
    from move_base_msgs.msg import MoveBaseAction, MoveBaseGoal
    from nav_msgs.msg import Odometry

    from drl_local_planner.planner_node import QuietSimpleActionClient

    out = open(sys.argv[1], "w", buffering=1)
    lock = threading.Lock()


    def write(line):
        with lock:  # one whole line at a time, from every callback thread
            out.write(line + "\\n")


    rospy.init_node("observer", disable_signals=True)
    rospy.Subscriber(
        "cmd_vel", Twist, lambda m: write(f"cmd {time.monotonic()} {m.linear.x} {m.angular.z}")
    )
    rospy.Subscriber(
        "odom",
        Odometry,
        lambda m: write(
            f"odom {time.monotonic()} {m.pose.pose.position.x} {m.pose.pose.position.y} "
            f"{m.twist.twist.linear.x} {m.twist.twist.angular.z}"
        ),
    )
    client = QuietSimpleActionClient("move_base", MoveBaseAction)
    while not client.wait_for_server(rospy.Duration(0.5)):
        pass
    goal = MoveBaseGoal()
    goal.target_pose.header.frame_id = "map"
    goal.target_pose.pose.position.x, goal.target_pose.pose.position.y = 18.5, 2.0
    goal.target_pose.pose.orientation.w = 1.0
    client.send_goal(goal)
    client.wait_for_result()
    text = client.get_goal_status_text().replace("\\n", " ")
    write(f"result {time.monotonic()} {client.get_state()} {text}")
    while True:
        time.sleep(1.0)
    """
)


def _records(path) -> Tuple[list, list, list]:
    cmds, odoms, results = [], [], []
    for line in path.read_text().split("\n")[:-1]:  # the last may be half written
        kind, _, rest = line.partition(" ")
        if kind == "cmd":
            cmds.append(tuple(float(v) for v in rest.split()))
        elif kind == "odom":
            odoms.append(tuple(float(v) for v in rest.split()))
        elif kind == "result":
            t, state, text = rest.split(" ", 2)
            results.append((float(t), int(state), text))
    return cmds, odoms, results


def test_master_restart_stops_the_robot_and_the_planner_exits_naming_it(tmp_path):
    """rospy never registers again with a new master, so after a restart the nodes run on
    unseen: their links still carry data (the robot would drive on) but nothing new can
    reach them. Each node notices the master no longer knows it and exits, naming it, with
    status 1 for a supervisor to start it again: planner_node first sends zero twist and
    aborts the goal with the reason. (The base's own stop on the zero command is the kill -9
    tests'; here the simulator exits about when the planner does.)"""
    graph = RosGraph(tmp_path)
    world = _corridor_file(tmp_path)
    records = tmp_path / "observer.txt"
    observer_file = tmp_path / "observer.py"
    observer_file.write_text(OBSERVER)
    try:
        graph.start_master()
        # Before any node starts: each reads /use_sim_time once, at init.
        xmlrpc.client.ServerProxy(graph.uri).setParam("/test", "/use_sim_time", True)
        sim = graph.rosrun("box2d_sim", "sim_node", f"_world_file:={world}")
        costmap = graph.rosrun("drl_local_planner", "costmap_node")
        planner = graph.rosrun("drl_local_planner", "planner_node", "_backend:=numpy")
        observer = graph.group.start("observer", [sys.executable, str(observer_file), str(records)])

        def moving() -> bool:
            _, odoms, _ = _records(records)
            return bool(odoms) and abs(odoms[-1][3]) > 0.1

        _wait_for(lambda: records.exists() and moving(), 90.0, "the robot driving", planner)
        # Each node's watch must have seen the master hold it once (MasterWatch: before
        # that, registration may still be under way); it asks once a second.
        for name in ("/sim", "/costmap", "/planner"):
            _wait_for(lambda name=name: lookup_node(graph.uri, name), 10.0, f"{name} registered")
        time.sleep(1.5)
        _sigkill(graph.master)
        graph.start_master()
        restarted_at = time.monotonic()

        _wait_for(lambda: not planner.alive(), 20.0, "planner_node to exit", planner)
        exited_at = time.monotonic()
        log = planner.log()
        assert planner.returncode() != 0, log
        assert "master" in log and "no longer knows this node" in log, log
        _wait_for(lambda: _records(records)[2], 5.0, "the goal's result", observer)
        for node, name in ((sim, "sim_node"), (costmap, "costmap_node")):
            _wait_for(lambda node=node: not node.alive(), 20.0, f"{name} to exit", node)
            node_log = node.log()
            assert node.returncode() == 1, node_log
            assert f"{name}: the ROS master" in node_log, node_log
            assert "no longer knows this node" in node_log and "exiting" in node_log, node_log
        cmds, _, results = _records(records)
        _, state, text = results[0]
        assert state == 4 and "master" in text, results  # ABORTED, naming why
        assert _zero(*cmds[-1][1:]), cmds[-3:]
        assert exited_at - restarted_at < 10.0
    finally:
        graph.stop_all()
