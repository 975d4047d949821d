"""World families of the scenario generator: the layouts besides today's random clutter.

Each family is a typed knob set (a dataclass, every range drawn uniformly per world) and a
layout function that adds its static geometry to a walled square arena `[0, a]^2`:

- `posts`: a dense field of thin posts and four-legged tables (table and chair legs);
  every gap between two posts, and between a post and the arena wall, is at least the
  robot's diameter plus `gap_margin`;
- `office`: a corridor (sometimes two, crossing) with rooms on both sides, one door per
  room onto the corridor, some doors between rooms, furniture kept clear of the doors;
- `warehouse`: rows of racks with aisles between them, cross aisles, free aisles along the
  walls, and loose pallets standing against the racks;
- `traps`: a dead end or a narrow passage across the straight line from start to goal (a
  U-trap opening towards the start, or a thick wall with narrow gaps), plus U-traps
  elsewhere.

Layouts only place geometry and draw from the generator they are given; the scenario
generator (`box2d_sim.scenario`) checks the result: the start and goal must lie in one free
component of the configuration space, or it draws a new layout. `traps` draws its start and
goal itself (the trap is placed between them) and returns them as the pair to check.
Office and warehouse layouts are drawn along x and then mirrored about the diagonal x = y
for half of the seeds, so corridors and aisles run either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from box2d_sim.errors import ScenarioError
from box2d_sim.world import World

__all__ = [
    "Layout",
    "OfficeConfig",
    "PostsConfig",
    "TrapsConfig",
    "WarehouseConfig",
    "lay_out_office",
    "lay_out_posts",
    "lay_out_traps",
    "lay_out_warehouse",
]

Range = Tuple[float, float]
Point = Tuple[float, float]
# Candidate positions drawn per post (or per table) at once; the first one that fits is kept.
_POST_CANDIDATES = 64
# Draws of a start, goal and trap before the traps layout gives up (the generator retries).
_TRAP_DRAWS = 100
# Draws per furniture piece, extra U-trap or narrow passage before it is left out.
_PLACEMENT_DRAWS = 30


@dataclass
class PostsConfig:
    """Posts: table and chair legs, bollards, poles (radii and counts drawn per world)."""

    radius: Range = (0.03, 0.15)
    """Post radius [m]; each post, and each table's four legs, draws its own."""
    num_posts: Tuple[int, int] = (30, 90)
    """Single posts per world (fewer where no free spot is found): from a moderate field to
    a dense one (about 1 post per m^2 at 90, 10 m arena)."""
    num_tables: Tuple[int, int] = (2, 6)
    """Four-legged tables per world: legs at the corners of a rectangle."""
    table_size: Range = (0.8, 1.4)
    """Side of a table's leg rectangle [m]."""
    gap_margin: float = 0.1
    """The narrowest gap between two posts (and a post and the wall) is the robot's
    diameter plus this [m]."""


@dataclass
class OfficeConfig:
    """Offices: corridors, rooms with doors, furniture."""

    corridor_width: Range = (1.0, 2.0)
    """Clear width between the corridor walls [m]."""
    door_width: Range = (0.8, 1.0)
    """Clear width of a door [m]."""
    room_width: Range = (2.5, 4.5)
    """Room size along the corridor [m] (rooms are scaled a little to fill the wall)."""
    min_room_depth: float = 2.0
    """Rooms on both sides of the corridor are at least this deep [m]."""
    cross_corridor_prob: float = 0.5
    """Chance of a second corridor across the first (four blocks of rooms instead of two)."""
    connecting_door_prob: float = 0.3
    """Chance that the wall between two neighbouring rooms has a door too."""
    side_door_prob: float = 0.5
    """Chance that a room next to the cross corridor has a door onto it as well."""
    furniture: Tuple[int, int] = (0, 3)
    """Desks and cabinets per room (fewer where they would block a door)."""
    furniture_size: Range = (0.4, 1.4)
    """Side of a piece of furniture [m] (both sides drawn)."""
    wall_thickness: float = 0.1


