"""Simulator benchmarks (issue targets in brackets); numbers are printed, never asserted.

- in-process `Simulation.step()` of one 0.2 s control period with the scan  [>= 2,000/s]
- ROS round trip: `~step` (command inside) + scan and odom received back     [>= 300/s]
- several worlds: N lock-step nodes in namespaces, one client thread each
- free run at real_time_factor 1.0: sim time vs wall time                     [within 2 %]

World for all: 10 x 10 m arena, 20 static + 5 moving obstacles, 360-beam 180-degree lidar.
"""

from __future__ import annotations

import statistics
import threading
import time
from typing import Dict, List

from box2d_sim.simulation import Simulation, SimulationConfig
from tests.rosgraph_harness import RosGraph

SCENARIO = dict(
    generate=True,
    arena_size=10.0,
    num_static_obstacles=20,
    num_moving_obstacles=5,
    lidar_beams=360,
)
ROS_PARAMS = [f"_{key}:={str(value).lower()}" for key, value in SCENARIO.items()]


def bench_core_step(steps: int = 4000) -> Dict[str, float]:
    sim = Simulation(SimulationConfig(**SCENARIO))
    sim.reset(seed=0)
    for _ in range(50):  # warm-up
        sim.command(0.5, 0.3)
        sim.step()
    scans = 0
    start = time.perf_counter()
    for k in range(steps):
        if k % 100 == 0:
            sim.reset(seed=k)
        sim.command(0.5, 0.3 if (k // 20) % 2 else -0.3)
        report = sim.step()
        scans += len(sim.laser_readings(report))
    elapsed = time.perf_counter() - start
    return {"steps_per_s": steps / elapsed, "ms_per_step": 1e3 * elapsed / steps, "scans": scans}


class _StepClient:
    """One lock-step world: persistent ~step proxy, waits for its scan and odom each step."""

    def __init__(self, rospy, namespace: str) -> None:
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import LaserScan

        from box2d_sim.srv import Reset, Step

        rospy.wait_for_service(f"{namespace}/sim/step", timeout=60.0)
        self.step = rospy.ServiceProxy(f"{namespace}/sim/step", Step, persistent=True)
        self.reset = rospy.ServiceProxy(f"{namespace}/sim/reset", Reset, persistent=True)
        self._cond = threading.Condition()
        self._latest = {"scan": None, "odom": None}
        buff = 2**24
        self._subs = [
            rospy.Subscriber(
                f"{namespace}/scan",
                LaserScan,
                self._on("scan"),
                queue_size=1,
                buff_size=buff,
                tcp_nodelay=True,
            ),
            rospy.Subscriber(
                f"{namespace}/odom",
                Odometry,
                self._on("odom"),
                queue_size=1,
                buff_size=buff,
                tcp_nodelay=True,
            ),
        ]
        while not all(s.get_num_connections() for s in self._subs):
            time.sleep(0.05)

    def _on(self, key: str):
        def callback(msg):
            with self._cond:
                self._latest[key] = msg.header.stamp
                self._cond.notify_all()

        return callback

    def round_trip(self, v: float, w: float, twist_cls) -> None:
        twist = twist_cls()
        twist.linear.x, twist.angular.z = v, w
        answer = self.step(use_command=True, command=twist)
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    self._latest["scan"] == answer.stamp and self._latest["odom"] == answer.stamp
                ),
                timeout=5.0,
            )
        if not ok:
            raise RuntimeError("scan/odom of a step never arrived")

    def close(self) -> None:
        for sub in self._subs:
            sub.unregister()
        self.step.close()
        self.reset.close()


def bench_ros(graph: RosGraph, rospy, worlds: int, steps: int) -> Dict[str, float]:
    from geometry_msgs.msg import Twist

    namespaces = [f"/bench{worlds}_w{i}" for i in range(worlds)]
    for ns in namespaces:
        graph.rosrun("box2d_sim", "sim_node", "_mode:=lockstep", *ROS_PARAMS, namespace=ns)
    clients = [_StepClient(rospy, ns) for ns in namespaces]
    for i, client in enumerate(clients):
        client.reset(seed=i, num_static_obstacles=-1, num_moving_obstacles=-1)
        for _ in range(20):
            client.round_trip(0.3, 0.1, Twist)
    latencies: List[List[float]] = [[] for _ in clients]

    def drive(index: int) -> None:
        client = clients[index]
        for k in range(steps):
            t0 = time.perf_counter()
            client.round_trip(0.5, 0.3 if (k // 20) % 2 else -0.3, Twist)
            latencies[index].append(time.perf_counter() - t0)

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(worlds)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - start
    for client in clients:
        client.close()
    flat = sorted(x for per in latencies for x in per)
    return {
        "worlds": worlds,
        "total_steps_per_s": worlds * steps / elapsed,
        "per_world_steps_per_s": steps / elapsed,
        "p50_ms": 1e3 * statistics.median(flat),
        "p99_ms": 1e3 * flat[int(0.99 * (len(flat) - 1))],
    }


def bench_free_run(graph: RosGraph, rospy, seconds: float = 20.0) -> Dict[str, float]:
    from rosgraph_msgs.msg import Clock

    ns = "/bench_free"
    samples: List = []
    graph.rosrun("box2d_sim", "sim_node", "_real_time_factor:=1.0", *ROS_PARAMS, namespace=ns)
    sub = rospy.Subscriber(
        f"{ns}/clock", Clock, lambda m: samples.append((time.monotonic(), m.clock.to_sec()))
    )
    while len(samples) < 5:
        time.sleep(0.05)
    time.sleep(seconds)
    sub.unregister()
    (w0, s0), (w1, s1) = samples[2], samples[-1]
    return {
        "wall_s": w1 - w0,
        "sim_s": s1 - s0,
        "sim_over_wall": (s1 - s0) / (w1 - w0),
        "error_percent": 100.0 * abs((s1 - s0) - (w1 - w0)) / (w1 - w0),
    }


def run(graph: RosGraph, rospy) -> Dict[str, Dict[str, float]]:
    results = {"core_step": bench_core_step()}
    print_result("sim core: Simulation.step(0.2 s) + 360-beam scan", results["core_step"])
    for worlds in (1, 2):
        key = f"ros_round_trip_{worlds}_worlds"
        results[key] = bench_ros(graph, rospy, worlds, steps=1500)
        print_result(f"sim ROS round trip, {worlds} lock-step node(s)", results[key])
    results["free_run"] = bench_free_run(graph, rospy)
    print_result("sim free run at real_time_factor 1.0", results["free_run"])
    return results


def print_result(title: str, values: Dict[str, float]) -> None:
    parts = [f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()]
    print(f"{title}: " + ", ".join(parts), flush=True)
