"""dynamic_reconfigure for the nodes: Debian's Python server (python3-dynamic-reconfigure) on
the descriptions catkin generates from ``cfg/*.cfg`` (``drl_local_planner.cfg``).

The node stays the owner of its values. The server starts from them (not from the
description's defaults), every change goes through the node's own checks (those of start-up),
and what the server publishes on ``~parameter_updates`` is what the node then runs with: a
refused value comes back as the old one, the reason in the log. ``restore_defaults`` (as in
move_base) goes back to the values the node started with.

On the parameter server the stock server writes every value; this one writes a value only
when it was set there already or has been reconfigured. So a restarted node keeps what was
reconfigured (as with the stock server) but does not turn values it merely started with, such
as those of a ``~costmap_yaml`` file, into parameters of its own that would hide an edit of
that file.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import rospy
from dynamic_reconfigure.server import Server

__all__ = ["ReconfigureServer", "log_changes"]

RESTORE = "restore_defaults"


def log_changes(node: str, old: Any, new: Any, names: Sequence[str]) -> None:
    """One info line naming each of `names` whose value differs between two configs."""
    changed = [
        f"{name} {getattr(old, name)!r} -> {getattr(new, name)!r}"
        for name in names
        if getattr(old, name) != getattr(new, name)
    ]
    if changed:
        rospy.loginfo("%s: reconfigured: %s", node, ", ".join(changed))


class _Server(Server):
    """The stock server without its silent clamp to the description's min and max, starting
    from the node's values rather than the parameter server's, writing to the parameter
    server only what `owner` says. The ranges are the sliders'
    (rqt_reconfigure); a value outside them is judged by the node's checks like any other,
    as it would be at start, so that a refused value is named rather than quietly moved to a
    bound."""

    def __init__(self, description, callback, owner: ReconfigureServer) -> None:
        self.owner = owner
        super().__init__(description, callback)

    def _clamp(self, config) -> None:
        return None

    def _copy_from_parameter_server(self) -> None:
        # The node read its parameters already (in its own forms: a footprint list, where
        # the description has a string); the first callback fills in the node's values.
        return None

    def _copy_to_parameter_server(self) -> None:
        for name in self.owner.to_write(self.config):
            rospy.set_param(self.ns + name, self.config[name])


class ReconfigureServer:
    """``~set_parameters`` & co for one node.

    `current()` gives the node's values now (name -> value, the description's names);
    `apply(changes)` checks and applies a request and returns name -> why for each refused
    value (those keep their old values). Both are called on the server's service thread.
    """

    def __init__(
        self,
        description,
        current: Callable[[], Mapping[str, Any]],
        apply: Callable[[Mapping[str, Any]], Dict[str, str]],
        node: str,
    ) -> None:
        self._current = current
        self._apply = apply
        self._node = node
        self._names = [name for name in description.defaults if name != RESTORE]
        self._startup: Optional[Dict[str, Any]] = None
        self._written = {name for name in self._names if rospy.has_param("~" + name)}
        self.server = _Server(description, self._on_request, self)

    def to_write(self, config) -> List[str]:
        """The names to write to the parameter server now: set there at start, or changed."""
        if self._startup is not None:
            changed = {n for n in self._names if config[n] != self._startup[n]}
            self._written |= changed
        return sorted(self._written)

    def _fill(self, config) -> Any:
        values = self._current()
        for name in self._names:
            config[name] = values[name]
        if RESTORE in config:
            config[RESTORE] = False
        return config

    def _on_request(self, config, level: int):
        if self._startup is None:
            # The server's first call (level ~0) carries the description's defaults, or
            # whatever a previous run left on the parameter server: the node's own values
            # win, and are the ones restore_defaults returns to.
            config = self._fill(config)
            self._startup = {name: config[name] for name in self._names}
            return config
        if config.get(RESTORE):
            changes = dict(self._startup)
        else:
            changes = {name: config[name] for name in self._names}
        try:
            refused = self._apply(changes)
        except Exception as exc:  # a callback must not take the node down
            refused = {"request": f"not applied: {type(exc).__name__}: {exc}"}
        for reason in refused.values():
            rospy.logwarn("%s: reconfigure refused, the old value kept: %s", self._node, reason)
        return self._fill(config)