@dataclass
class WarehouseConfig:
    """Warehouses: rows of racks, aisles, cross aisles, pallets."""

    aisle_width: Range = (1.0, 2.0)
    """Between two rows of racks [m]."""
    rack_depth: Range = (0.8, 1.2)
    """Depth of a row of racks [m]."""
    rack_length: Range = (2.0, 4.0)
    """Length of a rack between two cross aisles [m]."""
    cross_aisle_width: Range = (1.0, 2.0)
    """Between two racks of a row [m]."""
    end_aisle: Range = (1.0, 2.0)
    """Free aisle between the racks and each arena wall [m]."""
    missing_rack_prob: float = 0.1
    """Chance that a rack of the grid is left out."""
    num_pallets: Tuple[int, int] = (2, 6)
    """Loose pallets standing in the aisles against a rack (they may block an aisle)."""
    pallet_size: Range = (0.6, 1.2)
    """Side of a pallet [m] (both sides drawn)."""


@dataclass
class TrapsConfig:
    """Dead ends and narrow passages on the way to the goal."""

    passage_prob: float = 0.5
    """Chance that the obstacle across the way is a wall with narrow passages rather than a
    U-trap."""
    trap_width: Range = (1.0, 2.0)
    """Inside width of a U [m]."""
    trap_depth: Range = (0.8, 1.6)
    """Inside depth of a U [m] (shortened where the goal is too close for it)."""
    extra_traps: Tuple[int, int] = (1, 3)
    """U-traps placed at random besides the one on the way (fewer where none fits)."""
    passage_width: Range = (0.6, 0.8)
    """Clear width of a narrow passage [m]."""
    passage_length: Range = (0.3, 1.2)
    """Thickness of the wall the passages run through [m] (thinner where start or goal
    is close to it)."""
    num_passages: Tuple[int, int] = (1, 2)
    """Passages through the wall."""
    clearance: float = 0.3
    """Free space between the footprint at start or goal and any trap [m]."""
    wall_thickness: float = 0.1


@dataclass
class Layout:
    """What a layout placed: named features in world coordinates (for tests and figures).

    office: `corridors` (x0, y0, x1, y1), `doors` (x, y, width); warehouse: `racks`
    (x0, y0, x1, y1), `aisles` (width), `cross_aisles` (width), `pallets` (x0, y0, x1, y1);
    traps: `traps` (mouth x, y, heading, inside width, inside depth), `passages` (x, y,
    width), `walls_across` (x0, y0, x1, y1); posts: `tables` (x, y, side, side, angle).
    """

    features: Dict[str, List[Tuple[float, ...]]]
    pair: Optional[Tuple[Point, Point]] = None
    """The start and goal the layout was built around (traps), else None."""


