"""The learned planner: observation builder -> dueling Q-network -> greedy action -> (v, w).

The map history lives here (one per goal, reset by :meth:`D3QNPlanner.reset`), so the
observation the node feeds the network is built exactly as in training. The policy is
anything with ``q_values(Observation) -> (n_actions,)``: ``q_policy.QPolicy`` on the robot,
the trainer's online network during validation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from drl_local_planner.actions import ActionTable
from drl_local_planner.local_planner import Decision, LocalPlanner, PlannerInputs
from drl_local_planner.observation import ObservationBuilder, ObservationConfig, ObservationError

__all__ = ["D3QNPlanner"]


class D3QNPlanner(LocalPlanner):
    """Greedy D3QN over the paper's observation and action table."""

    name = "d3qn"

    def __init__(
        self,
        policy: Any,
        action_table: ActionTable,
        obs_cfg: Optional[ObservationConfig] = None,
        metadata: Optional[Dict[str, Any]] = None,
        turn_hysteresis: float = 0.0,
    ) -> None:
        self.policy = policy
        self.actions = action_table
        self.builder = ObservationBuilder(obs_cfg or ObservationConfig())
        self.metadata = dict(metadata or {})
        if not (np.isfinite(turn_hysteresis) and turn_hysteresis >= 0.0):
            raise ValueError(f"turn_hysteresis must be >= 0, got {turn_hysteresis}")
        # A Q margin: among the actions within it of the best, keep the turn rate closest to
        # the last decision's (0: plain argmax). The network's Q values often tell turn rates
        # apart by less than they tell the best from the worst, so argmax flips w from one
        # extreme to the other; within the margin, the previous turn decides.
        self.turn_hysteresis = float(turn_hysteresis)
        self._previous_w: Optional[float] = None
        self._turn_rates: Tuple[Any, np.ndarray] = (None, np.zeros(0))
        self._commands: Tuple[Any, List[Tuple[float, float]]] = (None, [])

    @classmethod
    def from_checkpoint(
        cls,
        path: str,
        backend: str = "torch",
        num_threads: Optional[int] = 1,
        turn_hysteresis: float = 0.0,
        bf16: bool = False,
    ) -> D3QNPlanner:
        """The network, observation config and action table a checkpoint carries
        (``checkpoint.CheckpointError`` names a mismatch or a corrupt file); ``bf16``: the
        policy runs a bfloat16 copy of the network (``QPolicy``, torch only, opt-in)."""
        from drl_local_planner.q_policy import QPolicy

        policy, obs_cfg, actions, metadata = QPolicy.from_checkpoint(
            path, backend=backend, num_threads=num_threads, bf16=bf16
        )
        metadata.setdefault("path", str(path))
        return cls(policy, actions, obs_cfg, metadata, turn_hysteresis=turn_hysteresis)

    def change_observation(self, **changes: Any) -> None:
        """Build observations with ``changes`` to the checkpoint's ObservationConfig (an
        ablation of an input option, e.g. ``visible_local_goal=True``); history restarts."""
        self.builder = ObservationBuilder(dataclasses.replace(self.builder.cfg, **changes))

    @property
    def trained(self) -> bool:
        return bool(self.metadata.get("trained", True))

    def reset(self, goal: Sequence[float], plan: np.ndarray) -> None:
        self.builder.reset()
        self._previous_w = None

    def _choose(self, q_values: np.ndarray) -> int:
        best = int(np.argmax(q_values))
        if self.turn_hysteresis <= 0.0 or self._previous_w is None:
            return best
        near = np.flatnonzero(q_values >= q_values[best] - self.turn_hysteresis)
        if self._turn_rates[0] is not self.actions:
            # the table's turn rates, built once per table (as_array is 0.1 ms a cycle)
            self._turn_rates = (self.actions, self.actions.as_array()[:, 1])
        w = self._turn_rates[1][near]
        change = np.abs(w - self._previous_w)
        # the smallest change of turn rate, then the highest Q among those
        keep = near[change <= change.min() + 1e-9]
        return int(keep[np.argmax(q_values[keep])])

    def _table_commands(self) -> List[Tuple[float, float]]:
        """(v, w) of every action, built once per table (read every cycle)."""
        if self._commands[0] is not self.actions:
            rows = self.actions.as_array()
            self._commands = (self.actions, [(float(v), float(w)) for v, w in rows])
        return self._commands[1]

    def fallback_sent(self, decision: Decision) -> None:
        # The hysteresis keeps the turn rate that went out, not the one that was blocked.
        self._previous_w = float(decision.command[1])

    def decide(self, inputs: PlannerInputs) -> Decision:
        try:
            observation = self.builder.build(
                inputs.grid,
                inputs.resolution,
                inputs.origin,
                inputs.robot_pose,
                inputs.plan,
                inputs.velocity,
            )
        except ObservationError as err:
            return Decision(command=(0.0, 0.0), reasons=[f"observation: {err}"])
        q_values = np.asarray(self.policy.q_values(observation), dtype=np.float64)
        if not np.all(np.isfinite(q_values)):
            # NaN Q values would make argmax pick action 0 silently: stop instead.
            return Decision(
                command=(0.0, 0.0),
                q_values=q_values,
                observation=observation,
                reasons=["non-finite Q values from the policy"],
            )
        action = self._choose(q_values)
        v, w = self.actions.command(action)
        self._previous_w = float(w)
        # The rest of the table, best Q first: what a safe-action fallback may send instead.
        ranked = [int(a) for a in np.argsort(-q_values, kind="stable") if a != action]
        commands = self._table_commands()
        return Decision(
            command=(float(v), float(w)),
            action=action,
            alternatives=[(a, commands[a]) for a in ranked],
            q_values=q_values,
            observation=observation,
            local_goal=observation.goal,
            checks={
                "observation maps": observation.maps,
                "observation vector": observation.vector,
            },
        )
