"""The learned planner: observation builder -> dueling Q-network -> greedy action -> (v, w).

The map history lives here (one per goal, reset by :meth:`D3QNPlanner.reset`), so the
observation the node feeds the network is built exactly as in training. The policy is
anything with ``q_values(Observation) -> (n_actions,)``: ``q_policy.QPolicy`` on the robot,
the trainer's online network during validation.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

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
    ) -> None:
        self.policy = policy
        self.actions = action_table
        self.builder = ObservationBuilder(obs_cfg or ObservationConfig())
        self.metadata = dict(metadata or {})

    @classmethod
    def from_checkpoint(
        cls, path: str, backend: str = "torch", num_threads: Optional[int] = 1
    ) -> D3QNPlanner:
        """The network, observation config and action table a checkpoint carries
        (``checkpoint.CheckpointError`` names a mismatch or a corrupt file)."""
        from drl_local_planner.q_policy import QPolicy

        policy, obs_cfg, actions, metadata = QPolicy.from_checkpoint(
            path, backend=backend, num_threads=num_threads
        )
        metadata.setdefault("path", str(path))
        return cls(policy, actions, obs_cfg, metadata)

    @property
    def trained(self) -> bool:
        return bool(self.metadata.get("trained", True))

    def reset(self, goal: Sequence[float], plan: np.ndarray) -> None:
        self.builder.reset()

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
        action = int(np.argmax(q_values))
        v, w = self.actions.command(action)
        return Decision(
            command=(float(v), float(w)),
            action=action,
            q_values=q_values,
            observation=observation,
            local_goal=observation.goal,
            checks={
                "observation maps": observation.maps,
                "observation vector": observation.vector,
            },
        )
