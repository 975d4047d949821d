"""Does the ROS master still know this node?

rospy registers a node's topics and services with the master once, at start, and never
again: a master restarted while the node runs does not know it. The links made before go on
carrying data, so a planner would drive on, while nothing new (a restarted node, a cancel
from a new client, rviz) can reach it. :class:`MasterWatch` turns the master's answers to
"which URI do you hold for this node?" into the moment to stop; :func:`lookup_node` asks
that question over XML-RPC, and :func:`start_master_watch` asks it once a second in a thread
of a rospy node. Every node of the graph (sim_node, costmap_node, planner_node) watches: each
exits, naming the restart, for a supervisor (roslaunch respawn, systemd) to start it again on
the new master, instead of running on where no new node can reach it.
"""

from __future__ import annotations

import threading
import time
import xmlrpc.client
from typing import Callable, List, Optional

__all__ = [
    "MasterWatch",
    "TimeoutTransport",
    "exit_when_master_lost",
    "lookup_node",
    "start_master_watch",
]


class TimeoutTransport(xmlrpc.client.Transport):
    """An XML-RPC transport whose connections give up after `timeout` seconds.

    Per connection, not socket.setdefaulttimeout: that is process-wide and would also cut
    the sockets rospy's threads open meanwhile.
    """

    def __init__(self, timeout: float) -> None:
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host):  # type: ignore[no-untyped-def]
        connection = super().make_connection(host)
        connection.timeout = self._timeout
        return connection


def lookup_node(uri: str, name: str, timeout: float = 1.0) -> Optional[str]:
    """The XML-RPC URI the master at `uri` holds for node `name`'s topics and services; ""
    when it holds none; None when no master answers within `timeout` seconds.

    Not the master's lookupNode alone: that also knows a node by a parameter subscription,
    and rospy's logging subscribes one again on a new master at the node's next log line, so
    a restarted master would seem to know a node it holds no topic of.
    """
    proxy = xmlrpc.client.ServerProxy(uri, transport=TimeoutTransport(timeout))
    try:
        code, _, node_uri = proxy.lookupNode("/master_probe", name)
        if code != 1:
            return ""
        code, _, state = proxy.getSystemState("/master_probe")
    except (OSError, xmlrpc.client.Error):
        return None
    if code != 1:
        return None
    registered = any(name in nodes for kind in state for _topic, nodes in kind)
    return str(node_uri) if registered else ""


class MasterWatch:
    """Answers of the master about one node -> why the node is lost to it, or None.

    Lost: the master answers and holds no URI, or another one, for the node's name, after it
    once held the node's own (before that, registration may still be under way). A master
    that does not answer is no loss by itself: the links already made still work.
    """

    def __init__(self, name: str, own_uri: str, master_uri: str) -> None:
        self.name = name
        self.own_uri = own_uri
        self.master_uri = master_uri
        self.seen = False
        self.answering = True

    def observe(self, held: Optional[str]) -> Optional[str]:
        """`held`: the URI the master holds for the name, "" for none, None for no answer."""
        self.answering = held is not None
        if held is None:
            return None
        if held == self.own_uri:
            self.seen = True
            return None
        if not self.seen:
            return None
        if held:
            return (
                f"the ROS master at {self.master_uri} holds another node as {self.name} "
                f"({held}): this one is no longer registered"
            )
        return (
            f"the ROS master at {self.master_uri} no longer knows this node ({self.name}; "
            "restarted?): rospy does not register again, so nothing new can reach it"
        )


def start_master_watch(
    on_lost: Callable[[str], None],
    on_silent: Optional[Callable[[str], None]] = None,
    interval: float = 1.0,
) -> threading.Thread:
    """In a daemon thread of this rospy node, once every `interval` s of wall time: does the
    master still know the node? `on_lost(reason)` is called once when it does not (the
    thread ends then); `on_silent(text)` each time the master does not answer."""
    import rosgraph
    import rospy

    master_uri = rosgraph.get_master_uri()
    watch = MasterWatch(rospy.get_name(), rospy.get_node_uri(), master_uri)

    def run() -> None:
        while not rospy.is_shutdown():
            reason = watch.observe(lookup_node(master_uri, watch.name, timeout=interval))
            if reason:
                on_lost(reason)
                return
            if not watch.answering and on_silent is not None:
                on_silent(
                    f"the ROS master at {master_uri} does not answer: the links made already "
                    "still work, nothing new can join"
                )
            time.sleep(interval)

    thread = threading.Thread(target=run, name="master_watch", daemon=True)
    thread.start()
    return thread


def exit_when_master_lost(
    node_label: str, on_silent: Optional[Callable[[str], None]] = None
) -> List[str]:
    """:func:`start_master_watch` for a node with nothing to stop first: on the loss it logs
    why and shuts rospy down (no new node could reach it any more). The returned list gets
    the reason, for the node's exit status."""
    import rospy

    lost: List[str] = []

    def on_lost(reason: str) -> None:
        lost.append(reason)
        rospy.logfatal("%s: %s: exiting", node_label, reason)
        rospy.signal_shutdown(reason)

    start_master_watch(on_lost, on_silent)
    return lost
