"""Every subscribed topic and every service of sim_node, costmap_node and planner_node,
fuzzed with hypothesis through a real rosmaster (strategies: tests/message_strategies.py).

After every example: no node has died, every service call was answered (a refusal is an
answer) within SERVICE_TIMEOUT_S, and
- planner_node: every twist it published is finite, within the speed limits and, unless it
  is a stop (zero), within the acceleration limits from the one before;
- sim_node: odometry is finite and, unless something touched the robot, within the drive's
  limits; after a non-finite command the robot does not speed up (it decelerates to a stop);
- costmap_node: every grid and update it published is well-formed;
and after the last example of an input the node works again on its graph's own data (the
planner drives, the costmap publishes, the simulator steps).
Each node's graph stays up for all of its inputs (one start per graph, not per input).
`test_every_input_of_every_node_is_fuzzed` asks the master what each node subscribes to and
serves, so an input added to a node without a case here fails the suite.

Examples per input: FUZZ_EXAMPLES (`make fuzz` sets 500), else DEFAULT_EXAMPLES (`make test`).
Shrinking is off: the graph carries state from one example to the next, so a smaller
example would not replay the failure; the failing message is printed as drawn.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Tuple

import pytest
from hypothesis import HealthCheck, Phase, given, settings

from tests.conftest import NodeLauncher
from tests.message_strategies import (
    Context,
    fuzz_examples,
    fuzz_inputs,
    laser_scans,
    occupancy_grids,
)
from tests.test_costmap_node import WALL_AHEAD, CostmapWatcher, _scan_msg, _subscribed
from tests.test_planner_node import FakeRobot, PlanSender, _goal, start_planner
from tests.test_sim_node import SimClient, _wait_for, _write_world

pytestmark = pytest.mark.ros

DEFAULT_EXAMPLES = 6
EXAMPLES = fuzz_examples(DEFAULT_EXAMPLES)
SERVICE_TIMEOUT_S = 10.0
PACE_S = 0.02
"""Wall seconds after each published message: the node's queue (often 1) takes it in."""

# planner_node's defaults (README parameter table) and its back-off speed (recovery.py).
MAX_V, MAX_W, MAX_ACC_V, MAX_ACC_W, PERIOD, BACK_OFF_V = 0.6, 0.9, 3.0, 9.0, 0.2, 0.1
# box2d_sim/models/robot.model.yaml's drive.
DRIVE_MAX_V, DRIVE_MAX_W = 1.0, 1.5
EPS = 1e-6


def _settings():
    return settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        phases=(Phase.explicit, Phase.generate),
        suppress_health_check=list(HealthCheck),
    )


