"""Safety as layers on the command (like Nav2's collision monitor and velocity smoother).

Each filter is small, pure and tested alone; :class:`SafetyLayer` composes them around the
policy's (v, w)::

    finite guard (command, observation, Q values)  -> zero twist on NaN/Inf
    staleness guard (costmap, odometry, scan, ...) -> zero twist on old or missing input
    velocity limiter (speed, acceleration)         -> clamped command
    stop zone (footprint swept for one period)     -> zero twist if it would touch lethal

A stop is never acceleration-limited: a zero twist is sent at once (the base's own
deceleration limits apply). After a stop the limiter ramps up again from zero.

No wall clock: every time is passed in (seconds, same clock as the stamps, sim time or not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from drl_local_planner.observation import point_in_polygon

__all__ = [
    "ZERO_TWIST",
    "ClockWatchdog",
    "CostmapView",
    "SafetyConfig",
    "SafetyError",
    "SafetyLayer",
    "StalenessGuard",
    "StopZone",
    "VelocityLimiter",
    "finite_guard",
]

ZERO_TWIST: Tuple[float, float] = (0.0, 0.0)
LETHAL = 100


class SafetyError(ValueError):
    """A safety filter is configured wrongly."""


def _positive(value: Any, name: str, allow_zero: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SafetyError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out) or out < 0.0 or (out == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise SafetyError(f"{name} must be finite and {bound}, got {out}")
    return out


# --------------------------------------------------------------------------- finite guard


def finite_guard(values: Any, name: str = "command") -> Optional[str]:
    """None if every value is a finite number, else the reason to stop."""
    arr = values if isinstance(values, np.ndarray) else None
    if arr is None or arr.dtype.kind not in "fiub":
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            return f"{name} is not numeric"
    # A numeric array is checked as it is: a float64 copy of a float32 observation (every
    # cycle) would find the same non-finite values.
    if arr.size == 0:
        return f"{name} is empty"
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        return f"{name} holds {bad} non-finite value(s)"
    return None


# --------------------------------------------------------------------------- staleness


class StalenessGuard:
    """Input name -> timeout (s). An input is stale when missing, older than its timeout,
    or stamped more than its timeout in the future (the clock jumped back, e.g. a looped bag).
    """

    def __init__(self, timeouts: Mapping[str, float]) -> None:
        self.timeouts: Dict[str, float] = {
            str(k): _positive(v, f"timeout of {k}") for k, v in dict(timeouts).items()
        }

    def check(self, now: float, stamps: Mapping[str, Optional[float]]) -> Optional[str]:
        """None when every input is fresh, else why not (the first stale input, by name)."""
        if not math.isfinite(float(now)):
            return f"current time is not finite ({now})"
        for name in sorted(self.timeouts):
            timeout = self.timeouts[name]
            stamp = stamps.get(name)
            if stamp is None:
                return f"no {name} received yet"
            stamp = float(stamp)
            if not math.isfinite(stamp):
                return f"{name} stamp is not finite ({stamp})"
            age = float(now) - stamp
            if age > timeout:
                return f"{name} is {age:.3f} s old (timeout {timeout:.3f} s)"
            if -age > timeout:
                return f"{name} is stamped {-age:.3f} s in the future (timeout {timeout:.3f} s)"
        return None


class ClockWatchdog:
    """The clock the stamps are in (sim time), watched against one that always runs (wall).

    The staleness guard compares stamps with the stamps' own clock; when that clock stops (a
    simulator killed or paused), every input looks as fresh as it was. :meth:`observe` is
    called often with both clocks; :meth:`stalled` says when the watched clock has not advanced
    for ``timeout`` seconds of the running one, and :meth:`observe` reports a jump backwards
    (a simulator restart, a looping bag) by returning its size.
    """

    def __init__(self, timeout: float, jump_tolerance: float = 1e-3) -> None:
        self.timeout = _positive(timeout, "clock timeout")
        self.jump_tolerance = _positive(jump_tolerance, "jump tolerance", allow_zero=True)
        self.last_time: Optional[float] = None
        self.last_advance: Optional[float] = None
        self.jumps = 0

    def observe(self, now: float, wall_now: float) -> Optional[float]:
        """Record a reading of the watched clock at ``wall_now``; the jump (s, < 0) when it
        went backwards, else None."""
        now, wall_now = float(now), float(wall_now)
        last = self.last_time
        if last is not None and now < last - self.jump_tolerance:
            self.last_time, self.last_advance = now, wall_now
            self.jumps += 1
            return now - last
        if last is None or now > last:
            self.last_time, self.last_advance = now, wall_now
        return None

    def stalled_for(self, wall_now: float) -> float:
        """Seconds of the running clock since the watched one last advanced (0 before any)."""
        if self.last_advance is None:
            return 0.0
        return max(0.0, float(wall_now) - self.last_advance)

    def stalled(self, wall_now: float) -> Optional[str]:
        """None while the watched clock runs, else why not."""
        age = self.stalled_for(wall_now)
        if age > self.timeout:
            return (
                f"clock stopped: no advance for {age:.2f} s of wall time "
                f"(clock_timeout {self.timeout:g} s)"
            )
        return None


# --------------------------------------------------------------------------- limiter


class VelocityLimiter:
    """Clamps v to [min_v, max_v], |w| to max_w, and each change to max_acc * dt."""

    def __init__(
        self,
        max_v: float = 0.6,
        min_v: float = 0.0,
        max_w: float = 0.9,
        max_acc_v: float = 3.0,
        max_acc_w: float = 9.0,
    ) -> None:
        self.max_v = float(max_v)
        self.min_v = float(min_v)
        if not (math.isfinite(self.max_v) and math.isfinite(self.min_v)):
            raise SafetyError(f"min_v and max_v must be finite, got {min_v}, {max_v}")
        if self.min_v > self.max_v:
            raise SafetyError(f"min_v {self.min_v} > max_v {self.max_v}")
        self.max_w = _positive(max_w, "max_w", allow_zero=True)
        self.max_acc_v = _positive(max_acc_v, "max_acc_v")
        self.max_acc_w = _positive(max_acc_w, "max_acc_w")

    def limit(
        self, command: Sequence[float], previous: Sequence[float], dt: float
    ) -> Tuple[float, float]:
        """The command after speed and acceleration limits, given the previous one dt ago.

        A non-positive or non-finite dt allows no change at all.
        """
        v, w = float(command[0]), float(command[1])
        pv, pw = float(previous[0]), float(previous[1])
        v = min(max(v, self.min_v), self.max_v)
        w = min(max(w, -self.max_w), self.max_w)
        dt = float(dt)
        if not math.isfinite(dt) or dt < 0.0:
            dt = 0.0
        dv = self.max_acc_v * dt
        dw = self.max_acc_w * dt
        v = min(max(v, pv - dv), pv + dv)
        w = min(max(w, pw - dw), pw + dw)
        # the previous command may itself break the speed limits (limits changed): clamp again
        v = min(max(v, self.min_v), self.max_v)
        w = min(max(w, -self.max_w), self.max_w)
        return v, w


# --------------------------------------------------------------------------- stop zone


@dataclass(frozen=True)
class CostmapView:
    """An OccupancyGrid as the stop zone reads it, with the robot pose in its frame."""

    grid: np.ndarray
    """int (height, width), grid[my, mx], -1..100."""
    resolution: float
    origin_xy: Tuple[float, float]
    robot_pose: Tuple[float, float, float]
    """(x, y, yaw) in the grid's frame."""


