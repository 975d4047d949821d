"""One planner interface for every planner a robot can run (nav_core's BaseLocalPlanner, in
spirit): ``reset(goal, plan)`` at each new goal, ``decide(inputs) -> Decision`` every cycle.

planner_node, ``training.evaluate``, the trainer's validation and bag replay all hold only a
:class:`LocalPlanner`, so a figure from evaluation is a figure of the node. What a planner is
given each cycle is what a move_base local planner gets (:class:`PlannerInputs`): the local
costmap window, the robot pose and velocity, the global plan, the time, and the newest scan
for the planners that read one.

The safety layer wraps any planner the same way (:class:`SafeLocalPlanner`): a planner
proposes (v, w), the safety layer's filters (finite guard, staleness, speed and acceleration
limits, stop zone) decide what goes out. :func:`make_local_planner` builds the wrapped
planner of a name (``d3qn``, ``dwa``, ``vfh``, ``ppo``).

Frames: the grid, the robot pose, the plan and the scan's laser pose are all in the costmap's
frame (usually ``odom``); transforming the global plan into it is the caller's job.
No rospy, no clocks: the time comes in with the inputs.
"""

from __future__ import annotations

import abc
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from drl_local_planner.observation import Observation
from drl_local_planner.safety import CostmapView, SafetyConfig, SafetyLayer

__all__ = [
    "PLANNERS",
    "Decision",
    "LocalPlanner",
    "PlannerInputs",
    "SafeLocalPlanner",
    "ScanView",
    "make_local_planner",
]

#: Names accepted by :func:`make_local_planner` (and planner_node's ``~planner``).
PLANNERS = ("d3qn", "dwa", "vfh", "ppo")


@dataclass(frozen=True)
class ScanView:
    """A laser scan as planners read it, placed in the costmap frame."""

    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    """float32; +inf for no return, NaN/-inf invalid (REP 117)."""
    laser_pose: Tuple[float, float, float]
    """(x, y, yaw) of the laser in the costmap frame at the scan's time."""
    stamp: float = 0.0


@dataclass
class PlannerInputs:
    """What one control cycle hands a planner (all poses in the costmap's frame)."""

    grid: np.ndarray
    """int (height, width) costmap values -1..100 (OccupancyGrid data), ``grid[my, mx]``."""
    resolution: float
    origin: Sequence[float]
    """(x, y) of the corner of cell (0, 0)."""
    robot_pose: Sequence[float]
    """(x, y, yaw)."""
    velocity: Sequence[float]
    """(v, w) from odometry."""
    plan: np.ndarray
    """(N, 2) global plan, transformed into the costmap frame."""
    now: float
    """Seconds, the same clock as ``stamps`` (sim time or not)."""
    stamps: Mapping[str, Optional[float]] = field(default_factory=dict)
    """Input name -> stamp [s], for the staleness guard (e.g. costmap, odom)."""
    scan: Any = None
    """The newest laser scan, or None: an object with ``ranges``, ``angle_min``,
    ``angle_increment``, ``range_min``, ``range_max`` and ``laser_pose`` (x, y, yaw of the
    laser in the costmap frame), e.g. ``box2d_sim.plugins.LaserReading``."""

    def costmap_view(self) -> CostmapView:
        return CostmapView(
            np.asarray(self.grid),
            float(self.resolution),
            (float(self.origin[0]), float(self.origin[1])),
            tuple(float(p) for p in self.robot_pose),
        )


@dataclass
class Decision:
    """What one control cycle decided, and why."""

    command: Tuple[float, float]
    """The (v, w) to publish (after the safety layer when the planner is wrapped)."""
    action: Optional[int] = None
    """Index into the action table for discrete planners, else None."""
    policy_command: Optional[Tuple[float, float]] = None
    """(v, w) the planner asked for, before the safety layer."""
    q_values: Optional[np.ndarray] = None
    observation: Optional[Observation] = None
    local_goal: Optional[Tuple[float, float]] = None
    """Local goal in the robot frame (x forward, y left)."""
    reasons: List[str] = field(default_factory=list)
    """Why the command was zeroed (empty when the planner's command went out)."""
    checks: Dict[str, Any] = field(default_factory=dict)
    """Name -> arrays the planner computed from its inputs that must be finite for its
    command to be trusted (e.g. the observation tensor); the safety layer checks them."""
    alternatives: Optional[List[Tuple[int, Tuple[float, float]]]] = None
    """(action, (v, w)) the planner would choose next, best first: what a safe-action
    fallback may send when the stop zone blocks ``command`` (discrete planners)."""
    fallback_from: Optional[int] = None
    """The planner's own action when the safety layer sent one of its alternatives."""

    @property
    def stopped_by_safety(self) -> bool:
        return bool(self.reasons)


class LocalPlanner(abc.ABC):
    """A local planner: proposes (v, w) from what the robot knows this cycle."""

    name: str = "planner"
    needs_scan: bool = False
    """True when :meth:`decide` reads ``inputs.scan`` (the node then subscribes to a scan)."""

    def reset(self, goal: Sequence[float], plan: np.ndarray) -> None:  # noqa: B027
        """A new goal (x, y) and its global plan: forget per-goal history. Optional."""

    @abc.abstractmethod
    def decide(self, inputs: PlannerInputs) -> Decision:
        """The command for this cycle. On inputs it cannot use, a zero command with reasons;
        never raises on bad data."""

    def fallback_sent(self, decision: Decision) -> None:  # noqa: B027
        """The safety layer sent ``decision.action`` (one of the alternatives) instead of
        the planner's choice: a planner with memory of its last command updates it."""


