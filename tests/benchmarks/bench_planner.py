"""Navigation-stack benchmarks (issue targets in brackets); printed, never asserted.

- costmap core, 360-beam scan in -> inflated 6 x 6 m grid at 0.1 m out   [p50 <= 2 ms]
- global plan on a 20 x 20 m map at 0.05 m                                 [<= 100 ms]
- planner_node compute per control cycle through ROS (inputs in hand -> cmd_vel published),
  torch and numpy backends, with the age of the costmap each command used. The node times
  each cycle itself, from taking the latest costmap and odometry through the tf lookups,
  `decide()` and the cmd_vel publish() call, and sends it on ~cycle_stats after cmd_vel
  [torch p50 <= 3 ms, p99 <= 10 ms; numpy p50 <= 10 ms; costmap age p99 < 0.2 s]
"""

from __future__ import annotations

import statistics
import time
from typing import Dict, List

import numpy as np

from tests.rosgraph_harness import RosGraph


def _percentiles(values: List[float]) -> Dict[str, float]:
    ordered = sorted(values)
    return {
        "n": len(ordered),
        "p50": statistics.median(ordered),
        "p99": ordered[int(0.99 * (len(ordered) - 1))],
        "max": ordered[-1],
    }


def bench_costmap_core(cycles: int = 1000) -> Dict[str, float]:
    from box2d_sim.simulation import Simulation, SimulationConfig
    from drl_local_planner.costmap import LocalCostmap, ScanInput

    sim = Simulation(
        SimulationConfig(
            generate=True, num_static_obstacles=20, num_moving_obstacles=5, lidar_beams=360
        )
    )
    costmap = LocalCostmap()
    times = []
    for k in range(cycles):
        if k % 200 == 0:
            sim.reset(seed=k)
        sim.command(0.5, 0.4 if (k // 25) % 2 else -0.4)
        report = sim.step()
        for scan in sim.laser_readings(report):
            t0 = time.perf_counter()
            x, y, _ = scan.laser_pose
            costmap.update_origin(x, y)
            costmap.mark_and_clear(
                ScanInput(
                    scan.angle_min,
                    scan.angle_increment,
                    scan.range_min,
                    scan.range_max,
                    scan.ranges,
                ),
                scan.laser_pose,
            )
            costmap.compute_costs()
            times.append(1e3 * (time.perf_counter() - t0))
    return {f"{k}_ms" if k != "n" else k: v for k, v in _percentiles(times).items()}


def bench_global_plan(repeats: int = 5) -> Dict[str, float]:
    from drl_local_planner.global_planner import path_length, plan_path

    rng = np.random.default_rng(0)
    res, cells = 0.05, 400
    times, lengths = [], []
    for _ in range(repeats):
        grid = np.zeros((cells, cells), dtype=np.int8)
        for _ in range(60):  # random boxes, 0.3-1.5 m
            r, c = rng.integers(0, cells - 30, 2)
            h, w = rng.integers(6, 30, 2)
            grid[r : r + h, c : c + w] = 100
        grid[:30, :30] = 0
        grid[-30:, -30:] = 0
        t0 = time.perf_counter()
        path = plan_path(grid, res, (0.0, 0.0), (0.5, 0.5), (19.5, 19.5), 0.2)
        times.append(1e3 * (time.perf_counter() - t0))
        lengths.append(path_length(path))
    return {
        "median_ms": statistics.median(times),
        "max_ms": max(times),
        "median_path_m": statistics.median(lengths),
    }


def bench_planner_cycle(graph: RosGraph, rospy, backend: str, seconds: float = 20.0):
    import actionlib
    from move_base_msgs.msg import MoveBaseAction, MoveBaseGoal
    from std_msgs.msg import Float64MultiArray

    ns = f"/bench_planner_{backend}"
    # Nodes read /use_sim_time when they start: set it before any of them runs.
    rospy.set_param("/use_sim_time", True)
    remap = [f"/tf:={ns}/tf", f"/tf_static:={ns}/tf_static", f"/clock:={ns}/clock"]
    graph.rosrun("box2d_sim", "sim_node", "_real_time_factor:=1.0", namespace=ns)
    graph.rosrun("drl_local_planner", "costmap_node", *remap, namespace=ns)
    graph.rosrun(
        "drl_local_planner",
        "planner_node",
        *remap,
        f"_backend:={backend}",
        "_controller_patience:=1000",
        namespace=ns,
    )
    stats: List[List[float]] = []
    sub = rospy.Subscriber(
        f"{ns}/planner/cycle_stats",
        Float64MultiArray,
        lambda m: stats.append(list(m.data)),
        queue_size=100,
    )
    client = actionlib.SimpleActionClient(f"{ns}/move_base", MoveBaseAction)
    if not client.wait_for_server(rospy.Duration(60.0)):
        raise RuntimeError("planner_node did not come up")
    goal = MoveBaseGoal()
    goal.target_pose.header.frame_id = "map"
    goal.target_pose.pose.position.x, goal.target_pose.pose.position.y = 8.0, 8.0
    goal.target_pose.pose.orientation.w = 1.0
    client.send_goal(goal)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if client.get_state() not in (0, 1):  # not PENDING/ACTIVE: it ended, send it again
            client.send_goal(goal)
        time.sleep(0.5)
    client.cancel_all_goals()
    sub.unregister()
    if not stats:
        raise RuntimeError("no cycle statistics received")
    compute = _percentiles([s[0] for s in stats])
    age = _percentiles([s[1] for s in stats])
    return {
        "cycles": compute["n"],
        "compute_p50_ms": compute["p50"],
        "compute_p99_ms": compute["p99"],
        "compute_max_ms": compute["max"],
        "costmap_age_p50_s": age["p50"],
        "costmap_age_p99_s": age["p99"],
        "rate_hz": compute["n"] / seconds,
    }


def bench_costmap_node(graph: RosGraph, rospy, steps: int = 300) -> Dict[str, float]:
    """Scan in -> grid out through ROS: arrival of a step's costmap (or update) minus
    arrival of the scan with the same stamp, both seen by this client."""
    from geometry_msgs.msg import Twist
    from map_msgs.msg import OccupancyGridUpdate
    from nav_msgs.msg import OccupancyGrid
    from sensor_msgs.msg import LaserScan

    from box2d_sim.srv import Step

    ns = "/bench_costmap"
    remap = [f"/tf:={ns}/tf", f"/tf_static:={ns}/tf_static", f"/clock:={ns}/clock"]
    graph.rosrun(
        "box2d_sim",
        "sim_node",
        "_mode:=lockstep",
        "_generate:=true",
        "_num_static_obstacles:=20",
        "_num_moving_obstacles:=5",
        namespace=ns,
    )
    graph.rosrun("drl_local_planner", "costmap_node", *remap, namespace=ns)
    scans: Dict[int, float] = {}
    grids: Dict[int, float] = {}

    def keep(store):
        return lambda m: store.setdefault(m.header.stamp.to_nsec(), time.perf_counter())

    big = 2**24
    subs = [
        rospy.Subscriber(
            f"{ns}/scan", LaserScan, keep(scans), queue_size=10, buff_size=big, tcp_nodelay=True
        ),
        rospy.Subscriber(
            f"{ns}/move_base/local_costmap/costmap",
            OccupancyGrid,
            keep(grids),
            queue_size=10,
            buff_size=big,
            tcp_nodelay=True,
        ),
        rospy.Subscriber(
            f"{ns}/move_base/local_costmap/costmap_updates",
            OccupancyGridUpdate,
            keep(grids),
            queue_size=10,
            buff_size=big,
            tcp_nodelay=True,
        ),
    ]
    rospy.wait_for_service(f"{ns}/sim/step", timeout=60.0)
    step = rospy.ServiceProxy(f"{ns}/sim/step", Step, persistent=True)
    while not all(sub.get_num_connections() for sub in subs):
        time.sleep(0.05)
    twist = Twist()
    for k in range(steps):
        twist.linear.x, twist.angular.z = 0.5, 0.4 if (k // 25) % 2 else -0.4
        stamp = step(use_command=True, command=twist).stamp.to_nsec()
        deadline = time.monotonic() + 5.0
        while stamp not in grids and time.monotonic() < deadline:
            time.sleep(0.0002)
    step.close()
    for sub in subs:
        sub.unregister()
    latency = [1e3 * (grids[t] - scans[t]) for t in scans if t in grids]
    return {f"{k}_ms" if k != "n" else k: v for k, v in _percentiles(latency).items()}


def run(graph: RosGraph, rospy) -> Dict[str, Dict[str, float]]:
    from tests.benchmarks.bench_sim import print_result

    results = {"costmap_core": bench_costmap_core()}
    print_result("costmap core: 360-beam scan -> 6 x 6 m inflated grid", results["costmap_core"])
    results["costmap_node"] = bench_costmap_node(graph, rospy)
    print_result("costmap_node through ROS: scan in -> grid out", results["costmap_node"])
    results["global_plan"] = bench_global_plan()
    print_result("global plan, 20 x 20 m map at 0.05 m", results["global_plan"])
    for backend in ("torch", "numpy"):
        key = f"planner_cycle_{backend}"
        results[key] = bench_planner_cycle(graph, rospy, backend)
        print_result(f"planner_node cycle through ROS ({backend})", results[key])
    return results
