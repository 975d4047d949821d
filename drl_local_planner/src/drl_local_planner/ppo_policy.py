"""The PPO scan policy as a planner a robot can run (the paper's Table 2 "PPO" baseline,
after Long et al. 2018; trained by ``training.ppo``).

Observation: the last ``history`` scans, min-pooled to ``beams`` beams, misses set to
``range_max``, divided by ``range_max``; plus the local goal on the global plan as polar
(distance, angle) and the robot's (v, w). Network: Conv1d(3->32, k5, s2) -> Conv1d(32->32,
k3, s2) -> FC 256 -> concat (goal, velocity) -> FC 128 -> logits over the 28 actions of the
D3QN's action table, and a value head. Greedy at run time. Needs torch.
"""

from __future__ import annotations

import math
import os
from collections import deque
from typing import Any, Deque, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from drl_local_planner.actions import ActionTable
from drl_local_planner.local_planner import Decision, LocalPlanner, PlannerInputs
from drl_local_planner.observation import ObservationError, local_goal

__all__ = [
    "CHECKPOINT_FORMAT",
    "PPOPlanner",
    "ScanHistory",
    "ScanPolicyNet",
    "goal_velocity_vector",
    "load_scan_policy",
    "preprocess_scan",
]

CHECKPOINT_FORMAT = "ppo-scan-v1"


