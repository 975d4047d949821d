"""Left-right mirror augmentation of replay minibatches (``d3qn: {mirror: FRACTION}``).

A world seen in a mirror (y -> -y in the robot frame) is as good a world as the one the robot
met, and its transitions are as true: the same dynamics, the same reward (progress, clearance
and |dw| do not care about the side), the same outcome. So each sampled transition can also
teach the mirrored one, for free: the egocentric maps flipped left for right, the local goal's
y and the turn rate w negated, the action replaced by its mirror (v, -w). The paper's action
table is symmetric (w in -0.9 .. 0.9), so every action has one.

What is mirrored, with the observation's layout (drl_local_planner.observation): map columns
are y (column 0 is the far left, the robot sits at column ``centre``), so column c becomes
column ``2 * centre - c``; the one column with no source inside the window (the far left,
mirrored from beyond the right edge) is ``unknown_value``, as everything outside the window
is. The vector is (goal x, goal y, v, w): y and w change sign.

It needs a footprint that is its own mirror image (a circle, or a polygon symmetric about x);
the observation draws the footprint into the maps.
"""

from __future__ import annotations

import numpy as np

from drl_local_planner.actions import ActionTable
from drl_local_planner.observation import ObservationConfig
from training.replay import Batch, quantize

__all__ = ["LeftRightMirror", "MirrorError"]

_GOAL_Y, _W = 1, 3
"""Indices of the observation vector (goal x, goal y, v, w) that change sign."""


class MirrorError(ValueError):
    """The action table or footprint has no mirror image."""


def _mirrored_action_index(table: ActionTable) -> np.ndarray:
    """index -> index of the same v with -w; MirrorError names a w without its -w."""
    w_values = [float(w) for w in table.w_values]
    w_mirror = []
    for w in w_values:
        matches = [j for j, other in enumerate(w_values) if abs(other + w) <= 1e-9]
        if not matches:
            raise MirrorError(
                f"the action table is not left-right symmetric: w={w} has no -w in "
                f"{w_values}; mirror augmentation needs one"
            )
        w_mirror.append(matches[0])
    n_w = len(w_values)
    return np.array(
        [i_v * n_w + w_mirror[i_w] for i_v in range(len(table.v_values)) for i_w in range(n_w)],
        dtype=np.int64,
    )


def _check_footprint(cfg: ObservationConfig) -> None:
    if cfg.footprint is None:
        return  # a circle
    points = {(round(x, 9), round(y, 9)) for x, y in cfg.footprint}
    mirrored = {(round(x, 9), round(-y, 9)) for x, y in cfg.footprint}
    if points != mirrored:
        raise MirrorError(
            f"the footprint {cfg.footprint} is not symmetric about the robot's x axis: the "
            "mirrored maps would draw another robot; mirror augmentation needs a symmetric one"
        )


class LeftRightMirror:
    """Mirrors observations, actions and replay minibatches of one observation layout and
    action table."""

    def __init__(self, table: ActionTable, cfg: ObservationConfig) -> None:
        _check_footprint(cfg)
        self.action_index = _mirrored_action_index(table)
        columns = 2 * cfg.centre - np.arange(cfg.size)
        self._inside = (columns >= 0) & (columns < cfg.size)
        self._source = np.clip(columns, 0, cfg.size - 1)
        self._unknown = float(cfg.unknown_value)

    def maps(self, maps: np.ndarray) -> np.ndarray:
        """(..., S, S) maps with their columns (y) mirrored; float or quantized uint8."""
        out = maps[..., self._source].copy()
        fill = quantize(np.float32(self._unknown)) if maps.dtype == np.uint8 else self._unknown
        out[..., ~self._inside] = fill
        return out

    @staticmethod
    def vector(vector: np.ndarray) -> np.ndarray:
        """(..., 4) vectors (goal x, goal y, v, w) with goal y and w negated."""
        out = np.array(vector, copy=True)
        out[..., _GOAL_Y] = -out[..., _GOAL_Y]
        out[..., _W] = -out[..., _W]
        return out

    def actions(self, actions: np.ndarray) -> np.ndarray:
        return self.action_index[np.asarray(actions, dtype=np.int64)]

    def batch(self, batch: Batch, rows: np.ndarray) -> Batch:
        """A copy of ``batch`` whose ``rows`` (bool (B,)) are mirrored; rewards, flags,
        discounts, weights and slot indices stay (they do not depend on the side)."""
        if not rows.any():
            return batch

        def mix(array: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
            out = np.array(array, copy=True)
            out[rows] = mirrored
            return out

        return batch._replace(
            maps=mix(batch.maps, self.maps(batch.maps[rows])),
            vector=mix(batch.vector, self.vector(batch.vector[rows])),
            actions=mix(batch.actions, self.actions(batch.actions[rows])),
            next_maps=mix(batch.next_maps, self.maps(batch.next_maps[rows])),
            next_vector=mix(batch.next_vector, self.vector(batch.next_vector[rows])),
        )

    def augment(self, batch: Batch, fraction: float, rng: np.random.Generator) -> Batch:
        """``batch`` with ``round(fraction * B)`` rows, drawn by ``rng``, mirrored."""
        size = len(batch.actions)
        count = round(fraction * size)
        if count <= 0:
            return batch
        rows = np.zeros(size, dtype=bool)
        rows[rng.choice(size, size=count, replace=False)] = True
        return self.batch(batch, rows)
