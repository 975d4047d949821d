"""Start and stop real ROS 1 processes (master, nodes) for integration tests and benchmarks.

Every process is started in its own session (process group) so that teardown can kill the
whole tree, including children a node might spawn, and nothing outlives the test run.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
import xmlrpc.client
from pathlib import Path
from typing import Dict, List, Optional

REPO_ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def master_is_up(uri: str) -> bool:
    try:
        code, _, _ = xmlrpc.client.ServerProxy(uri).getPid("/probe")
    except OSError:
        return False
    return code == 1


class ManagedProcess:
    """A child process in its own process group, killed with its children on stop()."""

    def __init__(self, args: List[str], env: Dict[str, str], log_path: Path) -> None:
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            args, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 5.0) -> Optional[int]:
        if self.alive():
            try:
                os.killpg(self.popen.pid, sig)
                self.popen.wait(timeout=timeout)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
        # Whatever is left of the group (the node or a child it forked) gets SIGKILL.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.popen.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=timeout)
        self._log.close()
        return self.popen.returncode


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
        self.processes: List[ManagedProcess] = []
        self.master: Optional[ManagedProcess] = None

    def start_master(self, timeout: float = 20.0) -> None:
        self.master = self._spawn(["rosmaster", "--core", "-p", str(self.port)], "rosmaster")
        deadline = time.monotonic() + timeout
        while not master_is_up(self.uri):
            if not self.master.alive():
                raise RuntimeError(f"rosmaster exited:\n{self.master.log()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"rosmaster did not come up on {self.uri}")
            time.sleep(0.05)

    def _spawn(self, args: List[str], name: str, env: Optional[Dict[str, str]] = None):
        log_path = self.log_dir / f"{name}-{len(self.processes)}.log"
        process = ManagedProcess(args, env or self.env, log_path)
        self.processes.append(process)
        return process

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
        # Nodes first (reverse start order), the master last.
        for process in reversed(self.processes):
            if process is not self.master:
                process.stop()
        if self.master is not None:
            self.master.stop()
