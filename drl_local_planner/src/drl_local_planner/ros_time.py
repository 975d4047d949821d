"""Clock helpers the nodes share: a tf buffer that survives being cleared, and actionlib's
server made safe for a clock that jumps back (a simulator restart, a looping bag).

tf2's TransformListener clears its buffer when ROS time runs backwards, static transforms
included; `tf_static` is latched and sent once per connection, so a plain buffer never sees
`map -> odom` again. :class:`StaticKeepingBuffer` puts the statics back after every clear.
"""

from __future__ import annotations

import threading
from typing import Dict, Tuple

import rospy
import tf2_ros

__all__ = ["StaticKeepingBuffer", "make_action_server_survive_time_jumps", "rebase_action_server"]


class StaticKeepingBuffer(tf2_ros.Buffer):
    """A tf2 buffer whose :meth:`clear` keeps the static transforms it was given."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._statics: Dict[Tuple[str, str], Tuple[object, str]] = {}
        self._statics_lock = threading.Lock()

    def set_transform_static(self, transform, authority):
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
    """actionlib's status timer dies on the first backward jump (rospy.Timer without reset):
    replace it by one that restarts its rate instead, so `status` keeps being published."""
    timer = getattr(action_server, "status_timer", None)
    frequency = getattr(action_server, "status_frequency", 0.0)
    if timer is None or not frequency:
        return
    timer.shutdown()
    action_server.status_timer = rospy.Timer(
        rospy.Duration(1.0 / frequency), action_server.publish_status_async, reset=True
    )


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
