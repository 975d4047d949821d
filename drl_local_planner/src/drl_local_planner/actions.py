"""The discrete action table: which (v, w) command each Q-value index stands for.

Index order is **v-major**: ``index = i_v * len(w_values) + i_w``. With the paper's table
(v in {0, 0.2, 0.4, 0.6} m/s, w in {-0.9, ..., 0.9} rad/s) index 0 is (0.0, -0.9), index 3
is (0.0, 0.0), index 7 is (0.2, -0.9) and index 27 is (0.6, 0.9).

The table travels inside every checkpoint (``to_dict``/``from_dict``) so a policy can never
be driven with a table other than the one it was trained with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Tuple

import numpy as np

from box2d_sim.config import load_dataclass

__all__ = [
    "PAPER_V_VALUES",
    "PAPER_W_VALUES",
    "ActionTable",
    "ActionTableError",
]

PAPER_V_VALUES: Tuple[float, ...] = (0.0, 0.2, 0.4, 0.6)
"""Translational speeds of the paper, m/s (no reverse: the laser does not see behind)."""

PAPER_W_VALUES: Tuple[float, ...] = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
"""Rotational speeds of the paper, rad/s (positive = counter-clockwise, REP 103)."""


class ActionTableError(ValueError):
    """An action table is malformed, or an index is outside it."""


def _float_list(values: Any, name: str) -> List[float]:
    try:
        out = [float(x) for x in values]
    except (TypeError, ValueError) as exc:
        raise ActionTableError(f"{name} must be a list of numbers: {exc}") from None
    if not out:
        raise ActionTableError(f"{name} must not be empty")
    if not all(math.isfinite(x) for x in out):
        raise ActionTableError(f"{name} must be finite, got {out}")
    if len(set(out)) != len(out):
        raise ActionTableError(f"{name} has duplicate values: {out}")
    return out


@dataclass(frozen=True)
class ActionTable:
    """Cartesian product of translational and rotational speeds, v-major."""

    v_values: List[float] = field(default_factory=lambda: list(PAPER_V_VALUES))
    """Translational speeds, m/s."""
    w_values: List[float] = field(default_factory=lambda: list(PAPER_W_VALUES))
    """Rotational speeds, rad/s."""

    def __post_init__(self) -> None:
        # frozen: write the normalised lists through object.__setattr__
        object.__setattr__(self, "v_values", _float_list(self.v_values, "v_values"))
        object.__setattr__(self, "w_values", _float_list(self.w_values, "w_values"))

    def __len__(self) -> int:
        return len(self.v_values) * len(self.w_values)

    @property
    def n_actions(self) -> int:
        return len(self)

    def as_array(self) -> np.ndarray:
        """All actions as float64 ``(n_actions, 2)`` rows of (v, w), in index order."""
        v = np.repeat(np.asarray(self.v_values, dtype=np.float64), len(self.w_values))
        w = np.tile(np.asarray(self.w_values, dtype=np.float64), len(self.v_values))
        return np.stack([v, w], axis=1)

    def __getitem__(self, index: int) -> Tuple[float, float]:
        return self.command(index)

    def command(self, index: int) -> Tuple[float, float]:
        """(v, w) of action ``index``."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise ActionTableError(f"action index must be an integer, got {index!r}")
        i = int(index)
        if not 0 <= i < len(self):
            raise ActionTableError(f"action index {i} outside 0..{len(self) - 1}")
        i_v, i_w = divmod(i, len(self.w_values))
        return self.v_values[i_v], self.w_values[i_w]

    def nearest(self, v: float, w: float) -> int:
        """Index of the action nearest (v, w), each axis scaled by its largest magnitude (so
        0.1 m/s and 0.15 rad/s weigh alike on the paper's table); ties go to the lower index."""
        table = self.as_array()
        scale = np.maximum(np.abs(table).max(axis=0), 1e-9)
        d = (((table - np.array([float(v), float(w)])) / scale) ** 2).sum(axis=1)
        return int(np.argmin(d))

    def index_of(self, v: float, w: float, tol: float = 1e-9) -> int:
        """Index of the action (v, w); raises if it is not in the table."""
        for i_v, tv in enumerate(self.v_values):
            if abs(tv - v) <= tol:
                for i_w, tw in enumerate(self.w_values):
                    if abs(tw - w) <= tol:
                        return i_v * len(self.w_values) + i_w
        raise ActionTableError(f"({v}, {w}) is not in the action table")

    def to_dict(self) -> Dict[str, Any]:
        return {"v_values": list(self.v_values), "w_values": list(self.w_values)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "action_table") -> ActionTable:
        """From a checkpoint header: both lists must be stated (a stored table that fell back
        to the defaults would hide which actions a network was trained on)."""
        table = load_dataclass(cls, data, where, error=ActionTableError)
        missing = sorted({"v_values", "w_values"} - set(data))
        if missing:
            raise ActionTableError(f"{where}.{missing[0]}: required key is missing")
        return table