class StopZone:
    """Zeroes a command whose footprint, swept along its arc for ``horizon`` seconds,
    would touch a lethal cell (value >= ``lethal``).

    The footprint (circle of ``footprint_radius`` or a polygon in the robot frame) is sampled
    at points no further apart than half a grid cell, inside and on the edge; the arc is
    sampled at poses no further apart than half a cell at the footprint's edge. Cells outside
    the grid are not lethal.

    A footprint that already touches lethal cells (a bump, a start in contact) may still move
    *away*: a command passes when no pose along its arc touches a lethal cell the footprint
    does not touch now, and the robot's centre never comes closer to the cells it touches. So
    backing out or turning in place is let through, pressing further in is not. A round
    footprint turning in place (v = 0) always passes: it sweeps no cell it does not cover.

    ``brake_decel`` [m/s^2] (0: off) keeps room to stop: a base does not halt when
    the command after this one is zero, it brakes. The arc is then swept for ``horizon``
    plus the braking time at that deceleration: braking at constant curvature from (v, w)
    sweeps the same arc as (v, w) held for |v| / (2 brake_decel) more seconds.
    """

    def __init__(
        self,
        footprint_radius: float = 0.2,
        footprint: Optional[Sequence[Sequence[float]]] = None,
        horizon: float = 0.2,
        min_substeps: int = 4,
        lethal: int = LETHAL,
        brake_decel: float = 0.0,
    ) -> None:
        self.footprint_radius = _positive(footprint_radius, "footprint_radius")
        self.brake_decel = _positive(brake_decel, "brake_decel", allow_zero=True)
        self.polygon: Optional[np.ndarray] = None
        if footprint is not None:
            poly = np.asarray(footprint, dtype=np.float64)
            if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
                raise SafetyError(f"footprint must be >= 3 [x, y] points, got {poly.shape}")
            if not np.all(np.isfinite(poly)):
                raise SafetyError("footprint points must be finite")
            self.polygon = poly
        self.horizon = _positive(horizon, "horizon")
        if int(min_substeps) < 1:
            raise SafetyError(f"min_substeps must be >= 1, got {min_substeps}")
        self.min_substeps = int(min_substeps)
        self.lethal = int(lethal)
        self._samples: Dict[float, np.ndarray] = {}

    @property
    def reach(self) -> float:
        """Largest distance of a footprint point from the robot origin."""
        if self.polygon is None:
            return self.footprint_radius
        return float(np.max(np.hypot(self.polygon[:, 0], self.polygon[:, 1])))

    def footprint_points(self, spacing: float) -> np.ndarray:
        """(N, 2) robot-frame sample points of the footprint, at most ``spacing`` apart."""
        cached = self._samples.get(spacing)
        if cached is not None:
            return cached
        if self.polygon is None:
            r = self.footprint_radius
            n_edge = max(8, math.ceil(2.0 * math.pi * r / spacing))
            a = np.linspace(0.0, 2.0 * math.pi, n_edge, endpoint=False)
            edge = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            lo, hi = -r, r
        else:
            poly = self.polygon
            parts = []
            for p, q in zip(poly, np.roll(poly, -1, axis=0)):
                n = max(1, math.ceil(float(np.hypot(*(q - p))) / spacing))
                t = np.arange(n, dtype=np.float64)[:, None] / n
                parts.append(p + t * (q - p))
            edge = np.vstack(parts)
            lo, hi = float(poly.min()), float(poly.max())
        ticks = np.arange(lo, hi + spacing, spacing)
        gx, gy = np.meshgrid(ticks, ticks, indexing="ij")
        inner = np.stack([gx.ravel(), gy.ravel()], axis=1)
        if self.polygon is None:
            inner = inner[np.hypot(inner[:, 0], inner[:, 1]) < self.footprint_radius]
        else:
            inner = inner[point_in_polygon(inner, self.polygon)]
        pts = np.vstack([edge, inner, [[0.0, 0.0]]])
        self._samples[spacing] = pts
        return pts

    def sweep_time(self, command: Sequence[float]) -> float:
        """Seconds of (v, w) the check sweeps: ``horizon``, plus the braking time's share."""
        if not self.brake_decel:
            return self.horizon
        return self.horizon + abs(float(command[0])) / (2.0 * self.brake_decel)

    def arc_poses(
        self,
        pose: Sequence[float],
        command: Sequence[float],
        step: float,
        sweep: Optional[float] = None,
    ) -> np.ndarray:
        """(K, 3) poses along the unicycle arc from ``pose`` over ``sweep`` seconds (default
        :meth:`sweep_time`), both ends in."""
        x, y, th = (float(c) for c in pose)
        v, w = float(command[0]), float(command[1])
        if sweep is None:
            sweep = self.sweep_time(command)
        travel = max(abs(v) * sweep, abs(w) * sweep * self.reach)
        n = max(self.min_substeps, math.ceil(travel / step))
        t = np.linspace(0.0, sweep, n + 1)
        ths = th + w * t
        if abs(w) < 1e-9:
            xs = x + v * t * math.cos(th)
            ys = y + v * t * math.sin(th)
        else:
            xs = x + v / w * (np.sin(ths) - math.sin(th))
            ys = y - v / w * (np.cos(ths) - math.cos(th))
        return np.stack([xs, ys, ths], axis=1)

    def check(self, costmap: CostmapView, command: Sequence[float]) -> Optional[str]:
        """None if the swept footprint stays off lethal cells, else the reason to stop."""
        grid = np.asarray(costmap.grid)
        res = float(costmap.resolution)
        if grid.ndim != 2 or not math.isfinite(res) or res <= 0.0:
            return "stop zone: costmap is malformed"
        pose = np.asarray(costmap.robot_pose, dtype=np.float64)
        origin = np.asarray(costmap.origin_xy, dtype=np.float64)
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(origin))):
            return "stop zone: robot pose or costmap origin is not finite"
        if finite_guard(command) is not None:
            return "stop zone: command is not finite"
        if self.polygon is None and float(command[0]) == 0.0:
            # A disc turning about its centre covers no cell it does not cover now: nothing
            # new to touch, nothing to press into. Sampled, the turned edge points can fall in
            # a cell the unturned ones miss, and a robot grazing an obstacle could then turn
            # neither way (the 2,000-goal soak stood so for 8 goals).
            return None
        step = res / 2.0
        pts = self.footprint_points(step)
        sweep = self.sweep_time(command)
        poses = self.arc_poses(pose, command, step, sweep)
        cos = np.cos(poses[:, 2])[:, None]
        sin = np.sin(poses[:, 2])[:, None]
        wx = poses[:, 0:1] + cos * pts[None, :, 0] - sin * pts[None, :, 1]
        wy = poses[:, 1:2] + sin * pts[None, :, 0] + cos * pts[None, :, 1]
        mx = np.floor((wx - origin[0]) / res).astype(np.int64)
        my = np.floor((wy - origin[1]) / res).astype(np.int64)
        inside = (mx >= 0) & (mx < grid.shape[1]) & (my >= 0) & (my < grid.shape[0])
        if not np.any(inside):
            return None
        hit = np.zeros(mx.shape, dtype=bool)
        hit[inside] = grid[my[inside], mx[inside]] >= self.lethal
        if not np.any(hit):
            return None
        if np.any(hit[0]):
            return self._escape(hit, mx, my, poses, origin, res, sweep)
        k = int(np.argmax(np.any(hit, axis=1)))
        t = sweep * k / (poses.shape[0] - 1)
        return f"stop zone: footprint would touch a lethal cell after {t:.2f} s"

    def _escape(self, hit, mx, my, poses, origin, res, sweep: float) -> Optional[str]:
        """In contact now: None when the arc moves away (see the class docstring)."""
        cols, rows = mx[0][hit[0]], my[0][hit[0]]
        touched = set(zip(cols.tolist(), rows.tolist()))
        centres = np.stack([origin[0] + (cols + 0.5) * res, origin[1] + (rows + 0.5) * res], 1)

        def clearance(k: int) -> float:
            d = np.hypot(centres[:, 0] - poses[k, 0], centres[:, 1] - poses[k, 1])
            return float(d.min())

        start = clearance(0)
        n_poses = poses.shape[0]
        for k in range(1, n_poses):
            t = sweep * k / (n_poses - 1)
            if not set(zip(mx[k][hit[k]].tolist(), my[k][hit[k]].tolist())) <= touched:
                return f"stop zone: in contact, and would touch another lethal cell after {t:.2f} s"
            if clearance(k) < start - 1e-9:
                return f"stop zone: in contact, and would press further in after {t:.2f} s"
        return None

    def in_contact(self, costmap: CostmapView) -> bool:
        """True when the footprint at the robot pose touches a lethal cell."""
        grid = np.asarray(costmap.grid)
        res = float(costmap.resolution)
        pts = self.footprint_points(res / 2.0)
        x, y, th = (float(v) for v in costmap.robot_pose)
        wx = x + math.cos(th) * pts[:, 0] - math.sin(th) * pts[:, 1]
        wy = y + math.sin(th) * pts[:, 0] + math.cos(th) * pts[:, 1]
        mx = np.floor((wx - costmap.origin_xy[0]) / res).astype(np.int64)
        my = np.floor((wy - costmap.origin_xy[1]) / res).astype(np.int64)
        inside = (mx >= 0) & (mx < grid.shape[1]) & (my >= 0) & (my < grid.shape[0])
        return bool(np.any(grid[my[inside], mx[inside]] >= self.lethal))


