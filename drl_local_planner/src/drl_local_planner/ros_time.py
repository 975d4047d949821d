"""Clock helpers the nodes share: a tf buffer that survives being cleared, and actionlib's
server made safe for a clock that jumps back (a simulator restart, a looping bag) and for
goals and cancels stamped in the future.

tf2's TransformListener clears its buffer when ROS time runs backwards, static transforms
included; `tf_static` is latched and sent once per connection, so a plain buffer never sees
`map -> odom` again. :class:`StaticKeepingBuffer` puts the statics back after every clear,
and drops transforms whose stamp would break tf2 (:func:`tf_stamp_problem`).

A message published in a shutdown hook must reach the wire before rospy closes the topics:
:func:`publish_and_flush`.
"""

from __future__ import annotations

import threading
import time
from typing import Dict, Optional, Tuple

import rospy
import tf2_ros

__all__ = [
    "LATEST_TF_STAMP_S",
    "StaticKeepingBuffer",
    "make_action_server_survive_time_jumps",
    "present_stamp",
    "publish_and_flush",
    "rebase_action_server",
    "status_publisher",
    "tf_stamp_problem",
]

LATEST_TF_STAMP_S = float(2**32 - 1 - 3600)
"""tf2's C++ core does 32-bit ros::Time arithmetic on a stamp (adding its cache time): one
transform stamped near the end of that range threw std::runtime_error ("Time is out of dual
32-bit range") through the listener and terminated costmap_node (found by the fuzz suite)."""


def tf_stamp_problem(stamp: float, now: float, future_tolerance: Optional[float]) -> str:
    """Why a transform stamped `stamp` (s) must not reach tf2 at time `now`, or "".

    Beyond LATEST_TF_STAMP_S it would terminate the node. More than `future_tolerance` ahead
    of `now` (None: not checked; a zero `now`, no clock yet, neither) it would become the
    newest entry of its frame, and tf2 then refuses every real transform as older than its
    cache time: the frame would stay at that one transform until the clock caught up."""
    if stamp > LATEST_TF_STAMP_S:
        return f"stamp {stamp:.0f} s is beyond tf2's 32-bit time range"
    if future_tolerance is not None and now > 0.0 and stamp > now + future_tolerance:
        return f"stamped {stamp - now:.3g} s in the future (more than {future_tolerance:g} s)"
    return ""


