"""`python -m training.stalls [MODEL] [--sets traps,warehouse] [--episodes N] [--json OUT]`

Why the learned planner stalls: the observation and the Q values where it does.

Runs the D3QN through the deployed decision path (`training.evaluate.run_task`: planner +
safety layer + goal monitor + recovery + replanning) and keeps every cycle's decision. A
*stall* is what the results issue counts: a task that ends without arriving (timeout or
aborted) in which the robot moved less than 0.1 m over its last 50 cycles. For each stall,
at its last cycle:

- the actions of the last 50 cycles and how many of them turn in place (v = 0);
- ``q_gap``: best Q among the in-place actions minus best Q among the moving ones (a small
  positive gap is a near-tie that the greedy policy breaks towards standing still);
- ``q_spread``: max minus min over all 28 actions (how much the network tells them apart);
- ``q_best``: the best action's Q, what the network expects the rest of the task to be worth
  (standing still until the step limit is worth at most step / (1 - gamma) = -500 under the
  paper's reward; a stall whose ``q_best`` is far above it is one the network does not know
  it is in);
- ``clearance``: from the robot's centre to the nearest lethal cell centre of the costmap
  window [m] (with the 0.2 m footprint and 0.1 m cells, <= 0.25 m is in contact: training
  episodes end at contact, so such states were never trained on);
- ``goal_behind_wall``: the straight line to the local goal crosses a lethal cell;
- ``safety_stops``: cycles of the task whose command the safety layer zeroed (a policy that
  asks to move while the robot stands still is being stopped by the stop zone).

`--summarize RECORD` prints the summaries of a record written with `--json`, computed again
from its stalls (so an older record shows the summary's newer columns); nothing is run.

`--turn-hysteresis Q` diagnoses the D3QN with planner_node's ``~turn_hysteresis`` Q (default:
the node's; 0 = plain argmax, where the stall's cause shows before the hysteresis hides part
of it).

Seeds: `--seed` on (default 80,000: neither the test range 1,000,000+ nor validation's 50,000+;
this is a diagnosis, not a score). Only training families belong here (`static`, `moving`,
`warehouse`, `traps` and their `_moving` sets); the held-out ones are for testing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from drl_local_planner.local_planner import Decision, LocalPlanner, PlannerInputs
from drl_local_planner.observation import LETHAL_OCCUPANCY
from drl_local_planner.planner_config import PlannerNodeConfig, build_planner
from training import evaluate as ev

__all__ = ["STALL_DISTANCE", "STALL_WINDOW", "RecordingPlanner", "diagnose", "stall_facts"]

STALL_WINDOW = ev.STALL_WINDOW
STALL_DISTANCE = ev.STALL_DISTANCE


class RecordingPlanner(LocalPlanner):
    """A planner that keeps what its inner planner saw and decided, cycle by cycle."""

    def __init__(self, inner: LocalPlanner, keep: int = STALL_WINDOW) -> None:
        self.inner = inner
        self.name = inner.name
        self.needs_scan = inner.needs_scan
        self.keep = keep
        self.cycles: List[Dict[str, Any]] = []

    def reset(self, goal, plan) -> None:
        self.cycles = []
        self.inner.reset(goal, plan)

    def decide(self, inputs: PlannerInputs) -> Decision:
        decision = self.inner.decide(inputs)
        self.cycles.append(
            {
                "pose": tuple(float(v) for v in inputs.robot_pose),
                "action": decision.action,
                "q": None if decision.q_values is None else np.array(decision.q_values),
                "local_goal": decision.local_goal,
                "map": None if decision.observation is None else decision.observation.maps[-1],
            }
        )
        del self.cycles[: -self.keep]  # only the end of a task matters
        return decision


def _line_crosses_lethal(egocentric: np.ndarray, goal: tuple, resolution: float) -> bool:
    """Whether the straight line from the robot to ``goal`` (robot frame) crosses a lethal
    pixel of the newest egocentric map (observation conventions: row = c - x / res,
    column = c - y / res)."""
    c = egocentric.shape[0] // 2
    t = np.linspace(0.0, 1.0, 200)
    rows = np.rint(c - goal[0] / resolution * t).astype(int)
    cols = np.rint(c - goal[1] / resolution * t).astype(int)
    inside = (rows >= 0) & (rows < egocentric.shape[0]) & (cols >= 0) & (cols < egocentric.shape[1])
    return bool((egocentric[rows[inside], cols[inside]] >= LETHAL_OCCUPANCY / 100.0).any())


def stall_facts(
    cycles: List[Dict[str, Any]], v_values: np.ndarray, resolution: float
) -> Optional[Dict[str, Any]]:
    """The facts of one failed task's last cycles, or None when the robot did not stall."""
    window = cycles[-STALL_WINDOW:]
    if len(window) < 2:
        return None
    moved = float(np.hypot(*np.subtract(window[-1]["pose"][:2], window[0]["pose"][:2])))
    if moved >= STALL_DISTANCE:
        return None
    last = window[-1]
    actions = [c["action"] for c in window if c["action"] is not None]
    in_place = [a for a in actions if v_values[a] == 0.0]
    facts: Dict[str, Any] = {
        "moved": moved,
        "actions": actions,
        "in_place_share": len(in_place) / max(len(actions), 1),
        "distinct_actions": len(set(actions)),
    }
    q = last["q"]
    if q is not None:
        still = v_values == 0.0
        facts["q_gap"] = float(q[still].max() - q[~still].max())
        facts["q_spread"] = float(q.max() - q.min())
        facts["q_best"] = float(q.max())
    egocentric = last["map"]
    if egocentric is not None:
        lethal = np.argwhere(egocentric >= LETHAL_OCCUPANCY / 100.0)
        c = egocentric.shape[0] // 2
        facts["clearance"] = (
            float(np.hypot(*(lethal - c).T).min() * resolution) if len(lethal) else None
        )
        if last["local_goal"] is not None:
            facts["local_goal"] = [float(v) for v in last["local_goal"]]
            facts["goal_behind_wall"] = _line_crosses_lethal(
                egocentric, last["local_goal"], resolution
            )
    return facts