# --------------------------------------------------------------------------- composition


@dataclass(frozen=True)
class SafetyConfig:
    """Parameters of :class:`SafetyLayer` (rosparams of the planner node)."""

    timeouts: Dict[str, float] = field(
        default_factory=lambda: {"costmap": 0.5, "odom": 0.5, "plan": 5.0}
    )
    """Input name -> seconds after which it counts as stale."""
    control_period: float = 0.2
    """Seconds between commands: the limiter's dt and the stop zone's horizon."""
    max_v: float = 0.6
    min_v: float = 0.0
    max_w: float = 0.9
    max_acc_v: float = 3.0
    """m/s^2; the default lets 0 -> 0.6 m/s happen in one 0.2 s period, as in training."""
    max_acc_w: float = 9.0
    """rad/s^2; the default lets -0.9 -> 0.9 rad/s happen in one period, as in training."""
    footprint_radius: float = 0.2
    footprint: Optional[List[List[float]]] = None
    stop_zone: bool = True
    """Check the swept footprint against lethal cells (needs a costmap every call)."""
    stop_zone_decel: float = 0.0
    """m/s^2 the base brakes at; the stop zone keeps room to stop at it (0: one period only)."""

    def __post_init__(self) -> None:
        _positive(self.control_period, "control_period")
        VelocityLimiter(self.max_v, self.min_v, self.max_w, self.max_acc_v, self.max_acc_w)
        StalenessGuard(self.timeouts)
        self.build_stop_zone()

    def build_stop_zone(self) -> StopZone:
        """The stop zone of these settings (its horizon is one control period)."""
        return StopZone(
            self.footprint_radius,
            self.footprint,
            self.control_period,
            brake_decel=self.stop_zone_decel,
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SafetyConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise SafetyError(f"unknown safety config key(s): {', '.join(unknown)}")
        return cls(**dict(data))


class SafetyLayer:
    """All filters in order; remembers the last command it let out for the limiter."""

    def __init__(self, cfg: Optional[SafetyConfig] = None) -> None:
        self.previous: Tuple[float, float] = ZERO_TWIST
        self.stopped_by_stop_zone = False
        """Whether the last :meth:`filter` stopped at the stop zone (and nothing earlier)."""
        self.retune(cfg or SafetyConfig())

    def reset(self) -> None:
        """Forget the last command (the base is known to stand still)."""
        self.previous = ZERO_TWIST

    def retune(self, cfg: SafetyConfig) -> None:
        """New limits while running (dynamic reconfigure). The last command stays the
        limiter's reference, so the acceleration limits hold across the change; only a
        lower speed limit is met at once, even faster than the deceleration limit allows
        (the limiter's rule for a previous command beyond the limits). Each filter is
        replaced whole, so a call running on another thread sees the old or the new one."""
        self.staleness = StalenessGuard(cfg.timeouts)
        self.limiter = VelocityLimiter(
            cfg.max_v, cfg.min_v, cfg.max_w, cfg.max_acc_v, cfg.max_acc_w
        )
        self.stop_zone = cfg.build_stop_zone()
        self.cfg = cfg

    def filter(
        self,
        command: Sequence[float],
        now: float,
        stamps: Mapping[str, Optional[float]],
        costmap: Optional[CostmapView] = None,
        arrays: Optional[Mapping[str, Any]] = None,
    ) -> Tuple[Tuple[float, float], List[str]]:
        """(command to send, reasons it was changed to zero; empty when it was not).

        ``arrays``: name -> values that must be finite (e.g. the observation and Q values).
        Never raises on bad data; anything unreadable stops the robot.
        """
        reasons: List[str] = []
        self.stopped_by_stop_zone = False
        try:
            reason = finite_guard(command, "command")
            if reason is None and np.asarray(command).shape != (2,):
                reason = f"command must be (v, w), got shape {np.asarray(command).shape}"
            if reason:
                reasons.append(reason)
            for name, values in (arrays or {}).items():
                reason = finite_guard(values, name)
                if reason:
                    reasons.append(reason)
            reason = self.staleness.check(now, stamps)
            if reason:
                reasons.append(reason)
            if reasons:
                return self._stop(reasons)
            safe = self.limiter.limit(command, self.previous, self.cfg.control_period)
            if self.cfg.stop_zone:
                if costmap is None:
                    reason = "stop zone: no costmap"
                else:
                    reason = self.stop_zone.check(costmap, safe)
                    self.stopped_by_stop_zone = reason is not None
                if reason:
                    return self._stop([reason])
        except Exception as exc:  # a safety filter must not be the thing that crashes
            return self._stop([f"safety layer error: {type(exc).__name__}: {exc}"])
        self.previous = safe
        return safe, reasons

    def filter_with_fallback(
        self,
        command: Sequence[float],
        alternatives: Sequence[Sequence[float]],
        now: float,
        stamps: Mapping[str, Optional[float]],
        costmap: Optional[CostmapView] = None,
        arrays: Optional[Mapping[str, Any]] = None,
    ) -> Tuple[Tuple[float, float], List[str], Optional[int]]:
        """:meth:`filter`, and when only the stop zone blocked ``command``, the first of
        ``alternatives`` (the planner's next choices, best first) that the limiter and the
        stop zone let out: (command to send, reasons, index into ``alternatives`` or None).

        Every other stop (non-finite values, stale input, no costmap, a safety error) stands:
        those say nothing can be trusted this cycle, whichever command it is."""
        previous = self.previous
        sent, reasons = self.filter(command, now, stamps, costmap, arrays)
        if not reasons or not self.stopped_by_stop_zone or costmap is None:
            return sent, reasons, None
        try:
            for index, alternative in enumerate(alternatives):
                if finite_guard(alternative, "alternative") is not None:
                    continue
                safe = self.limiter.limit(alternative, previous, self.cfg.control_period)
                if self.stop_zone.check(costmap, safe) is None:
                    self.previous = safe
                    return safe, [], index
        except Exception as exc:  # as in filter: stop, never crash
            return (*self._stop([f"safety layer error: {type(exc).__name__}: {exc}"]), None)
        return sent, reasons, None

    def _stop(self, reasons: List[str]) -> Tuple[Tuple[float, float], List[str]]:
        self.previous = ZERO_TWIST
        return ZERO_TWIST, reasons