class SafeLocalPlanner(LocalPlanner):
    """Any :class:`LocalPlanner` with the safety layer on its command.

    A planner that stops by itself (reasons set) resets the limiter as a safety stop does, so
    the next command ramps up from zero.
    """

    def __init__(
        self,
        planner: LocalPlanner,
        safety: Optional[SafetyLayer] = None,
        safe_action_fallback: bool = False,
    ) -> None:
        self.planner = planner
        self.safety = safety if safety is not None else SafetyLayer()
        self.safe_action_fallback = bool(safe_action_fallback)
        """When the stop zone blocks the planner's command, send its best alternative
        (``Decision.alternatives``) that the stop zone allows, instead of a zero twist."""
        self.name = planner.name
        self.needs_scan = planner.needs_scan

    def reset(self, goal: Sequence[float], plan: np.ndarray) -> None:
        self.planner.reset(goal, plan)
        self.safety.reset()

    def stop(self, reasons: Sequence[str]) -> Decision:
        """Zero command for a cycle skipped before the planner ran (stale or missing input)."""
        self.safety.reset()
        return Decision(command=(0.0, 0.0), reasons=list(reasons))

    def decide(self, inputs: PlannerInputs) -> Decision:
        try:
            proposal = self.planner.decide(inputs)
        except Exception as exc:  # a planner bug must stop the robot, not kill the node
            return self.stop([f"{self.name} planner error: {type(exc).__name__}: {exc}"])
        if proposal.reasons:
            self.safety.reset()
            proposal.command = (0.0, 0.0)
            return proposal
        try:
            view = inputs.costmap_view()
        except (TypeError, ValueError) as exc:
            return self.stop([f"costmap view: {exc}"])
        proposal.policy_command = (float(proposal.command[0]), float(proposal.command[1]))
        if self.safe_action_fallback and proposal.alternatives:
            command, reasons, index = self.safety.filter_with_fallback(
                proposal.command,
                [c for _, c in proposal.alternatives],
                inputs.now,
                inputs.stamps,
                view,
                proposal.checks,
            )
            if index is not None:
                proposal.fallback_from = proposal.action
                proposal.action = proposal.alternatives[index][0]
        else:
            command, reasons = self.safety.filter(
                proposal.command, inputs.now, inputs.stamps, view, proposal.checks
            )
            index = None
        proposal.command = (float(command[0]), float(command[1]))
        proposal.reasons = reasons
        if index is not None:
            self.planner.fallback_sent(proposal)
        return proposal


def make_local_planner(
    kind: str,
    model: Optional[str] = None,
    safety: Optional[SafetyConfig] = None,
    backend: str = "torch",
    num_threads: int = 1,
    safe_action_fallback: bool = False,
    **planner_options: Any,
) -> SafeLocalPlanner:
    """The safety-wrapped planner called ``kind`` (see :data:`PLANNERS`).

    ``model``: the checkpoint for ``d3qn`` (default: the shipped ``models/d3qn.pt``) and
    ``ppo`` (default: the shipped ``models/ppo_scan.pt``); DWA and VFH take none.
    ``planner_options``: config fields of the DWA / VFH planner (``DWAConfig``,
    ``VFHConfig``), e.g. ``robot_radius``; for ``d3qn``, ``turn_hysteresis`` and ``bf16``
    (a bfloat16 copy of the network, ``q_policy.QPolicy``; torch only, off by default).
    ``safe_action_fallback``: see :class:`SafeLocalPlanner` (planners that give
    ``Decision.alternatives``: d3qn). Raises ValueError naming what is wrong.
    """
    layer = SafetyLayer(safety)
    if kind == "d3qn":
        from drl_local_planner.d3qn_planner import D3QNPlanner

        hysteresis = float(planner_options.pop("turn_hysteresis", 0.0))
        bf16 = planner_options.pop("bf16", False)
        if not isinstance(bf16, bool):
            raise ValueError(f"bf16 must be true or false, got {bf16!r}")
        _no_options(kind, planner_options)
        planner: LocalPlanner = D3QNPlanner.from_checkpoint(
            model or default_model_file("d3qn"),
            backend=backend,
            num_threads=num_threads,
            turn_hysteresis=hysteresis,
            bf16=bf16,
        )
    elif kind == "ppo":
        from drl_local_planner.ppo_policy import PPOPlanner

        _no_options(kind, planner_options)
        planner = PPOPlanner.from_checkpoint(model or default_model_file("ppo"))
    elif kind in ("dwa", "vfh"):
        if model:
            raise ValueError(f"planner {kind!r} takes no model (got {model!r})")
        if kind == "dwa":
            from drl_local_planner.dwa import DWAConfig, DWAPlanner

            planner = DWAPlanner(DWAConfig.from_dict(planner_options))
        else:
            from drl_local_planner.vfh import VFHConfig, VFHPlanner

            planner = VFHPlanner(VFHConfig.from_dict(planner_options))
    else:
        raise ValueError(f"unknown planner {kind!r}; known: {', '.join(PLANNERS)}")
    return SafeLocalPlanner(planner, layer, safe_action_fallback=safe_action_fallback)


def _no_options(kind: str, options: Mapping[str, Any]) -> None:
    if options:
        raise ValueError(f"planner {kind!r} takes no options, got {sorted(options)}")


_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_SHIPPED_MODELS = {"d3qn": "d3qn.pt", "ppo": "ppo_scan.pt"}


def default_model_file(kind: str = "d3qn") -> str:
    """The shipped checkpoint of a learned planner (``models/`` of this package)."""
    return os.path.join(_PACKAGE_DIR, "models", _SHIPPED_MODELS[kind])
