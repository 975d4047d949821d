"""Shared fixtures: a real rosmaster on a free port and node launchers that leave nothing behind."""

from __future__ import annotations

import os
import shutil
import uuid
from typing import Iterator

import pytest

from tests.rosgraph_harness import RosGraph


def _ros_available() -> bool:
    return shutil.which("rosmaster") is not None and shutil.which("rosrun") is not None


@pytest.fixture(scope="session")
def ros_master(tmp_path_factory) -> Iterator[RosGraph]:
    """One rosmaster for the session; ROS_MASTER_URI of this process points at it."""
    if not _ros_available():
        pytest.fail("rosmaster/rosrun not found: run `make setup` (installs Debian's ROS 1)")
    graph = RosGraph(tmp_path_factory.mktemp("rosgraph"))
    saved = {key: os.environ.get(key) for key in ("ROS_MASTER_URI", "ROS_IP", "ROS_LOG_DIR")}
    try:
        graph.start_master()
        os.environ.update(
            ROS_MASTER_URI=graph.uri, ROS_IP="127.0.0.1", ROS_LOG_DIR=graph.env["ROS_LOG_DIR"]
        )
        yield graph
    finally:
        graph.stop_all()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture(scope="session")
def rospy_client(ros_master: RosGraph):
    """This test process as a rospy node (rospy allows one init per process)."""
    import rospy

    rospy.init_node("pytest_client", anonymous=True, disable_signals=True)
    yield rospy
    rospy.signal_shutdown("test session over")


class NodeLauncher:
    """Starts nodes for one test in a fresh namespace; stops them when the test ends."""

    def __init__(self, graph: RosGraph) -> None:
        self.graph = graph
        self.namespace = "/t" + uuid.uuid4().hex[:8]
        self._started = []

    def rosrun(self, package: str, executable: str, *args: str, namespace: str = ""):
        process = self.graph.rosrun(
            package, executable, *args, namespace=namespace or self.namespace
        )
        self._started.append(process)
        return process

    def stop_all(self) -> None:
        for process in reversed(self._started):
            process.stop()


@pytest.fixture
def ros_nodes(ros_master: RosGraph) -> Iterator[NodeLauncher]:
    launcher = NodeLauncher(ros_master)
    try:
        yield launcher
    finally:
        launcher.stop_all()