def preprocess_scan(ranges: np.ndarray, range_max: float, beams: int) -> np.ndarray:
    """float32 (beams,) in [0, 1]: non-finite -> range_max, min-pool to ``beams``, / range_max.

    ``len(ranges)`` must be a multiple of ``beams`` (each output beam is the nearest return of
    its group of neighbouring beams, so a thin obstacle is never pooled away).
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    if range_max <= 0 or not math.isfinite(range_max):
        raise ValueError(f"range_max must be finite and > 0, got {range_max}")
    if beams < 1 or r.size % beams:
        raise ValueError(f"{r.size} beams cannot be min-pooled to {beams}")
    r = np.nan_to_num(r, nan=range_max, posinf=range_max, neginf=0.0)
    r = np.clip(r, 0.0, range_max)
    pooled = r.reshape(beams, -1).min(axis=1)
    return (pooled / range_max).astype(np.float32)


class ScanHistory:
    """The last ``history`` scan frames of one episode, oldest first.

    After :meth:`reset` the first frame fills the whole history ([f0, f0, f0], then
    [f0, f0, f1], ...), as the map observation's ``ObservationBuilder`` does.
    """

    def __init__(self, history: int = 3, beams: int = 90) -> None:
        self.history = int(history)
        self.beams = int(beams)
        self._frames: Deque[np.ndarray] = deque(maxlen=self.history)

    def reset(self) -> None:
        self._frames.clear()

    def __len__(self) -> int:
        return len(self._frames)

    def push(self, frame: Optional[np.ndarray]) -> np.ndarray:
        """Append ``frame`` (None: no new scan this step, repeat the newest) -> (history, beams)."""
        if frame is None:
            # No scan since the last step: keep the newest (nothing at all yet: free space).
            frame = self._frames[-1] if self._frames else np.ones(self.beams, np.float32)
        frame = np.asarray(frame, dtype=np.float32)
        if frame.shape != (self.beams,):
            raise ValueError(f"scan frame must have shape ({self.beams},), got {frame.shape}")
        if not self._frames:
            self._frames.extend([frame] * self.history)
        else:
            self._frames.append(frame)
        return np.stack(self._frames, axis=0)


def goal_velocity_vector(
    plan: np.ndarray, pose: Sequence[float], velocity: Sequence[float], lookahead: float
) -> np.ndarray:
    """float32 (goal distance, goal angle, v, w): the local goal in polar robot coordinates."""
    gx, gy = local_goal(plan, pose, lookahead)
    v, w = velocity
    return np.array([math.hypot(gx, gy), math.atan2(gy, gx), v, w], dtype=np.float32)


def _layer(module: nn.Module, gain: float) -> nn.Module:
    nn.init.orthogonal_(module.weight, gain)
    nn.init.zeros_(module.bias)
    return module


class ScanPolicyNet(nn.Module):
    """Long et al.'s 1-D conv trunk; categorical policy logits and a state value."""

    def __init__(self, beams: int = 90, history: int = 3, vector: int = 4, n_actions: int = 28):
        super().__init__()
        self.arch = {"beams": beams, "history": history, "vector": vector, "n_actions": n_actions}
        relu = math.sqrt(2.0)
        self.conv = nn.Sequential(
            _layer(nn.Conv1d(history, 32, kernel_size=5, stride=2), relu),
            nn.ReLU(),
            _layer(nn.Conv1d(32, 32, kernel_size=3, stride=2), relu),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, history, beams)).shape[1]
        self.scan_fc = nn.Sequential(_layer(nn.Linear(flat, 256), relu), nn.ReLU())
        self.joint_fc = nn.Sequential(_layer(nn.Linear(256 + vector, 128), relu), nn.ReLU())
        self.policy = _layer(nn.Linear(128, n_actions), 0.01)
        self.value = _layer(nn.Linear(128, 1), 1.0)

    def forward(
        self, scan: torch.Tensor, vector: torch.Tensor
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(logits (B, n_actions), value (B,)) for scans (B, history, beams), vectors (B, 4)."""
        h = self.scan_fc(self.conv(scan))
        h = self.joint_fc(torch.cat([h, vector], dim=1))
        return self.policy(h), self.value(h).squeeze(-1)


def load_scan_policy(path: Union[str, os.PathLike]) -> Tuple[ScanPolicyNet, Dict[str, Any]]:
    """(network in eval mode, the checkpoint's training config) of a ``training.ppo`` file."""
    try:
        data = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(
            f"{os.fspath(path)}: not a readable PPO checkpoint ({type(exc).__name__}: "
            f"{first_line[:120]})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{os.fspath(path)}: not a PPO checkpoint ({CHECKPOINT_FORMAT})")
    arch = data["arch"]
    net = ScanPolicyNet(arch["beams"], arch["history"], arch["vector"], arch["n_actions"])
    try:
        net.load_state_dict(data["state_dict"])
    except RuntimeError as exc:
        raise ValueError(f"{os.fspath(path)}: network does not match its arch: {exc}") from None
    return net.eval(), dict(data["config"])


class PPOPlanner(LocalPlanner):
    """The greedy (or sampled) PPO scan policy over the D3QN's action table."""

    name = "ppo"
    needs_scan = True

    def __init__(
        self,
        net: ScanPolicyNet,
        lookahead: float = 2.0,
        deterministic: bool = True,
        action_table: Optional[ActionTable] = None,
    ) -> None:
        self.net = net.eval()
        self.lookahead = float(lookahead)
        self.deterministic = deterministic
        self.actions = action_table or ActionTable()
        self.scans = ScanHistory(net.arch["history"], net.arch["beams"])

    @classmethod
    def from_checkpoint(cls, path: Union[str, os.PathLike], deterministic: bool = True):
        net, config = load_scan_policy(path)
        return cls(net, float(config.get("lookahead", 2.0)), deterministic)

    def reset(self, goal: Sequence[float], plan: np.ndarray) -> None:
        self.scans.reset()

    def observe(self, inputs: PlannerInputs) -> Dict[str, np.ndarray]:
        scan = inputs.scan
        frame = (
            None
            if scan is None
            else preprocess_scan(scan.ranges, float(scan.range_max), self.scans.beams)
        )
        vector = goal_velocity_vector(
            inputs.plan, inputs.robot_pose, inputs.velocity, self.lookahead
        )
        return {"scan": self.scans.push(frame), "vector": vector}

    def action(self, observation: Dict[str, np.ndarray]) -> int:
        """Action index for one scan observation (greedy, or sampled if not deterministic)."""
        scan = torch.as_tensor(observation["scan"], dtype=torch.float32)[None]
        vector = torch.as_tensor(observation["vector"], dtype=torch.float32)[None]
        with torch.no_grad():
            logits, _ = self.net(scan, vector)
        if self.deterministic:
            return int(torch.argmax(logits, dim=1))
        return int(torch.distributions.Categorical(logits=logits).sample())

    def decide(self, inputs: PlannerInputs) -> Decision:
        if inputs.scan is None:
            return Decision(command=(0.0, 0.0), reasons=["ppo: no laser scan"])
        try:
            observation = self.observe(inputs)
        except (ObservationError, ValueError) as err:
            return Decision(command=(0.0, 0.0), reasons=[f"ppo observation: {err}"])
        action = self.action(observation)
        v, w = self.actions.command(action)
        return Decision(
            command=(float(v), float(w)),
            action=action,
            local_goal=None,
            checks={"ppo scan": observation["scan"], "ppo vector": observation["vector"]},
        )
