"""move_base's recovery behaviours as pure parts: when to recover, which behaviour runs, and
what it commands each cycle. No rospy, no clocks: times come in as arguments.

move_base runs its recovery behaviours in order when the controller has failed for
``controller_patience`` or the robot oscillates (``oscillation_timeout`` /
``oscillation_distance``), and aborts the goal once all of them have run. Here:

- ``clear_costmap``: forget the local costmap's obstacles (the node calls the costmap's
  ``clear_costmaps`` service) and stand still for one cycle;
- ``rotate``: turn in place for one full turn, in whichever direction the stop zone allows;
- ``back_off``: when the footprint is in contact, drive slowly along the reverse of the last
  motion until it is free (or the distance is covered); skipped when not in contact.

:func:`recovery_command` is the one cycle of a running behaviour through the safety layer's
staleness guard and stop zone (the stop zone lets a robot in contact move away), so that
planner_node and an evaluation that mirrors it run the same thing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, List, Mapping, Optional, Sequence, Tuple

from drl_local_planner.safety import ZERO_TWIST, CostmapView, SafetyLayer

__all__ = [
    "BEHAVIORS",
    "GoalRecovery",
    "OscillationDetector",
    "RecoveryConfig",
    "RecoveryError",
    "RecoveryRunner",
    "RecoveryStep",
    "recovery_command",
]

BEHAVIORS = ("clear_costmap", "rotate", "back_off")


class RecoveryError(ValueError):
    """Recovery settings that cannot work (unknown behaviour, bad number)."""


@dataclass
class RecoveryConfig:
    behaviors: List[str] = field(default_factory=lambda: list(BEHAVIORS))
    """Run in this order, one per failure; an empty list aborts at the first failure."""
    rotate_speed: float = 0.6
    """rad/s of the in-place turn."""
    back_off_speed: float = 0.1
    """m/s of the back-off."""
    back_off_distance: float = 0.25
    """m driven at most by one back-off."""
    oscillation_timeout: float = 0.0
    """s without moving ``oscillation_distance`` that count as oscillating (0 = off, as in
    move_base)."""
    oscillation_distance: float = 0.5
    """m the robot must move to count as not oscillating."""

    def __post_init__(self) -> None:
        for name in self.behaviors:
            if name not in BEHAVIORS:
                raise RecoveryError(
                    f"behaviors: unknown recovery behaviour {name!r} "
                    f"(known: {', '.join(BEHAVIORS)})"
                )
        for key in ("rotate_speed", "back_off_speed", "back_off_distance", "oscillation_distance"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise RecoveryError(f"{key}: must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.oscillation_timeout) and self.oscillation_timeout >= 0):
            raise RecoveryError(
                f"oscillation_timeout: must be >= 0, got {self.oscillation_timeout}"
            )


class OscillationDetector:
    """move_base's oscillation check: the robot has not got ``distance`` away from where it
    was last reset for ``timeout`` seconds (0 = never)."""

    def __init__(self, timeout: float, distance: float) -> None:
        self.timeout = float(timeout)
        self.distance = float(distance)
        self.reference: Optional[Tuple[float, float]] = None
        self.since = 0.0

    def reset(self, now: float, xy: Sequence[float]) -> None:
        self.reference, self.since = (float(xy[0]), float(xy[1])), float(now)

    def update(self, now: float, xy: Sequence[float]) -> bool:
        """True when oscillating at ``now``."""
        if self.reference is None:
            self.reset(now, xy)
            return False
        moved = math.hypot(xy[0] - self.reference[0], xy[1] - self.reference[1])
        if moved >= self.distance:
            self.reset(now, xy)
            return False
        return self.timeout > 0 and now - self.since > self.timeout


@dataclass
class RecoveryStep:
    """One cycle of a running behaviour."""

    command: Tuple[float, float] = ZERO_TWIST
    clear_costmap: bool = False
    """The caller clears the local costmap this cycle."""
    done: bool = False
    """The behaviour has ended (the command is then zero)."""
    note: str = ""
    failed: bool = False
    """The behaviour could not do what it is for (the node warns instead of informing)."""


Check = Callable[[Tuple[float, float]], Optional[str]]
"""command -> why the safety layer stops it, or None."""


class RecoveryRunner:
    """The behaviours of one goal, in order. :meth:`start` the next one on a failure,
    :meth:`step` it every cycle until it is done."""

    def __init__(self, cfg: RecoveryConfig, period: float) -> None:
        self.cfg = cfg
        self.period = float(period)
        self.next_index = 0
        self.current: Optional[str] = None
        self._elapsed = 0.0
        self._direction = 1.0
        self._travelled = 0.0
        self._start_xy: Optional[Tuple[float, float]] = None
        self.history: List[str] = []

    @property
    def exhausted(self) -> bool:
        return self.next_index >= len(self.cfg.behaviors)

    @property
    def active(self) -> bool:
        return self.current is not None

    def start(self, last_v: float = 0.0) -> Optional[str]:
        """Begin the next behaviour (its name), or None when all have run.

        ``last_v``: the last commanded forward speed, whose reverse the back-off drives."""
        if self.exhausted:
            return None
        self.current = self.cfg.behaviors[self.next_index]
        self.next_index += 1
        self._elapsed, self._travelled, self._start_xy = 0.0, 0.0, None
        self._direction = -1.0 if last_v >= 0.0 else 1.0
        if self.current == "rotate":
            self._direction = 1.0
        self.history.append(self.current)
        return self.current

    def _finish(self, note: str, failed: bool = False) -> RecoveryStep:
        self.current = None
        return RecoveryStep(done=True, note=note, failed=failed)

    def step(
        self, in_contact: bool, check: Check, xy: Optional[Sequence[float]] = None
    ) -> RecoveryStep:
        """This cycle of the running behaviour; ``check`` is the safety layer's verdict,
        ``xy`` the robot's position (the back-off reports how far the robot really went)."""
        name = self.current
        if name is None:
            return RecoveryStep(done=True)
        if name == "clear_costmap":
            self.current = None
            return RecoveryStep(clear_costmap=True, done=True, note="local costmap cleared")
        if name == "rotate":
            if self._elapsed * self.cfg.rotate_speed >= 2.0 * math.pi:
                return self._finish("turned once in place")
            for direction in (self._direction, -self._direction):
                command = (0.0, direction * self.cfg.rotate_speed)
                if check(command) is None:
                    self._direction = direction
                    self._elapsed += self.period
                    return RecoveryStep(command=command)
            return self._finish("rotation blocked by the stop zone both ways")
        # back_off
        if xy is not None and self._start_xy is None:
            self._start_xy = (float(xy[0]), float(xy[1]))
        if not in_contact:
            note = "free of contact" if self._travelled else "not in contact: no back-off"
            return self._finish(note)
        if self._travelled >= self.cfg.back_off_distance:
            # The distance is what was commanded; the note says what the robot did. A base
            # that cannot reverse (a minimum linear speed of 0) stays where it was: found in
            # a soak, where the note claimed 0.26 m and the robot stood in contact for good.
            if xy is None or self._start_xy is None:
                return self._finish(f"backed off {self._travelled:.2f} m, still in contact")
            moved = math.hypot(xy[0] - self._start_xy[0], xy[1] - self._start_xy[1])
            if moved < 0.5 * self._travelled:
                return self._finish(
                    f"back-off commanded {self._travelled:.2f} m but the robot moved "
                    f"{moved:.2f} m: the base does not drive backwards; still in contact",
                    failed=True,
                )
            return self._finish(f"backed off {moved:.2f} m, still in contact")
        command = (self._direction * self.cfg.back_off_speed, 0.0)
        reason = check(command)
        if reason is not None:
            return self._finish(f"back-off blocked: {reason}")
        self._travelled += self.cfg.back_off_speed * self.period
        return RecoveryStep(command=command)


