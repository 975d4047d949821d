"""The one child-process manager (drl_local_planner.processes), without ROS."""

from __future__ import annotations

import socket
import sys
import threading
import time
import xmlrpc.server

import pytest

from drl_local_planner.processes import (
    ManagedProcess,
    ProcessGroup,
    group_members,
    master_is_up,
    wait_for_master,
)

# A parent that forks a child which keeps running after the parent has exited, the way
# `rosbag record`'s wrapper leaves the recorder behind; this child even ignores SIGINT.
LEAVES_A_GRANDCHILD = """
import os, signal, subprocess, sys, time
stubborn = (
    "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "print('ignoring SIGINT', flush=True); time.sleep(60)"
)
subprocess.Popen([sys.executable, "-c", stubborn])
print("started", flush=True)
signal.signal(signal.SIGINT, lambda *_: sys.exit(3))
time.sleep(60)
"""


def _wait(predicate, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


def test_stop_takes_down_the_whole_group_and_keeps_the_log(tmp_path):
    process = ManagedProcess(
        "parent", [sys.executable, "-c", LEAVES_A_GRANDCHILD], {}, tmp_path / "parent.log"
    )
    _wait(lambda: "started" in process.log() and "ignoring SIGINT" in process.log())
    assert len(group_members(process.pid)) == 2
    started = time.monotonic()
    assert process.stop(timeout=1.0) == 3  # SIGINT first: the parent's own handler ran
    # The grandchild outlived the SIGINT and was killed once the timeout was up.
    assert group_members(process.pid) == []
    assert 1.0 <= time.monotonic() - started < 5.0
    assert sorted(process.log_tail(2).splitlines()) == ["ignoring SIGINT", "started"]
    # Once stopped, the group id may be reused by someone else: stop() signals nothing more.
    assert process.stop() == 3


def test_group_stops_in_reverse_start_order(tmp_path):
    group = ProcessGroup(tmp_path, {})
    order_file = tmp_path / "order.txt"
    script = (
        "import signal, sys, time\n"
        "def bye(*_):\n"
        f"    open({str(order_file)!r}, 'a').write(sys.argv[1] + '\\n'); sys.exit(0)\n"
        "signal.signal(signal.SIGINT, bye)\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"
    )
    first = group.start("first", [sys.executable, "-c", script, "first"])
    second = group.start("second", [sys.executable, "-c", script, "second"])
    _wait(lambda: "up" in first.log() and "up" in second.log())
    assert group.dead() == []
    assert group.stop_all(timeout=5.0) == {"second": 0, "first": 0}
    assert order_file.read_text().split() == ["second", "first"]
    assert sorted(p.name for p in tmp_path.glob("*.log")) == ["first.log", "second.log"]


class _FakeMaster:
    """An XML-RPC server that answers getPid like a rosmaster does."""

    def __init__(self) -> None:
        self.server = xmlrpc.server.SimpleXMLRPCServer(("127.0.0.1", 0), logRequests=False)
        self.server.register_function(lambda caller: [1, "", 4242], "getPid")
        self.uri = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_master_is_up_answers_and_times_out_without_touching_the_default_timeout():
    master = _FakeMaster()
    try:
        assert master_is_up(master.uri)
        wait_for_master(master.uri, None, timeout=2.0)
    finally:
        master.close()
    # A port that accepts connections but never answers: the probe gives up on its own.
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(1)
    # Whatever the process-wide default is (other code in this process may have set one),
    # the probe leaves it as it found it: rospy's sockets are not affected.
    default = socket.getdefaulttimeout()
    try:
        started = time.monotonic()
        assert not master_is_up(f"http://127.0.0.1:{silent.getsockname()[1]}/", timeout=0.3)
        assert time.monotonic() - started < 2.0
        assert socket.getdefaulttimeout() == default
    finally:
        silent.close()


def test_wait_for_master_names_a_master_that_exited(tmp_path):
    dead = ManagedProcess(
        "rosmaster",
        [sys.executable, "-c", "print('port taken'); raise SystemExit(1)"],
        {},
        tmp_path / "m.log",
    )
    with pytest.raises(RuntimeError, match=r"rosmaster exited \(1\):\nport taken"):
        wait_for_master("http://127.0.0.1:9/", dead, timeout=10.0)
    dead.stop()
    with pytest.raises(RuntimeError, match="no ROS master answered"):
        wait_for_master("http://127.0.0.1:9/", None, timeout=0.2)
