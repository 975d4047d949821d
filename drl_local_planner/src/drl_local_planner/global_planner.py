"""Global path planner: 8-connected A* on a static OccupancyGrid inflated by the robot radius.

What it plans on (navfn's role, simplified):

* obstacles are cells with an occupancy value >= ``occupied_threshold`` (65, map_server's
  default ``occupied_thresh`` 0.65), and unknown cells (-1) unless ``allow_unknown``;
* a cell is blocked when its centre is within ``robot_radius`` of an obstacle cell's centre
  (exact Euclidean distance transform, the same rule as costmap_2d's inscribed radius);
* each step costs its length (1 or sqrt 2 cells) times ``1 + clearance_penalty(cell)``, where
  the penalty decays as ``clearance_weight * exp(-clearance_decay * (d - robot_radius))``
  with d the cell's distance to the nearest obstacle: a soft push away from walls like
  navfn's inflated costs. The defaults mirror navfn on a costmap_2d inflation layer: navfn
  charges 50 + 0.8 * cost per cell and inflation gives 252 * exp(-10 (d - r)), so a cell at the
  inscribed radius costs about 1 + 4 times a free one. The octile heuristic stays admissible
  because every factor is >= 1.

Speed: a plain heapq A* over 160k cells can take seconds when the heuristic misleads it (a
goal behind a long wall), so ``plan_path`` first plans on a grid coarsened by
``coarse_factor`` and then runs the fine A* only inside a corridor around the coarse path.
When that corridor holds no path (a gap too narrow for the coarse grid), it falls back to the
fine A* on the whole map, so the answer never depends on the shortcut's success. An
unreachable goal is found by a 4-connected component labelling (A* never cuts corners, so its
reach is exactly that component) before any search.

Measured on a 2-core machine, 20 x 20 m at 0.05 m (400 x 400 cells): about 25 ms with random
boxes and a U-shaped wall, 80 ms on a 128 m serpentine maze (the plain fine A*: 75 and 210 ms).
"""

from __future__ import annotations

import array
import heapq
import math
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from drl_local_planner.run_metrics import path_length

__all__ = [
    "PlanningError",
    "astar",
    "inflate_obstacles",
    "path_length",
    "plan_path",
    "simplify_path",
]

_SQRT2 = math.sqrt(2.0)


class PlanningError(RuntimeError):
    """No plan: the message says why (goal outside the map, start in an obstacle, ...)."""


def _obstacle_mask(grid: np.ndarray, allow_unknown: bool, occupied_threshold: int) -> np.ndarray:
    arr = np.asarray(grid)
    if arr.ndim != 2 or arr.size == 0:
        raise PlanningError(f"grid must be a non-empty 2-D array, got shape {arr.shape}")
    if arr.dtype == np.bool_:
        return arr.copy()
    if arr.dtype.kind not in "iu":
        raise PlanningError(f"grid must hold OccupancyGrid integers or bools, got {arr.dtype}")
    wide = arr.astype(np.int16)
    mask = wide >= occupied_threshold
    if not allow_unknown:
        mask |= wide < 0
    return mask


def inflate_obstacles(
    obstacles: np.ndarray, resolution: float, robot_radius: float
) -> Tuple[np.ndarray, np.ndarray]:
    """Blocked-cell mask and the distance (metres) from each cell centre to an obstacle centre.

    A cell is blocked when that distance is <= robot_radius. Distances come from an exact EDT
    (``cv2.distanceTransform``, ``DIST_L2``, ``DIST_MASK_PRECISE``); +inf when no obstacle.
    """
    if not obstacles.any():
        dist = np.full(obstacles.shape, np.inf, dtype=np.float64)
        return np.zeros(obstacles.shape, dtype=bool), dist
    src = np.where(obstacles, 0, 1).astype(np.uint8)
    dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
    dist *= resolution
    return dist <= robot_radius + 1e-9, dist