def recovery_command(
    runner: RecoveryRunner,
    safety: SafetyLayer,
    costmap: CostmapView,
    now: float,
    stamps: Mapping[str, Optional[float]],
) -> Tuple[RecoveryStep, List[str]]:
    """One cycle of the running behaviour behind the safety layer: (step, reasons).

    Staleness stops everything (zero, the behaviour waits); the stop zone judges each
    candidate command (a robot in contact may move away). The speed limiter's minimum
    (no reversing for the policy) does not apply: backing off is the point. The layer's
    memory is reset, so the policy ramps up from zero afterwards."""
    safety.reset()
    stale = safety.staleness.check(now, stamps)
    if stale:
        return RecoveryStep(), [stale]
    zone = safety.stop_zone

    def check(command: Tuple[float, float]) -> Optional[str]:
        if not safety.cfg.stop_zone:
            return None
        return zone.check(costmap, command)

    step = runner.step(zone.in_contact(costmap), check, costmap.robot_pose[:2])
    return step, []


class GoalRecovery:
    """One goal's recovery, as planner_node runs it (evaluation can run the same).

    Each cycle with a robot pose: ``status = gate(monitor.update(now, xy), monitor, now, xy)``;
    while :attr:`active`, :meth:`cycle` replaces the planner's decision; after a planner
    command, :meth:`note_command`. A goal monitor's patience abort (``monitor.stalled``) or
    an oscillation starts the next behaviour instead of ending the goal; with all of them run,
    the goal is aborted naming what was tried.
    """

    def __init__(self, cfg: RecoveryConfig, period: float) -> None:
        self.cfg = cfg
        self.runner = RecoveryRunner(cfg, period)
        self.oscillation = OscillationDetector(cfg.oscillation_timeout, cfg.oscillation_distance)
        self.last_v = 0.0
        self.started: Optional[str] = None
        """The behaviour the last :meth:`gate` started (None when it started none)."""
        self.why = ""

    @property
    def active(self) -> bool:
        return self.runner.active

    def retune(self, cfg: RecoveryConfig) -> None:
        """New oscillation settings while a goal runs (dynamic reconfigure); the behaviours
        already tried stay tried, the one running goes on."""
        self.oscillation.timeout = float(cfg.oscillation_timeout)
        self.oscillation.distance = float(cfg.oscillation_distance)
        self.cfg = cfg

    def gate(self, status: str, monitor, now: float, xy: Sequence[float]) -> str:
        """The goal status after move_base's rule (see the class docstring)."""
        from drl_local_planner.planner import GoalStatus

        self.started = None
        stalled = status == GoalStatus.ABORTED and monitor.stalled
        if self.runner.active:
            if stalled:  # a behaviour is running: patience waits for it to end
                monitor.restart_patience(now)
                return GoalStatus.ACTIVE
            return status
        oscillating = status == GoalStatus.ACTIVE and self.oscillation.update(now, xy)
        if not (stalled or oscillating):
            return status
        self.why = (
            f"oscillating: less than {self.cfg.oscillation_distance:g} m in "
            f"{self.cfg.oscillation_timeout:g} s"
            if oscillating
            else monitor.reason
        )
        name = self.runner.start(self.last_v)
        if name is None:
            tried = ", ".join(self.runner.history) or "none configured"
            monitor.reason = f"{self.why} (recovery behaviours tried: {tried})"
            return GoalStatus.ABORTED
        self.started = name
        monitor.restart_patience(now)
        self.oscillation.reset(now, xy)
        return GoalStatus.ACTIVE

    def cycle(
        self,
        safety: SafetyLayer,
        costmap: CostmapView,
        now: float,
        stamps: Mapping[str, Optional[float]],
        monitor,
    ) -> Tuple[RecoveryStep, List[str]]:
        """This cycle's command of the running behaviour (see :func:`recovery_command`)."""
        step, reasons = recovery_command(self.runner, safety, costmap, now, stamps)
        if step.done:
            monitor.restart_patience(now)
            self.oscillation.reset(now, costmap.robot_pose[:2])
        return step, reasons

    def note_command(self, command: Sequence[float]) -> None:
        """The planner's command this cycle: the back-off drives against its last motion."""
        if float(command[0]) != 0.0:
            self.last_v = float(command[0])
