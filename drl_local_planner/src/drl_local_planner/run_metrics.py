"""Run metrics shared by the live tour (bringup), bag evaluation and the global planner.

One rule for goal success and one per-goal summary, so that a number in `metrics.json` of a
bringup run and the same number from `bag_eval` of its `run.bag` mean the same thing.
Pure numpy: no rospy, no files.

Success (as in the BARN challenge): the goal was reached, with no collision while it was
active, within the time limit. "Reached" is the caller's fact: the action result
SUCCEEDED, or (without a result) the final distance within the goal tolerance.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence

import numpy as np

__all__ = [
    "GOAL_STATUS_NAMES",
    "OUTCOMES",
    "goal_outcome",
    "goal_success",
    "path_length",
    "summarize_goals",
]

GOAL_STATUS_NAMES = {
    0: "PENDING",
    1: "ACTIVE",
    2: "PREEMPTED",
    3: "SUCCEEDED",
    4: "ABORTED",
    5: "REJECTED",
    6: "PREEMPTING",
    7: "RECALLING",
    8: "RECALLED",
    9: "LOST",
}
"""actionlib_msgs/GoalStatus values by number."""

OUTCOMES = ("success", "collision", "timeout", "unfinished", "aborted")


def path_length(xy: np.ndarray) -> float:
    """Length of the polyline through the rows of an (N, 2) array [m]; 0 for N < 2."""
    pts = np.asarray(xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts[:, :2], axis=0).T).sum())


def goal_success(reached: bool, collisions: int, timed_out: bool = False) -> bool:
    """The one success rule: reached, no collision, not over the time limit."""
    return bool(reached) and int(collisions) == 0 and not timed_out


def goal_outcome(
    reached: bool, collisions: int, timed_out: bool = False, finished: bool = True
) -> str:
    """One of OUTCOMES; the first that applies: collision, timeout, success, unfinished,
    aborted. `finished` false: the record ends before the goal did (a bag cut off), so a
    goal not reached is unfinished, not a failure."""
    if int(collisions) > 0:
        return "collision"
    if timed_out:
        return "timeout"
    if reached:
        return "success"
    return "aborted" if finished else "unfinished"


def _mean(values: Sequence[float]) -> Optional[float]:
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(finite)) if finite else None


def summarize_goals(goals: Sequence[Any]) -> Dict[str, Any]:
    """Totals over goals that have `success`, `time_s`, `path_length_m` and `collisions`.

    Means and the success rate are None where no goal qualifies (never a made-up 0).
    """
    n = len(goals)
    successes = sum(bool(g.success) for g in goals)
    return {
        "goals": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "mean_time_s": _mean([g.time_s for g in goals]),
        "mean_success_time_s": _mean([g.time_s for g in goals if g.success]),
        "total_path_m": float(sum(g.path_length_m for g in goals)),
        "collisions": int(sum(g.collisions for g in goals)),
    }
