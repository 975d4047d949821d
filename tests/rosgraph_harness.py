"""A private ROS 1 graph (master + nodes) for integration tests and benchmarks.

Processes are drl_local_planner.processes' (the project's one child-process manager): each in
its own session (process group), so teardown takes the whole tree down, children a node
forks included, and nothing outlives the test run.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Optional

from drl_local_planner.processes import ManagedProcess, ProcessGroup, free_port, wait_for_master

__all__ = ["REPO_ROOT", "RosGraph"]

REPO_ROOT = Path(__file__).resolve().parents[1]


class RosGraph:
    """A private rosmaster on a free port plus the nodes a test starts on it."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}/"
        self.env = dict(os.environ)
        self.env.update(
            ROS_MASTER_URI=self.uri,
            ROS_IP="127.0.0.1",
            ROS_LOG_DIR=str(log_dir / "ros_logs"),
            ROS_HOME=str(log_dir / "ros_home"),
            PYTHONUNBUFFERED="1",
        )
        self.env.pop("ROS_HOSTNAME", None)
        self.group = ProcessGroup(log_dir, self.env)
        self.master: Optional[ManagedProcess] = None

    def start_master(self, timeout: float = 20.0) -> None:
        self.master = self._spawn(["rosmaster", "--core", "-p", str(self.port)], "rosmaster")
        wait_for_master(self.uri, self.master, timeout)

    def _spawn(
        self, args: List[str], name: str, env: Optional[Dict[str, str]] = None
    ) -> ManagedProcess:
        # A session starts the same node many times: numbered logs, so none is overwritten.
        return self.group.start(f"{name}-{len(self.group.processes)}", args, env)

    def rosrun(
        self, package: str, executable: str, *args: str, namespace: str = "", name: str = ""
    ) -> ManagedProcess:
        """Start a node exactly as a user would: `rosrun PACKAGE EXECUTABLE args`."""
        env = dict(self.env)
        if namespace:
            env["ROS_NAMESPACE"] = namespace
        return self._spawn(
            ["rosrun", package, executable, *args], name or executable.replace("/", "_"), env
        )

    def stop_all(self) -> None:
        # Reverse start order: the nodes first, the master (started first) last.
        self.group.stop_all()