def call_service(name: str, srv_type, request) -> Tuple[Optional[Any], str]:
    """(response, "") or (None, the refusal); AssertionError when no answer comes in time."""
    import rospy

    out: Dict[str, Any] = {}

    def run() -> None:
        try:
            out["response"] = rospy.ServiceProxy(name, srv_type)(request)
        except (rospy.ServiceException, rospy.ROSException) as exc:
            out["error"] = str(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(SERVICE_TIMEOUT_S)
    if thread.is_alive():
        raise AssertionError(f"{name}: no answer within {SERVICE_TIMEOUT_S:g} s to\n{request}")
    return out.get("response"), out.get("error", "")


def _log_problems(log: str) -> List[str]:
    """Exceptions that escaped a callback or a service handler (rospy prints 'bad callback'
    or 'Error processing request' with the traceback), and C++ aborts."""
    marks = ("bad callback", "Traceback", "Error processing request", "terminate called")
    return [line for line in log.splitlines() if any(m in line for m in marks)]


@dataclass
class Input:
    """One fuzzed input of a node: a topic it subscribes to or a service it serves."""

    kind: str
    """'topic' or 'service'."""
    cls: Any
    """The message class (topic) or the service class."""
    valid: Callable[[], Any]
    """A valid message or request, as a healthy graph sends it (mutated by the fuzz)."""
    extra: Tuple[Any, ...] = ()
    """Hand-made strategies on top of any_message and mutated."""
    prepare: Optional[Callable[[Any], Any]] = None
    """Applied to every drawn message (to leave out a known, reported failure)."""

    @property
    def message_class(self):
        return self.cls._request_class if self.kind == "service" else self.cls


def _logger_services(node: str) -> Dict[str, Input]:
    """Every rospy node serves these two."""
    from roscpp.srv import GetLoggers, SetLoggerLevel

    def level():
        return SetLoggerLevel._request_class(logger="rosout", level="info")

    return {
        f"{node}/get_loggers": Input("service", GetLoggers, GetLoggers._request_class),
        f"{node}/set_logger_level": Input("service", SetLoggerLevel, level),
    }


def _tf2_frames(node: str) -> Dict[str, Input]:
    """tf2_ros.TransformListener's introspection service."""
    from tf2_msgs.srv import FrameGraph

    return {f"{node}/tf2_frames": Input("service", FrameGraph, FrameGraph._request_class)}


class Graph:
    """A node under test with what feeds it; the fuzz calls before/after around each example."""

    node = ""
    """The node's name in its namespace (planner, sim, costmap)."""

    def __init__(self, ros_master) -> None:
        self.launcher = NodeLauncher(ros_master)
        self.ns = self.launcher.namespace
        self.process = None
        self.ctx: Optional[Context] = None

    def inputs(self) -> Dict[str, Input]:
        """Every input of the node: topic or service (relative to the namespace) -> Input."""
        raise NotImplementedError(type(self).__name__)

    def before(self, topic: str, msg) -> None:
        """Right before the example's message goes out."""

    def after(self, topic: str, msg, response, what: str) -> None:
        """After it: the invariants (AssertionError naming `what` when one breaks)."""

    def finish(self, topic: str) -> None:
        """After the last example of `topic`: restore what it may have left broken, check."""

    def close(self) -> None:
        self.launcher.stop_all()


# ------------------------------------------------------------------------------- planner_node


LIMITS = {"max_v": MAX_V, "max_w": MAX_W, "max_acc_v": MAX_ACC_V, "max_acc_w": MAX_ACC_W}
RETUNE_SLACK_S = 0.5
"""Wall seconds after a reconfigure in which a command may still follow the old limits."""


class TwistChecker:
    """The planner's invariant over the commands it published, checked incrementally, with
    the limits it runs with (dynamic_reconfigure may change them)."""

    def __init__(self, robot: FakeRobot) -> None:
        self.robot = robot
        self.seen = 0
        self.moving = 0
        self.previous = (0.0, 0.0)
        self.limits = dict(LIMITS)
        self.relaxed = dict(LIMITS)
        self.relaxed_until = -math.inf

    def retune(self, limits: Dict[str, float]) -> None:
        """New limits in force now; until RETUNE_SLACK_S from now a command may follow either
        (a cycle under way), and the first one after the change may step to them at once."""
        now = time.monotonic()
        base = self.relaxed if now <= self.relaxed_until else self.limits
        self.relaxed = {k: max(base[k], limits[k]) for k in LIMITS}
        self.limits = dict(limits)
        self.relaxed_until = now + RETUNE_SLACK_S
        self.previous = None

    def violations(self) -> List[str]:
        out = []
        cmds, times = list(self.robot.cmds), list(self.robot.cmd_times)
        for cmd, at in zip(cmds[self.seen :], times[self.seen :]):
            v, w = cmd.linear.x, cmd.angular.z
            extra = (cmd.linear.y, cmd.linear.z, cmd.angular.x, cmd.angular.y)
            where = f"command {self.seen}: ({v!r}, {w!r})"
            self.seen += 1
            lim = self.relaxed if at <= self.relaxed_until else self.limits
            if not all(math.isfinite(x) for x in (v, w, *extra)):
                out.append(f"{where} is not finite")
                continue
            if any(extra):
                out.append(f"{where} has non-zero fields other than linear.x, angular.z")
            if not (-BACK_OFF_V - EPS <= v <= lim["max_v"] + EPS and abs(w) <= lim["max_w"] + EPS):
                out.append(f"{where} breaks the speed limits {lim}")
            if (v, w) != (0.0, 0.0):  # a stop may come at once; anything else ramps
                self.moving += 1
                if self.previous is not None and at > self.relaxed_until:
                    pv, pw = self.previous
                    dv, dw = lim["max_acc_v"] * PERIOD + EPS, lim["max_acc_w"] * PERIOD + EPS
                    if abs(v - pv) > dv or abs(w - pw) > dw:
                        out.append(
                            f"{where} after ({pv!r}, {pw!r}) breaks the acceleration limits {lim}"
                        )
            self.previous = (v, w)
        return out


def _without_group_states(request):
    """Known failure, left out: a group state naming no group of the description makes
    dynamic_reconfigure's own decode_config raise AttributeError inside the service handler
    (rospy logs the traceback, the caller gets "'NoneType' object has no attribute 'id'",
    the node lives on). Names, values and types of the parameters themselves are fuzzed."""
    request.config.groups = []
    return request


def _reconfigure(node: str, name: str, value: float) -> Dict[str, Input]:
    """dynamic_reconfigure's ~set_parameters; the valid request sets `name` to `value`."""
    from dynamic_reconfigure.msg import Config, DoubleParameter
    from dynamic_reconfigure.srv import Reconfigure

    def valid():
        return Reconfigure._request_class(
            config=Config(doubles=[DoubleParameter(name=name, value=value)])
        )

    return {
        f"{node}/set_parameters": Input(
            "service", Reconfigure, valid, prepare=_without_group_states
        )
    }


def _config_values(config) -> Dict[str, Any]:
    return {
        p.name: p.value
        for group in (config.bools, config.ints, config.strs, config.doubles)
        for p in group
    }


def _restore(name: str, values: Dict[str, Any]) -> None:
    """Set a node's reconfigurable values back (what a fuzzed request may have changed)."""
    from dynamic_reconfigure.msg import BoolParameter, Config, DoubleParameter, StrParameter
    from dynamic_reconfigure.srv import Reconfigure

    config = Config()
    for key, value in values.items():
        if isinstance(value, bool):
            config.bools.append(BoolParameter(name=key, value=value))
        elif isinstance(value, str):
            config.strs.append(StrParameter(name=key, value=value))
        else:
            config.doubles.append(DoubleParameter(name=key, value=float(value)))
    response, refusal = call_service(name, Reconfigure, Reconfigure._request_class(config=config))
    assert response is not None, f"{name}: the defaults were refused: {refusal}"


class PlannerGraph(Graph):
    """A FakeRobot and planner_node (tests/test_planner_node.py), kept driving a goal: the
    fake stands still, so goals end (patience, recoveries, fuzzed cancels) and a new one goes
    out before every example."""

    node = "planner"
    GOAL = (5.0, 1.0)

    def __init__(self, ros_master, rospy, kind: str) -> None:
        from std_srvs.srv import Empty, EmptyResponse

        super().__init__(ros_master)
        self.kind = kind
        self.rospy = rospy
        self.scan = kind in ("vfh", "ppo")
        params = {
            "d3qn": (),
            "ppo": ("_planner:=ppo",),
            "vfh": ("_planner:=vfh", "_use_external_plan:=true"),
        }[kind]
        # What planner_node's move_base/clear_costmaps forwards to (costmap_node's service).
        self.clear_srv = rospy.Service(
            f"{self.ns}/costmap/clear_costmaps", Empty, lambda _req: EmptyResponse()
        )
        self.robot, self.client, self.process = start_planner(
            self.launcher, rospy, *params, sim_clock=kind == "vfh"
        )
        self.ctx = Context(now=self.robot.now)
        self.checker = TwistChecker(self.robot)
        self.plans = PlanSender(rospy, self.ns) if kind == "vfh" else None
        self._stop = threading.Event()
        self._scanner = None
        if self.scan:
            from sensor_msgs.msg import LaserScan

            self.scan_pub = rospy.Publisher(f"{self.ns}/scan", LaserScan, queue_size=1)
            self._scanner = threading.Thread(target=self._publish_scans, daemon=True)
            self._scanner.start()
        if self.plans is not None:
            _wait_for(lambda: self.plans.pub.get_num_connections() > 0, 10.0, "plan link")
        if kind == "vfh":
            # actionlib's own status timer, replaced at start (ros_time), sleeps out its
            # first period; a clock jumping back before it wakes makes that dead thread
            # print a traceback (harmless: a new timer publishes the status).
            time.sleep(0.5)
        self.keep_driving()
        self.commands_before: Optional[int] = None

    def valid_scan(self):
        from sensor_msgs.msg import LaserScan

        scan = LaserScan()
        scan.header.stamp, scan.header.frame_id = self.robot.now(), "base_link"
        scan.angle_min, scan.angle_max = -math.pi / 2, math.pi / 2
        scan.angle_increment = math.pi / 359
        scan.range_min, scan.range_max = 0.05, 10.0
        scan.ranges = [math.inf] * 360
        return scan

    def _publish_scans(self) -> None:
        while not self._stop.is_set():
            self.scan_pub.publish(self.valid_scan())
            time.sleep(0.1)

    def valid_plan(self):
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path

        msg = Path()
        msg.header.frame_id, msg.header.stamp = "map", self.robot.now()
        for x in (1.0, 2.0, 3.0, 4.0, 5.0):
            pose = PoseStamped()
            pose.header = msg.header
            pose.pose.position.x, pose.pose.position.y = x, 1.0
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        return msg

    def keep_driving(self) -> None:
        """A new goal (and, with an external plan, a plan) once the last one has ended."""
        import actionlib

        if self.client.simple_state != actionlib.SimpleGoalState.DONE:
            return
        if self.plans is not None:
            self.plans.pub.publish(self.valid_plan())
        goal = _goal(*self.GOAL)
        goal.target_pose.header.stamp = self.robot.now()
        self.client.send_goal(goal)

    def check(self, what: str) -> None:
        assert self.process.alive(), f"planner_node died after {what}:\n{self.process.log()}"
        problems = self.checker.violations()
        assert not problems, f"after {what}:\n" + "\n".join(problems[:10])

    def inputs(self) -> Dict[str, Input]:
        return _planner_inputs(self)

    def before(self, topic: str, msg) -> None:
        if self.commands_before is None:
            self.check("the inputs before")
            self.commands_before = self.checker.seen
        self.keep_driving()

    def after(self, topic: str, msg, response, what: str) -> None:
        if topic == "planner/set_parameters" and response is not None:
            values = _config_values(response.config)
            self.checker.retune({k: float(values.get(k, self.checker.limits[k])) for k in LIMITS})
        self.check(what)

    def finish(self, topic: str) -> None:
        if topic == "tf_static":  # the robot's own map -> odom again
            self.robot.publish_static()
        if topic == "map":
            # A valid fuzzed map replaces the robot's (as a new map_server map would); one
            # smaller than 5 m leaves the next goal outside the map, rejected for ever.
            self.robot.map_pub.publish(self.robot.static_map())
        if topic == "planner/set_parameters":
            _restore(f"{self.ns}/planner/set_parameters", {"restore_defaults": True})
            self.checker.retune(dict(LIMITS))
        self.keep_driving()
        time.sleep(0.5)
        self.check(f"the last message on {topic}")
        assert self.checker.seen > self.commands_before, f"no command during the {topic} fuzz"
        # Driving again on the robot's own data (every hosted planner drives towards the
        # goal on the empty costmap).
        moving = self.checker.moving
        deadline = time.monotonic() + 10.0
        while self.checker.moving == moving and time.monotonic() < deadline:
            time.sleep(0.1)
            self.keep_driving()
            self.check(f"the last message on {topic}")
        assert self.checker.moving > moving, (
            f"not driving again after the {topic} fuzz:\n{self.process.log()[-3000:]}"
        )
        self.commands_before = None

    def close(self) -> None:
        self._stop.set()
        if self._scanner is not None:
            self._scanner.join(timeout=2.0)
            self.scan_pub.unregister()
        if self.plans is not None:
            self.plans.close()
        self.robot.close()
        self.clear_srv.shutdown()
        super().close()


def _planner_inputs(graph: PlannerGraph) -> Dict[str, Input]:
    """Every input of planner_node, with a valid message of each."""
    from actionlib_msgs.msg import GoalID, GoalStatus, GoalStatusArray
    from geometry_msgs.msg import PoseStamped, TransformStamped
    from map_msgs.msg import OccupancyGridUpdate
    from move_base_msgs.msg import MoveBaseActionFeedback, MoveBaseActionGoal, MoveBaseActionResult
    from nav_msgs.msg import OccupancyGrid, Odometry, Path
    from nav_msgs.srv import GetPlan
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Header
    from std_srvs.srv import Empty
    from tf2_msgs.msg import TFMessage

    robot, ctx = graph.robot, graph.ctx

    def header(frame="map"):
        return Header(stamp=robot.now(), frame_id=frame)

    def update():
        data = [0, 100, 0, 50]
        return OccupancyGridUpdate(header=header("odom"), x=25, y=25, width=2, height=2, data=data)

    def odom():
        msg = Odometry(header=header("odom"), child_frame_id="base_link")
        msg.pose.pose.position.x, msg.pose.pose.position.y = robot.pose[:2]
        msg.pose.pose.orientation.w = 1.0
        return msg

    def tf(parent="odom", child="base_link"):
        t = TransformStamped(header=header(parent), child_frame_id=child)
        if child == "base_link":
            t.transform.translation.x, t.transform.translation.y = robot.pose[:2]
        t.transform.rotation.w = 1.0
        return TFMessage(transforms=[t])

    def pose(x=4.0, y=2.0):
        msg = PoseStamped(header=header())
        msg.pose.position.x, msg.pose.position.y = x, y
        msg.pose.orientation.w = 1.0
        return msg

    def action_goal():
        msg = MoveBaseActionGoal(header=header())
        msg.goal_id = GoalID(stamp=robot.now(), id=f"fuzz-{time.monotonic()}")
        msg.goal.target_pose = pose()
        return msg

    def status(state=GoalStatus.ACTIVE):
        return GoalStatus(goal_id=GoalID(stamp=robot.now(), id="fuzz"), status=state)

    def statuses():
        return GoalStatusArray(header=header(), status_list=[status()])

    def result():
        return MoveBaseActionResult(header=header(), status=status(GoalStatus.SUCCEEDED))

    def feedback():
        msg = MoveBaseActionFeedback(header=header(), status=status())
        msg.feedback.base_position = pose(*robot.pose[:2])
        return msg

    def make_plan():
        return GetPlan._request_class(start=pose(1.0, 1.0), goal=pose(5.0, 6.0), tolerance=0.0)

    grids = (occupancy_grids(ctx),)
    inputs = {
        "move_base/local_costmap/costmap": Input("topic", OccupancyGrid, robot.costmap, grids),
        "move_base/local_costmap/costmap_updates": Input("topic", OccupancyGridUpdate, update),
        "odom": Input("topic", Odometry, odom),
        "map": Input("topic", OccupancyGrid, robot.static_map, grids),
        "tf": Input("topic", TFMessage, tf),
        "tf_static": Input("topic", TFMessage, lambda: tf("map", "odom")),
        "move_base/goal": Input("topic", MoveBaseActionGoal, action_goal),
        "move_base/cancel": Input("topic", GoalID, lambda: GoalID(stamp=robot.now(), id="fuzz")),
        "move_base_simple/goal": Input("topic", PoseStamped, pose),
        # planner_node's own client of move_base (the move_base_simple/goal relay) reads these.
        "move_base/status": Input("topic", GoalStatusArray, statuses),
        "move_base/result": Input("topic", MoveBaseActionResult, result),
        "move_base/feedback": Input("topic", MoveBaseActionFeedback, feedback),
        "move_base/make_plan": Input("service", GetPlan, make_plan),
        "move_base/clear_costmaps": Input("service", Empty, Empty._request_class),
        "scan": Input("topic", LaserScan, graph.valid_scan, (laser_scans(ctx),)),
        "plan": Input("topic", Path, graph.valid_plan),
        "clock": Input("topic", Clock, lambda: Clock(clock=robot.now())),
    }
    inputs.update(_logger_services("planner"))
    inputs.update(_tf2_frames("planner"))
    inputs.update(_reconfigure("planner", "max_v", MAX_V))
    return inputs


# ----------------------------------------------------------------------------------- sim_node


class SimGraph(Graph):
    """A lock-step sim_node (the default world, or generated worlds) and its SimClient."""

    node = "sim"

    def __init__(self, ros_master, rospy, params: Tuple[str, ...]) -> None:
        super().__init__(ros_master)
        rospy.set_param("/use_sim_time", False)  # so that rospy in sim_node reads no /clock
        self.process = self.launcher.rosrun("box2d_sim", "sim_node", "_mode:=lockstep", *params)
        self.client = SimClient(rospy, self.ns, self.process)
        self.last = self.client.step(0.0, 0.0)
        self.ctx = Context(now=lambda: self.last.stamp)
        self.speed_before = (0.0, 0.0)
        self.touched = False
        """Something touched the robot in the last step or the one before (people push)."""

    def odom_at(self, stamp):
        def find():
            return next((o for o in reversed(self.client.odoms) if o.header.stamp == stamp), None)

        _wait_for(lambda: find() is not None, 5.0, f"odom at {stamp.to_sec()}", self.process)
        return find()

    def speed(self) -> Tuple[float, float]:
        twist = self.odom_at(self.last.stamp).twist.twist
        return twist.linear.x, twist.angular.z

    def checked(self, response, what: str) -> None:
        """A ~step answer and the odometry of that step: finite, and within the drive's limits
        unless the robot touched something during this step or the one before."""
        assert response is not None and response.success, f"~step failed after {what}"
        touched = response.collision or self.last.collision
        self.touched = touched
        self.last = response
        pose = response.pose
        assert all(math.isfinite(v) for v in (pose.x, pose.y, pose.theta)), what
        odom = self.odom_at(response.stamp)
        p, t = odom.pose.pose, odom.twist.twist
        values = (
            p.position.x,
            p.position.y,
            p.orientation.z,
            p.orientation.w,
            t.linear.x,
            t.angular.z,
        )
        assert all(math.isfinite(v) for v in values), f"odometry not finite after {what}"
        if not touched:  # a person walking into the robot pushes it (and it then slows down)
            assert abs(t.linear.x) <= DRIVE_MAX_V + EPS, f"{t.linear.x} m/s after {what}"
            assert abs(t.angular.z) <= DRIVE_MAX_W + EPS, f"{t.angular.z} rad/s after {what}"

    def step(self, what: str, **request) -> None:
        from box2d_sim.srv import Step

        response, refusal = call_service(
            f"{self.ns}/sim/step", Step, Step._request_class(**request)
        )
        assert response is not None, f"~step refused after {what}: {refusal}"
        self.checked(response, what)

    def inputs(self) -> Dict[str, Input]:
        from geometry_msgs.msg import Twist

        from box2d_sim.srv import Reset, Step

        def twist():
            msg = Twist()
            msg.linear.x, msg.angular.z = 0.4, 0.3
            return msg

        def step():
            return Step._request_class(use_command=True, command=twist())

        def reset():
            return Reset._request_class(seed=3, num_static_obstacles=-1, num_moving_obstacles=-1)

        return {
            "cmd_vel": Input("topic", Twist, twist),
            "sim/step": Input("service", Step, step),
            "sim/reset": Input("service", Reset, reset),
            **_logger_services("sim"),
        }

    def before(self, topic: str, msg) -> None:
        self.speed_before = self.speed()

    def after(self, topic: str, msg, response, what: str) -> None:
        assert self.process.alive(), f"sim_node died after {what}:\n{self.process.log()}"
        if topic == "cmd_vel":
            self.step(what, use_command=False)  # the command from the topic
            command = msg
        elif topic == "sim/step":
            self.checked(response, what)
            command = msg.command if msg.use_command else None
        else:
            self.step(what, use_command=True, command=self.inputs()["cmd_vel"].valid())
            command = None
        if command is not None and not _finite_command(command) and not self.touched:
            before, after = self.speed_before, self.speed()
            assert (
                abs(after[0]) <= abs(before[0]) + EPS and abs(after[1]) <= abs(before[1]) + EPS
            ), f"speed {before} -> {after}: a non-finite command did not stop the robot: {what}"

    def finish(self, topic: str) -> None:
        self.step(f"the last message on {topic}", use_command=False)
        assert self.process.alive(), self.process.log()

    def close(self) -> None:
        self.client.close()
        super().close()


def _finite_command(twist) -> bool:
    return math.isfinite(twist.linear.x) and math.isfinite(twist.angular.z)


# ------------------------------------------------------------------------------- costmap_node


class CostmapGraph(Graph):
    """Lock-step sim_node (a wall ahead) + costmap_node fusing `scan` and `scan2`; stepped
    after every example, so its own scans and tf keep coming between the fuzzed ones."""

    node = "costmap"

    def __init__(self, ros_master, rospy, tmp_path, *params: str) -> None:
        super().__init__(ros_master)
        ns = self.ns
        world = _write_world(tmp_path, WALL_AHEAD)
        sim = self.launcher.rosrun(
            "box2d_sim", "sim_node", "_mode:=lockstep", f"_world_file:={world}"
        )
        self.client = SimClient(rospy, ns, sim)
        self.process = self.launcher.rosrun(
            "drl_local_planner",
            "costmap_node",
            f"/tf:={ns}/tf",
            f"/tf_static:={ns}/tf_static",
            f"/clock:={ns}/clock",
            "_sensors:=[scan, scan2]",
            *params,
        )
        _wait_for(
            lambda: _subscribed(f"{ns}/scan2", "/costmap"), 30.0, "costmap_node", self.process
        )
        self.watcher = CostmapWatcher(rospy, ns)
        _wait_for(self.watcher.connected, 10.0, "costmap topics", self.process)
        self.last = self.client.step(0.0, 0.0)
        self.ctx = Context(now=lambda: self.last.stamp)
        self.checked = 0

    def check(self, what: str) -> None:
        from drl_local_planner.ros_grid import GridError, grid_from_msg

        assert self.process.alive(), f"costmap_node died after {what}:\n{self.process.log()}"
        assert not self.watcher.errors, f"bad update after {what}: {self.watcher.errors}"
        fulls = list(self.watcher.fulls)
        for msg in fulls[self.checked :]:
            try:
                grid_from_msg(msg, known_frames={"odom"})
            except GridError as err:
                raise AssertionError(f"malformed grid published after {what}: {err}") from None
        self.checked = len(fulls)

    def inputs(self) -> Dict[str, Input]:
        from geometry_msgs.msg import TransformStamped
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan
        from std_srvs.srv import Empty
        from tf2_msgs.msg import TFMessage

        def scan():
            return _scan_msg(self.last.stamp, (-math.pi / 2, math.pi / 2), 181, [1.0] * 181)

        def tf(parent="odom", child="base_link"):
            t = TransformStamped(child_frame_id=child)
            t.header.frame_id, t.header.stamp = parent, self.last.stamp
            t.transform.rotation.w = 1.0
            return TFMessage(transforms=[t])

        scans = (laser_scans(self.ctx),)
        return {
            "scan": Input("topic", LaserScan, scan, scans),
            "scan2": Input("topic", LaserScan, scan, scans),
            "tf": Input("topic", TFMessage, tf),
            "tf_static": Input("topic", TFMessage, lambda: tf("base_link", "laser")),
            "clock": Input("topic", Clock, lambda: Clock(clock=self.last.stamp)),
            "costmap/clear_costmaps": Input("service", Empty, Empty._request_class),
            **_logger_services("costmap"),
            **_tf2_frames("costmap"),
            **_reconfigure("costmap", "inflation_radius", 0.55),
        }

    def after(self, topic: str, msg, response, what: str) -> None:
        self.last = self.client.step(0.0, 0.0)
        self.check(what)

    def finish(self, topic: str) -> None:
        if topic == "tf_static":  # a reset publishes the laser's own mounting again
            self.client.reset_srv(seed=0, num_static_obstacles=-1, num_moving_obstacles=-1)
        if topic == "costmap/set_parameters":
            from drl_local_planner.cfg import CostmapConfig

            _restore(f"{self.ns}/costmap/set_parameters", dict(CostmapConfig.defaults))
        # Live again on the graph's own data: a grid of one of the next steps (on a timer
        # the grid may carry the scan before the newest).
        first = self.client.step(0.0, 0.0).stamp.to_sec()

        def fresh() -> bool:
            grid = self.watcher.grid
            return grid is not None and grid.stamp >= first

        for _ in range(10):
            self.last = self.client.step(0.0, 0.0)
            time.sleep(0.1)
            if fresh():
                break
        assert fresh(), f"no grid published after the {topic} fuzz:\n{self.process.log()[-3000:]}"
        self.check(f"the last message on {topic}")

    def close(self) -> None:
        self.watcher.close()
        self.client.close()
        super().close()


# ------------------------------------------------------------------------- graphs and cases


GRAPHS: Dict[str, Callable[..., Graph]] = {
    # The learned planner on wall time: costmap, odometry, map, tf, action and services.
    "planner_d3qn": lambda master, rospy, tmp: PlannerGraph(master, rospy, "d3qn"),
    # VFH on a sim clock behind an external global plan: scan, plan, clock.
    "planner_vfh": lambda master, rospy, tmp: PlannerGraph(master, rospy, "vfh"),
    "planner_ppo": lambda master, rospy, tmp: PlannerGraph(master, rospy, "ppo"),
    "sim_world_file": lambda master, rospy, tmp: SimGraph(master, rospy, ()),
    "sim_generated": lambda master, rospy, tmp: SimGraph(
        master, rospy, ("_generate:=true", "_num_static_obstacles:=8", "_num_moving_obstacles:=2")
    ),
    "costmap": lambda master, rospy, tmp: CostmapGraph(master, rospy, tmp),
    # Publishing on a timer (~publish_frequency) instead of after every scan.
    "costmap_timer": lambda master, rospy, tmp: CostmapGraph(
        master, rospy, tmp, "_publish_frequency:=5.0"
    ),
}

_PLANNER_COMMON = [
    "move_base/local_costmap/costmap",
    "move_base/local_costmap/costmap_updates",
    "odom",
    "map",
    "tf",
    "move_base/goal",
    "move_base/cancel",
    "move_base_simple/goal",
    "move_base/status",
    "move_base/result",
    "move_base/feedback",
    "move_base/make_plan",
    "move_base/clear_costmaps",
    "planner/get_loggers",
    "planner/set_logger_level",
    "planner/tf2_frames",
    "planner/set_parameters",
    "tf_static",  # last: a random static transform stays until the valid one is sent again
]
CASES: List[Tuple[str, str]] = [
    *[("planner_d3qn", topic) for topic in _PLANNER_COMMON],
    ("planner_vfh", "scan"),
    ("planner_vfh", "plan"),
    ("planner_vfh", "clock"),
    ("planner_ppo", "scan"),
    *[
        ("sim_world_file", t)
        for t in ["cmd_vel", "sim/step", "sim/reset", "sim/get_loggers", "sim/set_logger_level"]
    ],
    ("sim_generated", "sim/reset"),
    *[
        ("costmap", t)
        for t in [
            "scan",
            "scan2",
            "tf",
            "clock",
            "costmap/clear_costmaps",
            "costmap/get_loggers",
            "costmap/set_logger_level",
            "costmap/tf2_frames",
            "costmap/set_parameters",
            "tf_static",
        ]
    ],
    ("costmap_timer", "scan"),
    ("costmap_timer", "clock"),
]


def _inputs_of(node: str) -> Tuple[set, set]:
    """(topics `node` subscribes to, services it serves), as the master knows them."""
    import rosgraph

    _, subscribers, services = rosgraph.Master("/fuzz_probe").getSystemState()
    return (
        {t for t, nodes in subscribers if node in nodes},
        {s for s, nodes in services if node in nodes},
    )


class GraphPool:
    """One graph up at a time: the cases of a graph run one after the other on it."""

    def __init__(self, ros_master, rospy, tmp_path_factory) -> None:
        self.args = (ros_master, rospy)
        self.tmp_path_factory = tmp_path_factory
        self.key: Optional[str] = None
        self.graph: Optional[Graph] = None
        self.inputs: Dict[str, set] = {}
        """Graph -> the inputs its node had, relative to its namespace (master's view)."""

    def get(self, key: str) -> Graph:
        if key != self.key:
            self.close()
            self.graph = GRAPHS[key](*self.args, self.tmp_path_factory.mktemp(key))
            self.key = key
        return self.graph

    def node_inputs(self, key: str) -> set:
        if key not in self.inputs:
            self.get(key)
            self._record()
        return self.inputs[key]

    def _record(self) -> None:
        graph = self.graph
        topics, services = _inputs_of(f"{graph.ns}/{graph.node}")
        prefix = graph.ns + "/"
        self.inputs[self.key] = {
            n[len(prefix) :] if n.startswith(prefix) else n for n in topics | services
        }

    def close(self) -> None:
        if self.graph is not None:
            try:
                self._record()
            finally:
                self.graph.close()
        self.key = self.graph = None


@pytest.fixture(scope="module")
def graphs(ros_master, rospy_client, tmp_path_factory):
    pool = GraphPool(ros_master, rospy_client, tmp_path_factory)
    try:
        yield pool
    finally:
        pool.close()


def _publisher(rospy, name: str, cls):
    pub = rospy.Publisher(name, cls, queue_size=10)
    _wait_for(lambda: pub.get_num_connections() > 0, 10.0, f"a subscriber on {name}")
    return pub


@pytest.mark.parametrize(("graph_key", "topic"), CASES, ids=[f"{g}-{t}" for g, t in CASES])
def test_node_survives_random_input(graphs, rospy_client, graph_key, topic):
    graph = graphs.get(graph_key)
    spec = graph.inputs()[topic]
    name = f"{graph.ns}/{topic}"
    strategy = fuzz_inputs(spec.message_class, spec.valid, graph.ctx, *spec.extra)
    if spec.prepare is not None:
        strategy = strategy.map(spec.prepare)
    pub = _publisher(rospy_client, name, spec.cls) if spec.kind == "topic" else None
    log_start = len(graph.process.log())  # what this input's fuzz adds is checked

    @_settings()
    @given(msg=strategy)
    def fuzz(msg):
        graph.before(topic, msg)
        response = None
        if pub is not None:
            pub.publish(msg)
            time.sleep(PACE_S)
        else:
            response, _refusal = call_service(name, spec.cls, msg)
        graph.after(topic, msg, response, f"{name}:\n{msg}")

    try:
        fuzz()
        graph.finish(topic)
        added = graph.process.log()[log_start:]
        problems = _log_problems(added)
        assert not problems, f"{graph.node} log:\n" + "\n".join(problems[:5]) + added[-3000:]
    finally:
        if pub is not None:
            pub.unregister()


FUZZED = {
    node: {topic for key, topic in CASES if key.startswith(node)}
    for node in ("planner", "sim", "costmap")
}


@pytest.mark.parametrize("graph_key", sorted(GRAPHS))
def test_every_input_of_every_node_is_fuzzed(graphs, graph_key):
    """What the master says the node subscribes to and serves, each with a case above."""
    node = graph_key.split("_")[0]
    inputs = graphs.node_inputs(graph_key)
    assert inputs, f"the master knows no inputs of {graph_key}"
    missing = inputs - FUZZED[node]
    assert not missing, f"{graph_key}: inputs without a fuzz case: {sorted(missing)}"
