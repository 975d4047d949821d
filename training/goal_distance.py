"""Distance to the goal through free space: the potential of the path-progress reward.

Why: the paper's progress term pays for getting closer to the goal in a straight line. Behind
a wall (a U-trap, a door off a corridor) the way to the goal first leads away from it, so each
step of the detour is paid for, and the straight-line distance is smallest where the robot
should not stay: at the bottom of the trap. That is where the learned planner stalls (RESULTS,
"Why the learned planner stalls": the goal is behind a wall in 74-94 % of the trap stalls).
Measured through free space, the distance falls all along the detour. The reward stays a
potential difference (Ng, Harada and Russell, 1999: shaping by a potential leaves the optimal
policy unchanged), only the potential has no local minimum in a trap any more.

How: fast marching (scikit-fmm) from the goal on the episode's static raster, with the cells
a footprint of the robot's radius cannot reach masked out, as the global planner inflates
them. It runs once per episode (about 10-40 ms on a 10 m arena at 0.05 m). The robot's value
is interpolated bilinearly between cell centres. Cells the wave does not reach (inside an
inflated obstacle, where a grazing robot can stand for a step) take the value of the nearest
reached cell plus the straight distance to it, so the potential is finite and continuous
wherever the robot can be. People are not in the static raster: the potential is the
static world's, as navfn's is.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import cv2
import numpy as np
import skfmm

from drl_local_planner.global_planner import _obstacle_mask, inflate_obstacles

__all__ = ["GoalDistanceField"]


class GoalDistanceField:
    """Free-space distance [m] to one goal from any point of a static map.

    ``grid`` is the static raster (OccupancyGrid values, row 0 at the lowest y; >= 65 is an
    obstacle, as the global planner reads it), ``origin`` the (x, y) corner of cell (0, 0).
    """

    def __init__(
        self,
        grid: np.ndarray,
        resolution: float,
        origin: Sequence[float],
        goal_xy: Sequence[float],
        robot_radius: float,
    ) -> None:
        grid = np.asarray(grid)
        if grid.ndim != 2 or grid.size == 0:
            raise ValueError(f"goal distance: grid must be a non-empty 2-D array, got {grid.shape}")
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ValueError(f"goal distance: resolution must be finite and > 0, got {resolution}")
        self.resolution = float(resolution)
        self.origin = (float(origin[0]), float(origin[1]))
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        height, width = grid.shape
        gx, gy = self._cell_coordinates(self.goal)
        goal_cell = (math.floor(gx + 0.5), math.floor(gy + 0.5))
        if not (0 <= goal_cell[0] < width and 0 <= goal_cell[1] < height):
            raise ValueError(f"goal distance: goal {self.goal} is outside the map")
        # The global planner's reading of the raster: >= 65 is an obstacle, unknown is not.
        obstacles = _obstacle_mask(grid, allow_unknown=True, occupied_threshold=65)
        blocked, _ = inflate_obstacles(obstacles, resolution, robot_radius)
        # The goal's own cell is always a source: the generator places goals where the
        # footprint fits, and a rounding miss of the raster must not lose the episode.
        blocked[goal_cell[1], goal_cell[0]] = False
        self.blocked = blocked
        """Cells the robot's centre cannot reach (obstacles inflated by its radius)."""
        self.field = self._march(blocked, goal_cell)

    def _cell_coordinates(self, xy: Sequence[float]) -> Tuple[float, float]:
        """(x, y) in cell units, cell centres at whole numbers."""
        return (
            (float(xy[0]) - self.origin[0]) / self.resolution - 0.5,
            (float(xy[1]) - self.origin[1]) / self.resolution - 0.5,
        )

    def _march(self, blocked: np.ndarray, goal_cell: Tuple[int, int]) -> np.ndarray:
        phi = np.ones(blocked.shape)
        phi[goal_cell[1], goal_cell[0]] = -1.0
        # The zero contour sits half a cell round the goal's centre; adding that half cell
        # back makes the value the distance from the goal's centre (0 at the goal).
        marched = skfmm.distance(np.ma.MaskedArray(phi, blocked), dx=self.resolution)
        reached = ~np.ma.getmaskarray(marched)
        values = np.where(reached, np.ma.getdata(marched), 0.0) + 0.5 * self.resolution
        values[goal_cell[1], goal_cell[0]] = 0.0
        if reached.all():
            return values
        # Each unreached cell: its nearest reached cell's value plus the distance to it.
        unreached = np.where(reached, 0, 1).astype(np.uint8)
        gap, labels = cv2.distanceTransformWithLabels(
            unreached, cv2.DIST_L2, cv2.DIST_MASK_PRECISE, labelType=cv2.DIST_LABEL_PIXEL
        )
        value_of_label = np.zeros(int(labels.max()) + 1)
        value_of_label[labels[reached]] = values[reached]
        return np.where(reached, values, value_of_label[labels] + gap * self.resolution)

    def distance(self, xy: Sequence[float]) -> float:
        """The free-space distance from ``xy`` to the goal [m]; off the map, the nearest
        edge cell's value plus the straight distance to the map."""
        fx, fy = self._cell_coordinates(xy)
        height, width = self.field.shape
        cx = min(max(fx, 0.0), width - 1.0)
        cy = min(max(fy, 0.0), height - 1.0)
        outside = math.hypot(fx - cx, fy - cy) * self.resolution
        x0 = min(math.floor(cx), width - 2) if width > 1 else 0
        y0 = min(math.floor(cy), height - 2) if height > 1 else 0
        x1, y1 = min(x0 + 1, width - 1), min(y0 + 1, height - 1)
        tx, ty = cx - x0, cy - y0
        f = self.field
        bottom = f[y0, x0] * (1.0 - tx) + f[y0, x1] * tx
        top = f[y1, x0] * (1.0 - tx) + f[y1, x1] * tx
        return float(bottom * (1.0 - ty) + top * ty + outside)
