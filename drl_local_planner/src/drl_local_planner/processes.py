"""Child processes in their own process groups, stopped group-wide so nothing outlives us.

The one process manager of the project: the roslaunch-free bringup starts the master, the
nodes and the bag recorder with it, the ROS training env its lock-step worlds, and the tests
their private rosmaster and nodes (tests/rosgraph_harness.py). Every child gets its own
session (process group): a terminal's Ctrl-C reaches only the parent, which then stops the
children in the order it chooses, and stopping a group also takes down whatever a child
forked (`rosbag record` runs the recorder binary as a grandchild).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import time
import xmlrpc.client
from pathlib import Path
from typing import Dict, List, Optional

from box2d_sim.master_watch import TimeoutTransport

__all__ = [
    "ManagedProcess",
    "ProcessGroup",
    "free_port",
    "group_members",
    "master_is_up",
    "wait_for_master",
]

_PR_SET_PDEATHSIG = 1


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def master_is_up(uri: str, timeout: float = 1.0) -> bool:
    """True when a ROS master answers getPid at `uri` within `timeout` seconds."""
    proxy = xmlrpc.client.ServerProxy(uri, transport=TimeoutTransport(timeout))
    try:
        code, _, _ = proxy.getPid("/master_probe")
    except (OSError, xmlrpc.client.Error):
        return False
    return code == 1


def _die_with_parent() -> None:
    # Runs in the child between fork and exec. If the parent is SIGKILLed (no chance to clean
    # up), the kernel sends SIGTERM to the child instead of leaving an orphan. Linux only.
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def group_members(pgid: int) -> List[int]:
    """Live (non-zombie) processes of process group `pgid`."""
    proc = Path("/proc")
    if not proc.is_dir():  # not Linux: ask the kernel whether anything is left at all
        try:
            os.killpg(pgid, 0)
        except (ProcessLookupError, PermissionError):
            return []
        return [pgid]
    members = []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # After the command name: state, ppid, pgrp.
        if len(fields) > 2 and fields[0] != "Z" and fields[2] == str(pgid):
            members.append(int(entry.name))
    return members


class ManagedProcess:
    """One child in its own process group; stdout and stderr go to `log_path`."""

    def __init__(self, name: str, args: List[str], env: Dict[str, str], log_path: Path) -> None:
        self.name = name
        self.args = list(args)
        self.log_path = log_path
        self._stopped = False
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        try:
            self.popen = subprocess.Popen(
                self.args,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=_die_with_parent,
            )
        except OSError:
            self._log.close()
            raise

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def returncode(self) -> Optional[int]:
        return self.popen.poll()

    def log(self) -> str:
        """Everything the process wrote to stdout and stderr so far."""
        with contextlib.suppress(ValueError):  # closed: stop() flushed it already
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, lines: int = 20) -> str:
        return "\n".join(self.log().splitlines()[-lines:])

    def stop(self, timeout: float = 10.0) -> Optional[int]:
        """SIGINT to the group, wait up to `timeout` for all of it, then SIGKILL leftovers.

        A second call only returns the exit code: once the group is gone its id may belong
        to a new process group, which must not be signalled.
        """
        if self._stopped:
            return self.popen.returncode
        deadline = time.monotonic() + timeout
        if self.alive() or group_members(self.popen.pid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.popen.pid, signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=timeout)
            # The leader may exit before its children are done: `rosbag record`'s wrapper
            # dies on SIGINT while the recorder it started is still closing the bag.
            while group_members(self.popen.pid) and time.monotonic() < deadline:
                time.sleep(0.05)
        # The leader may be gone while a child it forked still runs in the group.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=timeout)
        # SIGKILL takes effect asynchronously: a grandchild may still show for a moment.
        killed_by = time.monotonic() + 1.0
        while group_members(self.popen.pid) and time.monotonic() < killed_by:
            time.sleep(0.01)
        with contextlib.suppress(ValueError, OSError):
            self._log.close()
        # Only now: a stop cut short (Ctrl-C while waiting) must be able to run again.
        self._stopped = True
        return self.popen.returncode


class ProcessGroup:
    """The processes of one run, stopped in reverse start order."""

    def __init__(self, log_dir: Path, env: Dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.processes: List[ManagedProcess] = []

    def start(
        self, name: str, args: List[str], env: Optional[Dict[str, str]] = None
    ) -> ManagedProcess:
        process = ManagedProcess(name, args, env or self.env, self.log_dir / f"{name}.log")
        self.processes.append(process)
        return process

    def dead(self) -> List[ManagedProcess]:
        return [p for p in self.processes if not p.alive()]

    def stop_all(self, timeout: float = 10.0) -> Dict[str, Optional[int]]:
        codes: Dict[str, Optional[int]] = {}
        while self.processes:
            process = self.processes.pop()
            codes[process.name] = process.stop(timeout)
        return codes


def wait_for_master(uri: str, process: Optional[ManagedProcess], timeout: float) -> None:
    """Block until the master at `uri` answers; RuntimeError naming why it did not."""
    deadline = time.monotonic() + timeout
    while not master_is_up(uri, timeout=0.5):
        if process is not None and not process.alive():
            raise RuntimeError(f"rosmaster exited ({process.returncode()}):\n{process.log_tail()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"no ROS master answered at {uri} within {timeout:.0f} s")
        time.sleep(0.05)