class _Builder:
    """Adds boxes and circles to a world under unique names, drawn in a layout frame that
    is optionally mirrored about x = y; records features in world coordinates."""

    def __init__(self, world: World, transpose: bool = False) -> None:
        self.world = world
        self.transpose = transpose
        self.features: Dict[str, List[Tuple[float, ...]]] = {}
        self._count: Dict[str, int] = {}

    def _name(self, kind: str) -> str:
        i = self._count.get(kind, 0)
        self._count[kind] = i + 1
        return f"{kind}_{i}"

    def xy(self, x: float, y: float) -> Point:
        return (float(y), float(x)) if self.transpose else (float(x), float(y))

    def rect_world(self, x0: float, y0: float, x1: float, y1: float) -> Tuple[float, ...]:
        (ax, ay), (bx, by) = self.xy(x0, y0), self.xy(x1, y1)
        return (min(ax, bx), min(ay, by), max(ax, bx), max(ay, by))

    def note(self, key: str, *values: float) -> None:
        self.features.setdefault(key, []).append(tuple(float(v) for v in values))

    def rect(self, kind: str, x0: float, y0: float, x1: float, y1: float) -> None:
        """Axis-aligned box over [x0, x1] x [y0, y1] of the layout frame (empty: nothing)."""
        if x1 - x0 <= 1e-6 or y1 - y0 <= 1e-6:
            return
        wx0, wy0, wx1, wy1 = self.rect_world(x0, y0, x1, y1)
        centre = (0.5 * (wx0 + wx1), 0.5 * (wy0 + wy1))
        self.world.add_box(self._name(kind), centre, (wx1 - wx0, wy1 - wy0))

    def box(self, kind: str, centre: Point, size: Point, angle: float) -> None:
        """A rotated box in world coordinates (layouts that are never mirrored)."""
        self.world.add_box(self._name(kind), (float(centre[0]), float(centre[1])), size, angle)

    def circle(self, kind: str, centre: Point, radius: float) -> None:
        self.world.add_circle(self._name(kind), self.xy(*centre), float(radius))

    def wall(
        self,
        kind: str,
        along: str,
        lo: float,
        hi: float,
        centre: float,
        thickness: float,
        doors: Sequence[Tuple[float, float]] = (),
        feature: str = "doors",
    ) -> None:
        """A wall from `lo` to `hi` along x or y, its centre line at `centre` on the other
        axis, broken by `doors` (centre along the wall, clear width), noted as `feature`."""
        pieces, start = [], lo
        for middle, width in sorted(doors):
            pieces.append((start, middle - 0.5 * width))
            start = middle + 0.5 * width
        pieces.append((start, hi))
        half = 0.5 * thickness
        for a, b in pieces:
            if along == "x":
                self.rect(kind, a, centre - half, b, centre + half)
            else:
                self.rect(kind, centre - half, a, centre + half, b)
        for middle, width in doors:
            point = (middle, centre) if along == "x" else (centre, middle)
            self.note(feature, *self.xy(*point), width)


_ROUNDING = 1e-9
"""Relative slack under which an inverted span is taken for rounding."""


def _uniform(gen: np.random.Generator, span: Range) -> float:
    """A draw from span; a span inverted by rounding alone (bounds computed to meet, e.g. a
    wall as thick as the room between start and goal) is the point it collapsed to. numpy
    raises on any inverted span: a U-trap world did that 246k steps into a training run, and
    ended it."""
    lo, hi = float(span[0]), float(span[1])
    if hi < lo:
        if lo - hi > _ROUNDING * max(1.0, abs(lo)):
            raise ScenarioError(f"cannot draw from the empty range ({lo!r}, {hi!r}): a bug")
        hi = lo
    return float(gen.uniform(lo, hi))


def _count(gen: np.random.Generator, span: Tuple[int, int]) -> int:
    return int(gen.integers(span[0], span[1] + 1))


# --------------------------------------------------------------------------------- posts