class StaticKeepingBuffer(tf2_ros.Buffer):
    """A tf2 buffer whose :meth:`clear` keeps the static transforms it was given, and which
    drops (counts, warns about) transforms :func:`tf_stamp_problem` refuses: stamped more than
    half its cache time ahead of now, or beyond tf2's time range."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        cache = kwargs.get("cache_time") or (args[0] if args else None)
        # tf2's own default cache time is 10 s.
        self.future_tolerance = 0.5 * (cache.to_sec() if cache is not None else 10.0)
        self.dropped = 0
        self._statics: Dict[Tuple[str, str], Tuple[object, str]] = {}
        self._statics_lock = threading.Lock()

    def _refused(self, transform, authority, future_tolerance: Optional[float]) -> bool:
        reason = tf_stamp_problem(
            transform.header.stamp.to_sec(), rospy.get_time(), future_tolerance
        )
        if not reason:
            return False
        self.dropped += 1
        rospy.logwarn_throttle(
            5.0,
            f"tf {transform.header.frame_id} -> {transform.child_frame_id} from {authority} "
            f"dropped: {reason} ({self.dropped} dropped so far)",
        )
        return True

    def set_transform(self, transform, authority):
        if self._refused(transform, authority, self.future_tolerance):
            return False
        return super().set_transform(transform, authority)

    def set_transform_static(self, transform, authority):
        # Checked like the others: a frame tf2 first saw on /tf keeps a time cache, into
        # which a static transform goes with its stamp.
        if self._refused(transform, authority, self.future_tolerance):
            return False
        key = (transform.header.frame_id.lstrip("/"), transform.child_frame_id.lstrip("/"))
        with self._statics_lock:
            self._statics[key] = (transform, authority)
        return super().set_transform_static(transform, authority)

    def clear(self):
        super().clear()
        with self._statics_lock:
            statics = list(self._statics.values())
        for transform, authority in statics:
            super().set_transform_static(transform, authority)


def make_action_server_survive_time_jumps(action_server) -> None:
    """Call before the server's ``start()``. actionlib's status timer dies on the first
    backward jump (rospy.Timer without reset): it is replaced, as soon as ``start()`` makes
    it, by one that restarts its rate instead, so `status` keeps being published. Goals and
    cancels stamped in the future are taken as stamped now (see :func:`present_stamp`).

    Before ``start()``, because the subscribers ``start()`` makes then call the wrapped
    callbacks: subscribing again afterwards, with a client already connected, raced rospy's
    connection set-up (the client's publisher briefly held two links to this node and a goal
    sent then was lost: no result, ever)."""
    if getattr(action_server, "started", False):
        raise RuntimeError("make_action_server_survive_time_jumps: call it before start()")
    _take_future_stamps_as_now(action_server)
    initialize = action_server.initialize

    def initialize_then_replace_the_timer() -> None:
        initialize()
        _restart_status_timer_on_time_jumps(action_server)

    action_server.initialize = initialize_then_replace_the_timer


def _restart_status_timer_on_time_jumps(action_server) -> None:
    timer = getattr(action_server, "status_timer", None)
    frequency = getattr(action_server, "status_frequency", 0.0)
    if timer is None or not frequency:
        return
    timer.shutdown()
    action_server.status_timer = rospy.Timer(
        rospy.Duration(1.0 / frequency), status_publisher(action_server), reset=True
    )


def status_publisher(action_server):
    """The status timer's callback: actionlib's ``publish_status_async``, quiet at shutdown.

    rospy closes the node's topics while this timer thread may still fire: a publish in
    that window raised "publish() to a closed topic" and printed a traceback from the
    thread at every node exit (a soak counts it as an exception). Outside shutdown an error
    is raised as before."""

    def publish(event) -> None:
        if rospy.core.is_shutdown_requested():
            return
        try:
            action_server.publish_status_async(event)
        except rospy.ROSException:
            if not rospy.core.is_shutdown_requested():
                raise

    return publish


def publish_and_flush(publisher, message, timeout: float = 0.5) -> bool:
    """Publish `message` and wait, at most `timeout` seconds of wall time, until every
    subscriber connection has written it to its socket. False when some had not.

    A publisher made with a queue_size only queues: one writer thread per connection sends.
    rospy closes every connection right after the shutdown hooks return, and a writer thread
    the scheduler had not yet run (a loaded machine) then drops what is queued: planner_node's
    shutdown zero twist could be lost, leaving a motion as the last command the base got.
    Connections without a queue write in ``publish`` itself. Each connection counts the
    messages it wrote (``stat_num_msg``): the wait ends when its queue is empty and the count
    has grown past its value before this publish; a closed connection is not waited for. (A
    command the writer had taken just before, still in flight, counts too; the window left
    is the few instructions between that write and the writer taking ours.)"""
    connections = list(publisher.impl.connections)
    written_before = [_messages_written(c) for c in connections]
    publisher.publish(message)
    deadline = time.monotonic() + timeout
    for connection, before in zip(connections, written_before):
        while not connection.done and (
            getattr(connection, "_queue", None) or _messages_written(connection) <= before
        ):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
    return True


def _messages_written(connection) -> int:
    return int(getattr(connection, "stat_num_msg", 0))


def present_stamp(stamp, now):
    """`stamp`, or `now` when it lies after `now` (a zero `now`, no clock yet, keeps it).

    actionlib orders goals by stamp: after one goal stamped in the future (a client whose
    clock runs ahead, a bad message) every later goal is older than the current one and is
    cancelled; after one cancel stamped in the future every goal up to that time is. Either
    way one message would lock the action server until the clock catches up."""
    if now.is_zero() or stamp <= now:
        return stamp
    return now


def _take_future_stamps_as_now(action_server) -> None:
    """The server's goal and cancel callbacks through :func:`present_stamp` (on the instance:
    ``start()`` subscribes with whatever ``internal_*_callback`` then is)."""
    goal_callback = action_server.internal_goal_callback
    cancel_callback = action_server.internal_cancel_callback

    def on_goal(goal) -> None:
        goal.goal_id.stamp = present_stamp(goal.goal_id.stamp, rospy.Time.now())
        goal_callback(goal)

    def on_cancel(goal_id) -> None:
        goal_id.stamp = present_stamp(goal_id.stamp, rospy.Time.now())
        cancel_callback(goal_id)

    action_server.internal_goal_callback = on_goal
    action_server.internal_cancel_callback = on_cancel


def rebase_action_server(action_server) -> None:
    """After a backward jump: forget the last cancel's stamp and the goals' stamps, which now
    lie in the future, so that new goals are neither RECALLED as 'before the last cancel' nor
    refused as older than the current goal, and finished goals still leave the status list."""
    zero = rospy.Time()
    now = rospy.Time.now()
    with action_server.lock:
        action_server.last_cancel = zero
        for tracker in action_server.status_list:
            tracker.status.goal_id.stamp = zero
            if tracker.handle_destruction_time != zero:
                tracker.handle_destruction_time = now