def diagnose(
    model: str,
    sets: List[str],
    first_seed: int,
    episodes: int,
    progress: bool = True,
    turn_hysteresis: Optional[float] = None,
) -> Dict[str, Any]:
    """Every stall of the D3QN ``model`` (empty: the shipped one) on the given sets, with
    planner_node's ``~turn_hysteresis`` (None: the node's default; 0: plain argmax)."""
    node = PlannerNodeConfig(planner="d3qn", model=model)
    if turn_hysteresis is not None:
        node.turn_hysteresis = float(turn_hysteresis)
    planner = build_planner(node)
    recorder = RecordingPlanner(planner.planner)
    planner.planner = recorder
    actions = recorder.inner.actions
    v_values = np.asarray(actions.as_array())[:, 0]
    resolution = recorder.inner.builder.cfg.resolution
    out: Dict[str, Any] = {"turn_hysteresis": node.turn_hysteresis, "sets": {}}
    for name in sets:
        task_set = ev.generated_set(name, first_seed, episodes)
        env = ev.make_env(task_set)
        stalls, outcomes = [], []
        for task in task_set.tasks:
            record = ev.run_task(env, planner, task)
            outcomes.append(record["outcome"])
            if record["outcome"] in ("timeout", "aborted"):
                facts = stall_facts(recorder.cycles, v_values, resolution)
                if facts is not None:
                    stalls.append(
                        {
                            "seed": task.seed,
                            "outcome": record["outcome"],
                            "steps": record["steps"],
                            "safety_stops": record["safety_stops"],
                            "recoveries": record["recoveries"],
                            **facts,
                        }
                    )
        env.close()
        out["sets"][name] = {
            "tasks": len(outcomes),
            "outcomes": {k: outcomes.count(k) for k in sorted(set(outcomes))},
            "stalls": stalls,
            "summary": summarize(stalls, outcomes),
        }
        if progress:
            print(format_summary(name, out["sets"][name]["summary"]), flush=True)
    return out