def lay_out_posts(
    world: World, arena: float, robot_radius: float, cfg: PostsConfig, gen: np.random.Generator
) -> Layout:
    """Tables first (four legs each), then single posts, each where it keeps every gap."""
    b = _Builder(world)
    gap = 2.0 * robot_radius + cfg.gap_margin
    centres = np.zeros((0, 2))
    radii = np.zeros(0)

    def fits(points: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(K, L) points of K candidates with radii (K, L): True where all L fit."""
        inside = (points - r[..., None] - gap >= 0.0) & (points + r[..., None] + gap <= arena)
        ok = inside.all(axis=(-1, -2)) if points.ndim == 3 else inside.all(axis=-1)
        if radii.size:
            diff = points[..., None, :] - centres
            # Surface distance >= gap, compared squared (no square roots).
            apart = np.einsum("...i,...i->...", diff, diff) >= (r[..., None] + radii + gap) ** 2
            ok &= apart.all(axis=tuple(range(1, apart.ndim)))
        return ok

    for _ in range(_count(gen, cfg.num_tables)):
        n = _POST_CANDIDATES
        middle = gen.uniform(0.0, arena, (n, 2))
        sides = gen.uniform(cfg.table_size[0], cfg.table_size[1], (n, 2))
        angle = gen.uniform(-math.pi, math.pi, n)
        r = gen.uniform(cfg.radius[0], cfg.radius[1], n)
        corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
        local = corners[None] * sides[:, None, :]  # (n, 4, 2)
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        legs = middle[:, None, :] + np.stack(
            [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1
        )
        leg_r = np.repeat(r[:, None], 4, axis=1)
        # Legs of one table keep the gap between themselves too.
        own = sides.min(axis=1) - 2.0 * r >= gap
        ok = np.flatnonzero(fits(legs, leg_r) & own)
        if ok.size == 0:
            continue
        k = int(ok[0])
        for leg in legs[k]:
            b.circle("leg", (leg[0], leg[1]), r[k])
        centres = np.vstack([centres, legs[k]])
        radii = np.concatenate([radii, leg_r[k]])
        b.note("tables", middle[k, 0], middle[k, 1], sides[k, 0], sides[k, 1], angle[k])
    for _ in range(_count(gen, cfg.num_posts)):
        n = _POST_CANDIDATES
        points = gen.uniform(0.0, arena, (n, 2))
        r = gen.uniform(cfg.radius[0], cfg.radius[1], n)
        ok = np.flatnonzero(fits(points, r))
        if ok.size == 0:
            continue
        k = int(ok[0])
        b.circle("post", (points[k, 0], points[k, 1]), r[k])
        centres = np.vstack([centres, points[k]])
        radii = np.append(radii, r[k])
    return Layout(b.features)


# -------------------------------------------------------------------------------- office


def _split(lo: float, hi: float, width: Range, gen: np.random.Generator) -> List[float]:
    """Room boundaries from lo to hi: as many rooms as fit the width range, widths drawn
    from it and scaled to fill the span."""
    span = hi - lo
    fewest = max(1, math.ceil(span / width[1]))
    most = max(fewest, math.floor(span / width[0]))
    n = int(gen.integers(fewest, most + 1))
    widths = gen.uniform(width[0], width[1], n)
    edges = lo + np.concatenate([[0.0], np.cumsum(widths)]) * (span / widths.sum())
    edges[-1] = hi
    return [float(e) for e in edges]


def _door_centre(lo: float, hi: float, width: float, gen: np.random.Generator) -> float:
    """A door's centre on a wall from lo to hi, 0.2 m of wall left on each side."""
    a, b = lo + 0.2 + 0.5 * width, hi - 0.2 - 0.5 * width
    return _uniform(gen, (a, b)) if b > a else 0.5 * (lo + hi)


def _overlaps(rect: Tuple[float, float, float, float], others) -> bool:
    x0, y0, x1, y1 = rect
    return any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in others)