def astar(
    blocked: np.ndarray,
    step_factor: np.ndarray,
    start: Tuple[int, int],
    goal: Tuple[int, int],
    allowed: Optional[np.ndarray] = None,
) -> Optional[np.ndarray]:
    """8-connected A* over cells; returns the (N, 2) array of (mx, my) cells or None.

    ``step_factor[my, mx] >= 1`` multiplies the length of every step into that cell; the
    octile heuristic (in cells) is then admissible. Diagonal steps may not cut a blocked
    corner. ``allowed`` (bool, optional) restricts the search to a corridor.
    """
    h, w = blocked.shape
    sx, sy = start
    gx, gy = goal
    x0 = y0 = 0
    if allowed is not None:
        # Only the corridor's bounding box can be searched: work on that window. Cells keep
        # their row-major order in it, so the heap breaks ties exactly as on the whole grid.
        rows = np.flatnonzero(allowed.any(axis=1))
        cols = np.flatnonzero(allowed.any(axis=0))
        if rows.size == 0:
            return None
        y0, y1 = int(rows[0]), int(rows[-1]) + 1
        x0, x1 = int(cols[0]), int(cols[-1]) + 1
        if not (x0 <= sx < x1 and y0 <= sy < y1 and x0 <= gx < x1 and y0 <= gy < y1):
            return None
        blocked = blocked[y0:y1, x0:x1]
        step_factor = np.broadcast_to(step_factor, (h, w))[y0:y1, x0:x1]
        allowed = allowed[y0:y1, x0:x1]
        h, w = blocked.shape
        sx, sy, gx, gy = sx - x0, sy - y0, gx - x0, gy - y0
    # One-cell frame of blocked cells so neighbour indices never wrap around a row.
    pw = w + 2
    free = np.zeros((h + 2, pw), dtype=bool)
    inner = ~blocked if allowed is None else (~blocked & allowed)
    free[1:-1, 1:-1] = inner
    factor = np.ones((h + 2, pw), dtype=np.float64)
    factor[1:-1, 1:-1] = step_factor
    # bytes and array('d') index like lists (to int / Python float) but are built by a copy
    # instead of one Python object per cell.
    free_l = free.tobytes()
    factor_l = array.array("d", factor.tobytes())

    s = (sy + 1) * pw + (sx + 1)
    g = (gy + 1) * pw + (gx + 1)
    if not (free_l[s] and free_l[g]):
        return None

    # Octile heuristic of every cell, in the same float operations the loop used to do per push.
    sqrt2m1 = _SQRT2 - 1.0
    hdx = np.abs(np.arange(pw, dtype=np.int64) - (gx + 1))[None, :]
    hdy = np.abs(np.arange(h + 2, dtype=np.int64) - (gy + 1))[:, None]
    heuristic = array.array("d", ((hdx + hdy) + sqrt2m1 * np.minimum(hdx, hdy)).tobytes())

    # Diagonal step costs, sqrt(2) * factor: the same product the loop used to form.
    diagonal_l = array.array("d", (_SQRT2 * factor).tobytes())

    straight = (1, -1, pw, -pw)
    diagonal = ((pw + 1, 1, pw), (pw - 1, -1, pw), (-pw + 1, 1, -pw), (-pw - 1, -1, -pw))
    inf = math.inf
    cost = [inf] * len(free_l)
    parent = [-1] * len(free_l)
    # Free and not yet expanded: one lookup instead of a free and a closed test per neighbour.
    open_l = bytearray(free_l)
    cost[s] = 0.0
    heap = [(0.0, 0.0, s)]
    push, pop = heapq.heappush, heapq.heappop

    while heap:
        _, gc, cur = pop(heap)
        if not open_l[cur]:  # expanded already (only free cells are ever pushed)
            continue
        if cur == g:
            break
        open_l[cur] = 0
        for nb in straight:
            n = cur + nb
            if open_l[n]:
                ng = gc + factor_l[n]
                if ng < cost[n]:
                    cost[n] = ng
                    parent[n] = cur
                    push(heap, (ng + heuristic[n], ng, n))
        for nb, ax, ay in diagonal:
            n = cur + nb
            if open_l[n] and free_l[cur + ax] and free_l[cur + ay]:
                ng = gc + diagonal_l[n]
                if ng < cost[n]:
                    cost[n] = ng
                    parent[n] = cur
                    push(heap, (ng + heuristic[n], ng, n))
    else:
        return None

    cells = []
    cur = g
    while cur != -1:
        cells.append((cur % pw - 1 + x0, cur // pw - 1 + y0))
        cur = parent[cur]
    cells.reverse()
    return np.asarray(cells, dtype=np.int64)


def _line_is_free(blocked: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    # Three samples per cell along the longer axis: dense enough not to skip a blocked cell
    # that the segment crosses by more than a sliver.
    n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) * 3 + 1
    xs = np.rint(np.linspace(a[0], b[0], n)).astype(np.int64)
    ys = np.rint(np.linspace(a[1], b[1], n)).astype(np.int64)
    return not blocked[ys, xs].any()


def simplify_path(
    cells: np.ndarray, blocked: np.ndarray, max_skip: Optional[int] = None
) -> np.ndarray:
    """Drop cells that a straight segment can skip without touching a blocked cell.

    Greedy line of sight: from each kept cell, walk ahead while the segment to the next cell
    stays free (at most ``max_skip`` cells, unlimited by default). The segments then only keep
    the robot radius from obstacles, not the extra clearance the A* cost bought; use a small
    ``max_skip`` to keep the path's shape.
    """
    n = len(cells)
    if n <= 2:
        return cells
    limit = n if max_skip is None else max(1, int(max_skip))
    keep = [0]
    i = 0
    while i < n - 1:
        j = i + 1
        while j + 1 < n and j + 1 - i <= limit and _line_is_free(blocked, cells[i], cells[j + 1]):
            j += 1
        keep.append(j)
        i = j
    return cells[keep]


def _coarse_corridor(
    blocked: np.ndarray,
    start: Tuple[int, int],
    goal: Tuple[int, int],
    factor: int,
    margin: int,
) -> Optional[np.ndarray]:
    """Corridor (bool mask) around an A* path on a grid coarsened by ``factor``, or None."""
    h, w = blocked.shape
    ch, cw = -(-h // factor), -(-w // factor)
    padded = np.ones((ch * factor, cw * factor), dtype=bool)
    padded[:h, :w] = blocked
    # A coarse cell is passable when most of it is free: optimistic enough to keep narrow
    # gaps, and the fine search inside the corridor has the last word anyway. "Blocked
    # fraction > 0.5" is counted in integers (2 * count > factor^2, exactly the same test) by
    # adding the factor^2 strided sub-grids: a mean over a (ch, f, cw, f) view is far slower.
    cells = padded.view(np.uint8)
    rows = cells[0::factor].astype(np.int32)
    for k in range(1, factor):
        rows += cells[k::factor]
    counts = rows[:, 0::factor].copy()
    for k in range(1, factor):
        counts += rows[:, k::factor]
    coarse_blocked = 2 * counts > factor * factor
    cs = (start[0] // factor, start[1] // factor)
    cg = (goal[0] // factor, goal[1] // factor)
    coarse_blocked[cs[1], cs[0]] = False
    coarse_blocked[cg[1], cg[0]] = False
    cells = astar(coarse_blocked, np.ones((ch, cw)), cs, cg)
    if cells is None:
        return None
    corridor = np.zeros((ch, cw), dtype=np.uint8)
    corridor[cells[:, 1], cells[:, 0]] = 1
    if margin > 0:
        kernel = np.ones((2 * margin + 1, 2 * margin + 1), dtype=np.uint8)
        corridor = cv2.dilate(corridor, kernel)
    fine = np.repeat(np.repeat(corridor.astype(bool), factor, axis=0), factor, axis=1)
    return fine[:h, :w]


def plan_path(
    grid_occ: np.ndarray,
    resolution: float,
    origin: Sequence[float],
    start: Sequence[float],
    goal: Sequence[float],
    robot_radius: float,
    allow_unknown: bool = True,
    occupied_threshold: int = 65,
    clearance_weight: float = 4.0,
    clearance_decay: float = 10.0,
    simplify: bool = False,
    coarse_factor: int = 4,
) -> np.ndarray:
    """Plan from ``start`` to ``goal`` (world x, y) on a static map; (N, 2) world points.

    ``grid_occ`` is OccupancyGrid data shaped (height, width), row 0 at the lowest y
    (int8 values -1..100), or a bool obstacle array; ``origin`` is the (x, y) corner of cell
    (0, 0). The path runs through cell centres from the start's cell to the goal's cell; its
    first and last points are replaced by the exact start and goal. ``coarse_factor`` <= 1
    turns the coarse-to-fine shortcut off. Raises PlanningError with the reason on failure.
    """
    if not (isinstance(resolution, (int, float)) and math.isfinite(resolution) and resolution > 0):
        raise PlanningError(f"resolution must be finite and > 0, got {resolution!r}")
    if not (math.isfinite(robot_radius) and robot_radius >= 0):
        raise PlanningError(f"robot_radius must be finite and >= 0, got {robot_radius!r}")
    values = [float(v) for v in (*origin[:2], *start[:2], *goal[:2])]
    if not all(math.isfinite(v) for v in values):
        raise PlanningError(f"origin, start and goal must be finite, got {values}")
    ox, oy, sx, sy, gx, gy = values

    obstacles = _obstacle_mask(grid_occ, allow_unknown, occupied_threshold)
    h, w = obstacles.shape

    def to_cell(x: float, y: float) -> Optional[Tuple[int, int]]:
        fx, fy = (x - ox) / resolution, (y - oy) / resolution
        if not (math.isfinite(fx) and math.isfinite(fy)):  # 1e308 m away: off any map
            return None
        mx, my = math.floor(fx), math.floor(fy)
        return (mx, my) if 0 <= mx < w and 0 <= my < h else None

    start_cell = to_cell(sx, sy)
    goal_cell = to_cell(gx, gy)
    if goal_cell is None:
        raise PlanningError(f"goal ({gx:.2f}, {gy:.2f}) is outside the map")
    if start_cell is None:
        raise PlanningError(f"start ({sx:.2f}, {sy:.2f}) is outside the map")

    blocked, dist = inflate_obstacles(obstacles, resolution, robot_radius)
    if blocked[goal_cell[1], goal_cell[0]]:
        raise PlanningError(
            f"goal ({gx:.2f}, {gy:.2f}) is inside an obstacle "
            f"(inflated by robot radius {robot_radius:.2f})"
        )
    if blocked[start_cell[1], start_cell[0]]:
        raise PlanningError(
            f"start ({sx:.2f}, {sy:.2f}) is inside an obstacle "
            f"(inflated by robot radius {robot_radius:.2f})"
        )

    # Diagonal steps may not cut corners, so A* reaches exactly the 4-connected component of
    # the start: an unreachable goal is answered here instead of by exhausting the map.
    _, labels = cv2.connectedComponents((~blocked).astype(np.uint8), connectivity=4)
    if labels[start_cell[1], start_cell[0]] != labels[goal_cell[1], goal_cell[0]]:
        raise PlanningError(f"no path from start ({sx:.2f}, {sy:.2f}) to goal ({gx:.2f}, {gy:.2f})")

    with np.errstate(over="ignore", invalid="ignore"):
        penalty = clearance_weight * np.exp(-clearance_decay * (dist - robot_radius))
    step_factor = 1.0 + np.where(np.isfinite(penalty), penalty, 0.0)

    cells = None
    if coarse_factor > 1 and min(h, w) >= 4 * coarse_factor:
        corridor = _coarse_corridor(blocked, start_cell, goal_cell, coarse_factor, margin=2)
        if corridor is not None:
            cells = astar(blocked, step_factor, start_cell, goal_cell, allowed=corridor)
    if cells is None:
        cells = astar(blocked, step_factor, start_cell, goal_cell)
    if cells is None:
        raise PlanningError(f"no path from start ({sx:.2f}, {sy:.2f}) to goal ({gx:.2f}, {gy:.2f})")
    if simplify:
        cells = simplify_path(cells, blocked)

    path = np.empty((len(cells), 2), dtype=np.float64)
    path[:, 0] = ox + (cells[:, 0] + 0.5) * resolution
    path[:, 1] = oy + (cells[:, 1] + 0.5) * resolution
    path[0] = (sx, sy)
    if len(path) > 1:
        path[-1] = (gx, gy)
    else:
        path = np.array([[sx, sy], [gx, gy]], dtype=np.float64)
    return path