def summarize(stalls: List[Dict[str, Any]], outcomes: List[str]) -> Dict[str, Any]:
    failed = sum(o in ("timeout", "aborted") for o in outcomes)

    def values(key):
        return [s[key] for s in stalls if s.get(key) is not None]

    def share(key, test):
        found = values(key)
        return sum(map(test, found)) / len(found) if found else None

    def median(key):
        found = values(key)
        return float(np.median(found)) if found else None

    best = values("q_best")

    return {
        "failed": failed,
        "stalled": len(stalls),
        "in_place_share_median": median("in_place_share"),
        "two_or_fewer_actions": share("distinct_actions", lambda n: n <= 2),
        "q_gap_median": median("q_gap"),
        "q_spread_median": median("q_spread"),
        "q_best_median": median("q_best"),
        "q_best_min": float(min(best)) if best else None,
        "in_contact": share("clearance", lambda d: d <= 0.25),
        "goal_behind_wall": share("goal_behind_wall", bool),
        "safety_stopped": share("safety_stops", lambda n: n > 0),
    }


def format_summary(name: str, s: Dict[str, Any]) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    return (
        f"{name:<18} failed {s['failed']:>3}  stalled {s['stalled']:>3}  "
        f"in place {f(s['in_place_share_median'], '.2f')}  "
        f"<=2 actions {f(s['two_or_fewer_actions'], '.2f')}  "
        f"Q gap {f(s['q_gap_median'], '.1f')}  Q spread {f(s['q_spread_median'], '.1f')}  "
        f"best Q {f(s.get('q_best_median'), '.1f')} (min {f(s.get('q_best_min'), '.1f')})  "
        f"contact {f(s['in_contact'], '.2f')}  goal behind wall {f(s['goal_behind_wall'], '.2f')}  "
        f"safety stops {f(s['safety_stopped'], '.2f')}"
    )


def print_record(path: Path) -> int:
    """Each set's summary of a record written by ``--json``, recomputed from its stalls."""
    try:
        record = json.loads(path.read_text())
        sets = record["sets"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"{path}: not a training.stalls record ({err!r})", file=sys.stderr)
        return 2
    code = record.get("code") or {}
    commit = code.get("commit", "?")[:7] + (" dirty" if code.get("dirty") else "")
    print(f"{path}: {' '.join(record.get('command', []))} (at {commit})")
    for name, entry in sets.items():
        outcomes = [k for k, n in entry["outcomes"].items() for _ in range(n)]
        print(format_summary(name, summarize(entry["stalls"], outcomes)))
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.stalls",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("model", nargs="?", default="", help="D3QN checkpoint (default: shipped)")
    parser.add_argument("--sets", default="traps,warehouse", help="comma-separated task sets")
    parser.add_argument("--episodes", type=int, default=40, help="tasks per set")
    parser.add_argument("--seed", type=int, default=80_000, help="first seed (default 80000)")
    parser.add_argument(
        "--turn-hysteresis",
        type=float,
        metavar="Q",
        help="planner_node's ~turn_hysteresis (default: the node's, "
        f"{PlannerNodeConfig().turn_hysteresis:g}; 0 = plain argmax)",
    )
    parser.add_argument("--json", type=Path, help="write every stall and the summary here")
    parser.add_argument(
        "--summarize",
        type=Path,
        metavar="RECORD",
        help="print the summaries of a --json record (recomputed from its stalls); runs nothing",
    )
    args = parser.parse_args(argv)
    if args.summarize is not None:
        return print_record(args.summarize)
    if args.turn_hysteresis is not None and not args.turn_hysteresis >= 0:
        parser.error(f"--turn-hysteresis must be >= 0, got {args.turn_hysteresis}")
    sets = [s for s in args.sets.split(",") if s]
    held_out = [s for s in sets if ev.TEST_SETS.get(s, {}).get("family") in ev.HELD_OUT_FAMILIES]
    if held_out:
        parser.error(f"{', '.join(held_out)}: held-out families are for testing only")
    if args.seed + args.episodes > ev.TEST_SEED:
        parser.error(f"seeds {args.seed}+ reach the test range ({ev.TEST_SEED}+)")
    code = ev.git_commit()
    result = diagnose(
        args.model, sets, args.seed, args.episodes, turn_hysteresis=args.turn_hysteresis
    )
    if args.json:
        payload = {
            "command": ["python", "-m", "training.stalls", *(argv or sys.argv[1:])],
            "code": code,
            **result,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