def lay_out_office(
    world: World, arena: float, cfg: OfficeConfig, gen: np.random.Generator
) -> Layout:
    """A corridor along x (and maybe one along y), blocks of rooms between corridors and
    walls; in the layout frame, mirrored about x = y for half of the seeds."""
    b = _Builder(world, transpose=bool(gen.random() < 0.5))
    t = cfg.wall_thickness
    depth = cfg.min_room_depth
    width = _uniform(gen, cfg.corridor_width)
    y_lo = _uniform(gen, (depth, arena - depth - width))
    y_hi = y_lo + width
    b.note("corridors", *b.rect_world(0.0, y_lo, arena, y_hi))
    spans = [(0.0, arena)]
    cross = None
    if gen.random() < cfg.cross_corridor_prob:
        cross_width = _uniform(gen, cfg.corridor_width)
        x_lo = _uniform(gen, (cfg.room_width[0], arena - cfg.room_width[0] - cross_width))
        cross = (x_lo, x_lo + cross_width)
        spans = [(0.0, x_lo), (x_lo + cross_width, arena)]
        b.note("corridors", *b.rect_world(x_lo, 0.0, x_lo + cross_width, arena))
    keep_clear: List[Tuple[float, float, float, float]] = []  # door zones, layout frame
    rooms: List[Tuple[float, float, float, float]] = []  # interiors, layout frame

    def door_zone(along: str, middle: float, centre: float, w: float) -> None:
        reach = 1.0  # m in front of and behind a door kept free of furniture
        lo, hi = middle - 0.5 * w - 0.1, middle + 0.5 * w + 0.1
        if along == "x":
            keep_clear.append((lo, centre - reach, hi, centre + reach))
        else:
            keep_clear.append((centre - reach, lo, centre + reach, hi))

    def partition(lo: float, hi: float, at: float, door_prob: float) -> None:
        """A wall along y from lo to hi at x = at, with one door drawn with door_prob."""
        doors = []
        if gen.random() < door_prob:
            w = _uniform(gen, cfg.door_width)
            doors.append((_door_centre(lo + 0.5 * t, hi - 0.5 * t, w, gen), w))
        b.wall("room_wall", "y", lo, hi, at, t, doors)
        for middle, w in doors:
            door_zone("y", middle, at, w)

    for x0, x1 in spans:
        for below in (True, False):
            y0, y1 = (0.0, y_lo) if below else (y_hi, arena)
            # The block's walls stand inside the block: the corridors keep their width.
            front = y1 - 0.5 * t if below else y0 + 0.5 * t
            edges = _split(x0, x1, cfg.room_width, gen)
            doors = []
            for rx0, rx1 in zip(edges[:-1], edges[1:]):
                w = _uniform(gen, cfg.door_width)
                doors.append((_door_centre(rx0 + 0.5 * t, rx1 - 0.5 * t, w, gen), w))
            b.wall("room_wall", "x", x0, x1, front, t, doors)
            for middle, w in doors:
                door_zone("x", middle, front, w)
            wall_lo, wall_hi = (y0, front) if below else (front, y1)
            for xb in edges[1:-1]:
                partition(wall_lo, wall_hi, xb, cfg.connecting_door_prob)
            side = None
            if cross is not None:
                side = x1 - 0.5 * t if x1 == cross[0] else x0 + 0.5 * t
                partition(wall_lo, wall_hi, side, cfg.side_door_prob)
            # Room interiors: inside the partitions (centred on the edges), the side wall
            # (inside the block) and the arena walls (outside the arena).
            first = x0 + t if side is not None and side < 0.5 * (x0 + x1) else x0
            last = x1 - t if side is not None and side > 0.5 * (x0 + x1) else x1
            for i, (rx0, rx1) in enumerate(zip(edges[:-1], edges[1:])):
                left = first if i == 0 else rx0 + 0.5 * t
                right = last if i == len(edges) - 2 else rx1 - 0.5 * t
                if below:
                    rooms.append((left, y0, right, front - 0.5 * t))
                else:
                    rooms.append((left, front + 0.5 * t, right, y1))
    placed: List[Tuple[float, float, float, float]] = []
    for rx0, ry0, rx1, ry1 in rooms:
        for _ in range(_count(gen, cfg.furniture)):
            for _ in range(_PLACEMENT_DRAWS):
                w, h = gen.uniform(cfg.furniture_size[0], cfg.furniture_size[1], 2)
                if w > rx1 - rx0 or h > ry1 - ry0:
                    continue
                fx, fy = _uniform(gen, (rx0, rx1 - w)), _uniform(gen, (ry0, ry1 - h))
                rect = (fx, fy, fx + w, fy + h)
                if _overlaps(rect, keep_clear) or _overlaps(rect, placed):
                    continue
                placed.append(rect)
                b.rect("furniture", *rect)
                break
    return Layout(b.features)


# ----------------------------------------------------------------------------- warehouse


def lay_out_warehouse(
    world: World, arena: float, cfg: WarehouseConfig, gen: np.random.Generator
) -> Layout:
    """Rows of racks along x with aisles between them, cut by cross aisles; pallets last."""
    b = _Builder(world, transpose=bool(gen.random() < 0.5))
    rows: List[Tuple[float, float]] = []
    y = _uniform(gen, cfg.end_aisle)
    y_end = arena - cfg.end_aisle[0]
    while True:
        depth = _uniform(gen, cfg.rack_depth)
        if y + depth > y_end:
            break
        rows.append((y, y + depth))
        y += depth + _uniform(gen, cfg.aisle_width)
    segments: List[Tuple[float, float]] = []
    x = _uniform(gen, cfg.end_aisle)
    x_end = arena - _uniform(gen, cfg.end_aisle)
    while x < x_end:
        end = min(x + _uniform(gen, cfg.rack_length), x_end)
        if end - x >= 0.5 * cfg.rack_length[0]:
            segments.append((x, end))
        x = end + _uniform(gen, cfg.cross_aisle_width)
    for (_, below), (above, _) in zip(rows[:-1], rows[1:]):
        b.note("aisles", above - below)
    for (_, left), (right, _) in zip(segments[:-1], segments[1:]):
        b.note("cross_aisles", right - left)
    for r0, r1 in rows:
        for s0, s1 in segments:
            if gen.random() < cfg.missing_rack_prob:
                continue
            b.rect("rack", s0, r0, s1, r1)
            b.note("racks", *b.rect_world(s0, r0, s1, r1))
    # Bands of free floor between the rows (and the walls), where pallets stand.
    faces = [0.0] + [v for row in rows for v in row] + [arena]
    bands = list(zip(faces[0::2], faces[1::2]))
    for _ in range(_count(gen, cfg.num_pallets)):
        band = bands[int(gen.integers(len(bands)))]
        w, h = gen.uniform(cfg.pallet_size[0], cfg.pallet_size[1], 2)
        against_low = bool(gen.random() < 0.5)
        px = _uniform(gen, (0.3, arena - 0.3 - w))
        if h > band[1] - band[0]:
            continue
        py = band[0] if against_low else band[1] - h
        b.rect("pallet", px, py, px + w, py + h)
        b.note("pallets", *b.rect_world(px, py, px + w, py + h))
    return Layout(b.features)


# --------------------------------------------------------------------------------- traps


def _u_boxes(mouth: np.ndarray, heading: float, width: float, depth: float, t: float):
    """The three boxes (centre, size, angle) of a U whose opening is at `mouth`, its inside
    running `depth` along `heading` and `width` across; walls `t` thick."""
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    arm = 0.5 * (width + t)
    return [
        (mouth + 0.5 * (depth + t) * u + arm * n, (depth + t, t), heading),
        (mouth + 0.5 * (depth + t) * u - arm * n, (depth + t, t), heading),
        (mouth + (depth + 0.5 * t) * u, (t, width + 2.0 * t), heading),
    ]


def _u_corners(mouth: np.ndarray, heading: float, width: float, depth: float, t: float):
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    half = 0.5 * width + t
    return np.array([mouth + a * u + s * half * n for a in (0.0, depth + t) for s in (-1, 1)])


def _inside(points: np.ndarray, lo: float, hi: float) -> bool:
    return bool(((points >= lo) & (points <= hi)).all())


def lay_out_traps(
    world: World,
    arena: float,
    robot_radius: float,
    goal_distance: Range,
    cfg: TrapsConfig,
    gen: np.random.Generator,
) -> Layout:
    """Start, goal and the obstacle across the way first, then the extra U-traps; a layout
    that does not fit after `_TRAP_DRAWS` draws has no pair (the generator draws anew)."""
    b = _Builder(world)
    t = cfg.wall_thickness
    clear = robot_radius + cfg.clearance
    passage = bool(gen.random() < cfg.passage_prob)
    width = _uniform(gen, cfg.trap_width)
    depth = _uniform(gen, cfg.trap_depth)
    # The U, with free space around it, must fit between start and goal.
    depth = min(depth, goal_distance[1] - t - 2.0 * clear)
    if depth <= 0.0:
        raise ScenarioError(
            f"traps: goals at most {goal_distance[1]:g} m away leave no room for a U-trap "
            f"with {cfg.clearance:g} m of clearance"
        )
    d_lo = max(goal_distance[0], depth + t + 2.0 * clear) if not passage else goal_distance[0]
    blocked: List[Tuple[np.ndarray, float]] = []  # U-traps placed: (centre, reach)
    for _ in range(_TRAP_DRAWS):
        start = gen.uniform(clear, arena - clear, 2)
        heading = float(gen.uniform(-math.pi, math.pi))
        u = np.array([math.cos(heading), math.sin(heading)])
        goal = start + _uniform(gen, (d_lo, goal_distance[1])) * u
        if not _inside(goal, clear, arena - clear):
            continue
        distance = float(np.linalg.norm(goal - start))
        if passage:
            axis = 0 if abs(u[0]) >= abs(u[1]) else 1
            near, far = sorted((start[axis], goal[axis]))
            thickness = min(_uniform(gen, cfg.passage_length), far - near - 2.0 * clear)
            if thickness < t:
                continue
            middle = _uniform(gen, (near + clear + 0.5 * thickness, far - clear - 0.5 * thickness))
            gaps: List[Tuple[float, float]] = []
            for _ in range(_count(gen, cfg.num_passages)):
                for _ in range(_PLACEMENT_DRAWS):
                    w = _uniform(gen, cfg.passage_width)
                    c = _uniform(gen, (0.3 + 0.5 * w, arena - 0.3 - 0.5 * w))
                    if all(abs(c - c2) >= 0.5 * (w + w2) + 0.5 for c2, w2 in gaps):
                        gaps.append((c, w))
                        break
            along = "y" if axis == 0 else "x"
            b.wall("wall_across", along, 0.0, arena, middle, thickness, gaps, "passages")
            lo, hi = middle - 0.5 * thickness, middle + 0.5 * thickness
            b.note("walls_across", *((lo, 0.0, hi, arena) if axis == 0 else (0.0, lo, arena, hi)))
            wall_band = (axis, lo, hi)
        else:
            wall_band = None
            back = _uniform(gen, (clear + depth + t, distance - clear))
            lateral = _uniform(gen, (-0.25 * width, 0.25 * width))
            n = np.array([-u[1], u[0]])
            mouth = start + (back - depth - t) * u + lateral * n
            if not _inside(_u_corners(mouth, heading, width, depth, t), 0.0, arena):
                continue
            for centre, size, angle in _u_boxes(mouth, heading, width, depth, t):
                b.box("trap", centre, size, angle)
            b.note("traps", mouth[0], mouth[1], heading, width, depth)
            reach = math.hypot(0.5 * (depth + t), 0.5 * width + t)
            blocked.append((mouth + 0.5 * (depth + t) * u, reach))
        break
    else:
        return Layout(b.features)
    for _ in range(_count(gen, cfg.extra_traps)):
        for _ in range(_PLACEMENT_DRAWS):
            w, d = _uniform(gen, cfg.trap_width), _uniform(gen, cfg.trap_depth)
            heading = float(gen.uniform(-math.pi, math.pi))
            mouth = gen.uniform(0.0, arena, 2)
            u = np.array([math.cos(heading), math.sin(heading)])
            centre = mouth + 0.5 * (d + t) * u
            reach = math.hypot(0.5 * (d + t), 0.5 * w + t)
            if not _inside(_u_corners(mouth, heading, w, d, t), 0.0, arena):
                continue
            if min(np.linalg.norm(start - centre), np.linalg.norm(goal - centre)) < reach + clear:
                continue
            if wall_band is not None:
                axis, lo, hi = wall_band
                if centre[axis] + reach + 0.5 > lo and centre[axis] - reach - 0.5 < hi:
                    continue
            if any(np.linalg.norm(centre - c) < reach + r + 0.5 for c, r in blocked):
                continue
            for box_centre, size, angle in _u_boxes(mouth, heading, w, d, t):
                b.box("trap", box_centre, size, angle)
            b.note("traps", mouth[0], mouth[1], heading, w, d)
            blocked.append((centre, reach))
            break
    pair = ((float(start[0]), float(start[1])), (float(goal[0]), float(goal[1])))
    return Layout(b.features, pair=pair)
