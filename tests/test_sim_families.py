"""World families of the scenario generator: clutter unchanged, each family deterministic,
reachable for the 0.2 m robot, true to its knobs; the `family` knob through every layer."""

from __future__ import annotations

import hashlib
import math
import os

import numpy as np
import pytest

from box2d_sim.errors import ConfigError, ScenarioError
from box2d_sim.loaders import load_model
from box2d_sim.scenario import (
    FAMILIES,
    OfficeConfig,
    PostsConfig,
    ScenarioConfig,
    TrapsConfig,
    WarehouseConfig,
    generate_scenario,
)
from drl_local_planner.global_planner import plan_path

PKG = os.path.join(os.path.dirname(__file__), os.pardir, "box2d_sim")
MODEL = load_model(os.path.join(PKG, "models", "robot.model.yaml"))
RADIUS = MODEL.bounding_radius
NEW_FAMILIES = [f for f in FAMILIES if f != "clutter"]
RES = 0.05
# Float32 geometry read back from Box2D.
EPS = 1e-5


def _config(family: str, **kwargs) -> ScenarioConfig:
    kwargs = {"num_moving": 0, "min_goal_distance": 2.0, "max_goal_distance": 6.0, **kwargs}
    return ScenarioConfig(family=family, **kwargs)


def fingerprint(scenario) -> str:
    """World id, exact start and goal, every static shape and person, as one hash."""
    h = hashlib.sha256()
    h.update(scenario.world_id.encode())
    for value in (*scenario.start, *scenario.goal):
        h.update(float(value).hex().encode())
    geometry = scenario.world.static_geometry()
    for polygon in geometry.polygons:
        h.update(np.ascontiguousarray(polygon, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(geometry.circles, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(scenario.world.moving_circles(), dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


# Computed with the generator as it was before families existed (commit ae26d6f).
CLUTTER_BEFORE = [
    ({}, 0, "scenario_seed0_arena10_static20_moving5_goal1-8", "e8087d5e4c7e88dc"),
    ({}, 11, "scenario_seed11_arena10_static20_moving5_goal1-8", "1382e85f2a9a8388"),
    (
        {"num_static": 12, "num_moving": 0, "min_goal_distance": 2.0, "max_goal_distance": 6.0},
        1_000_000,
        "scenario_seed1000000_arena10_static12_moving0_goal2-6",
        "06d18eafa9d42fe7",
    ),
    (
        {"num_static": 12, "num_moving": 4, "min_goal_distance": 2.0, "max_goal_distance": 6.0},
        1_000_007,
        "scenario_seed1000007_arena10_static12_moving4_goal2-6",
        "4fd5c21f9e27c4d7",
    ),
    (
        {"num_static": 40, "min_goal_distance": 5.0, "max_goal_distance": 8.0},
        3,
        "scenario_seed3_arena10_static40_moving5_goal5-8",
        "eaac9279957ac1b1",
    ),
]


@pytest.mark.parametrize("kwargs, seed, world_id, digest", CLUTTER_BEFORE)
def test_clutter_worlds_are_the_worlds_of_before(kwargs, seed, world_id, digest):
    for cfg in (ScenarioConfig(**kwargs), ScenarioConfig(family="clutter", **kwargs)):
        scenario = generate_scenario(cfg, MODEL, seed)
        assert scenario.world_id == world_id
        assert fingerprint(scenario) == digest
        assert scenario.features == {}


@pytest.mark.parametrize("family", NEW_FAMILIES)
def test_family_is_deterministic_per_seed_and_differs_across_seeds(family):
    cfg = _config(family, num_moving=3)
    a, b, c = (generate_scenario(cfg, MODEL, s) for s in (21, 21, 22))
    assert fingerprint(a) == fingerprint(b) != fingerprint(c)
    assert a.features == b.features != c.features
    assert a.world_id == f"scenario_seed21_{family}_arena10_moving3_goal2-6"
    # Layout draws and the world's own stream (people, noise) are apart, as for clutter.
    assert a.world.seed == b.world.seed != c.world.seed


@pytest.mark.parametrize("family", NEW_FAMILIES)
def test_family_start_and_goal_are_joined_by_a_free_path(family):
    # An independent search (the planner's A*) on the world's raster, not the generator's
    # own connectivity labels.
    cfg = _config(family, num_moving=2)
    cells = round(cfg.arena_size / RES)
    for seed in range(1_000_000, 1_000_008):
        sc = generate_scenario(cfg, MODEL, seed)
        (sx, sy, _), (gx, gy) = sc.start, sc.goal
        assert 2.0 <= math.hypot(gx - sx, gy - sy) <= 6.0
        assert all(0.0 < v < cfg.arena_size for v in (sx, sy, gx, gy))
        assert sc.world.clearance(sx, sy, robots=False) >= RADIUS
        assert sc.world.clearance(gx, gy, robots=False) >= RADIUS
        grid = sc.world.rasterize(RES, (0.0, 0.0), cells, cells).astype(np.int8)
        path = plan_path(grid, RES, (0.0, 0.0), sc.start[:2], sc.goal, RADIUS)
        assert np.allclose(path[0], sc.start[:2]) and np.allclose(path[-1], sc.goal)
        assert sc.world.moving_circles().shape == (2, 3)
        assert sc.world.step(0.2).collisions == []


def _posts(sc):
    circles = sc.world.static_geometry().circles
    return circles[:, :2], circles[:, 2]


@pytest.mark.parametrize(
    "knobs",
    [PostsConfig(), PostsConfig(radius=(0.05, 0.06), gap_margin=0.3, num_tables=(0, 0))],
    ids=["default", "custom"],
)
def test_posts_radii_and_gaps_respect_the_knobs(knobs):
    gap = 2.0 * RADIUS + knobs.gap_margin
    most = knobs.num_posts[1] + 4 * knobs.num_tables[1]
    for seed in range(4):
        sc = generate_scenario(_config("posts", posts=knobs), MODEL, seed)
        centres, radii = _posts(sc)
        assert 0.6 * knobs.num_posts[0] <= len(radii) <= most
        assert radii.min() >= knobs.radius[0] - EPS and radii.max() <= knobs.radius[1] + EPS
        d = np.linalg.norm(centres[:, None] - centres[None], axis=-1) - radii[:, None] - radii
        np.fill_diagonal(d, np.inf)
        assert d.min() >= gap - EPS
        # ... and the same gap to the arena wall.
        assert (centres - radii[:, None]).min() >= gap - EPS
        assert (centres + radii[:, None]).max() <= 10.0 - gap + EPS
        tables = sc.features.get("tables", [])
        assert len(tables) <= knobs.num_tables[1]
        for _, _, w, h, _ in tables:
            assert knobs.table_size[0] <= min(w, h) <= max(w, h) <= knobs.table_size[1]


@pytest.mark.parametrize(
    "knobs",
    [OfficeConfig(), OfficeConfig(door_width=(0.9, 0.9), corridor_width=(1.5, 1.6))],
    ids=["default", "custom"],
)
def test_office_doors_and_corridors_respect_the_knobs(knobs):
    crossing = 0
    for seed in range(8):
        sc = generate_scenario(_config("office", office=knobs), MODEL, seed)
        corridors, doors = sc.features["corridors"], sc.features["doors"]
        crossing += len(corridors) == 2
        for x0, y0, x1, y1 in corridors:
            width = min(x1 - x0, y1 - y0)
            assert knobs.corridor_width[0] - 1e-9 <= width <= knobs.corridor_width[1] + 1e-9
            # Nothing stands in a corridor: its middle line is clear to its walls.
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            along = np.linspace(0.5 * width, 10.0 - 0.5 * width, 40)
            points = [(cx, v) for v in along] if x1 - x0 < y1 - y0 else [(v, cy) for v in along]
            assert min(sc.world.clearance(x, y, robots=False) for x, y in points) >= (
                0.5 * width - EPS
            )
        assert len(doors) >= 2
        for x, y, width in doors:
            assert knobs.door_width[0] - 1e-9 <= width <= knobs.door_width[1] + 1e-9
            # The jambs are the nearest geometry: the door's clear width is its width.
            assert sc.world.clearance(x, y, robots=False) == pytest.approx(0.5 * width, abs=EPS)
    assert 0 < crossing < 8  # both layouts occur (cross_corridor_prob 0.5)


def test_warehouse_racks_aisles_and_pallets_respect_the_knobs():
    knobs = WarehouseConfig()
    for seed in range(8):
        sc = generate_scenario(_config("warehouse"), MODEL, seed)
        f = sc.features
        assert len(f["racks"]) >= 3
        for (width,) in f["aisles"]:
            assert knobs.aisle_width[0] - 1e-9 <= width <= knobs.aisle_width[1] + 1e-9
        for (width,) in f.get("cross_aisles", []):
            assert knobs.cross_aisle_width[0] - 1e-9 <= width <= knobs.cross_aisle_width[1] + 1e-9
        for x0, y0, x1, y1 in f["racks"]:
            depth, length = sorted((x1 - x0, y1 - y0))
            assert knobs.rack_depth[0] - 1e-9 <= depth <= knobs.rack_depth[1] + 1e-9
            assert length <= knobs.rack_length[1] + 1e-9
            assert min(x0, y0) >= knobs.end_aisle[0] - 1e-9
            assert max(x1, y1) <= 10.0 - knobs.end_aisle[0] + 1e-9
        for x0, y0, x1, y1 in f.get("pallets", []):
            for side in (x1 - x0, y1 - y0):
                assert knobs.pallet_size[0] - 1e-9 <= side <= knobs.pallet_size[1] + 1e-9


def _occupied(grid: np.ndarray, points: np.ndarray) -> np.ndarray:
    cols = np.clip((points[:, 0] / RES).astype(int), 0, grid.shape[1] - 1)
    rows = np.clip((points[:, 1] / RES).astype(int), 0, grid.shape[0] - 1)
    return grid[rows, cols] > 0


def _ray(origin, direction, length: float) -> np.ndarray:
    return np.asarray(origin) + np.linspace(0.0, length, 200)[:, None] * np.asarray(direction)


def test_traps_are_u_shaped_across_the_way_and_passages_narrow():
    knobs = TrapsConfig()
    t = knobs.wall_thickness
    kinds = set()
    for seed in range(16):
        sc = generate_scenario(_config("traps"), MODEL, seed)
        grid = sc.world.rasterize(RES, (0.0, 0.0), 200, 200)
        start, goal = np.array(sc.start[:2]), np.array(sc.goal)
        # The straight way from start to goal is blocked by the trap or the wall across.
        assert _occupied(grid, _ray(start, goal - start, 1.0)).any()
        for mx, my, heading, width, depth in sc.features["traps"]:
            assert knobs.trap_width[0] - 1e-9 <= width <= knobs.trap_width[1] + 1e-9
            assert depth <= knobs.trap_depth[1] + 1e-9
            u = np.array([math.cos(heading), math.sin(heading)])
            n = np.array([-u[1], u[0]])
            inside = np.array([mx, my]) + 0.5 * depth * u
            # Closed ahead and on both sides, open behind: a U.
            assert _occupied(grid, _ray(inside, u, 0.5 * depth + t)).any()
            assert _occupied(grid, _ray(inside, n, 0.5 * width + t)).any()
            assert _occupied(grid, _ray(inside, -n, 0.5 * width + t)).any()
            assert not _occupied(grid, _ray(inside, -u, 0.5 * depth - 0.1)).any()
        if "passages" in sc.features:
            kinds.add("passage")
            for x, y, width in sc.features["passages"]:
                assert knobs.passage_width[0] - 1e-9 <= width <= knobs.passage_width[1] + 1e-9
                assert sc.world.clearance(x, y, robots=False) == pytest.approx(0.5 * width, abs=EPS)
        else:
            kinds.add("U")
            # The first trap stands on the way, open towards the start.
            mx, my, heading, _, _ = sc.features["traps"][0]
            u = np.array([math.cos(heading), math.sin(heading)])
            to_goal = (goal - start) / np.linalg.norm(goal - start)
            assert float(u @ to_goal) == pytest.approx(1.0, abs=1e-3)  # cell centres
            assert float((np.array([mx, my]) - start) @ u) >= RADIUS + knobs.clearance - 1e-6
    assert kinds == {"U", "passage"}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"family": "maze"}, r"family must be one of clutter, posts, office, warehouse, traps"),
        ({"family": "posts", "posts": PostsConfig(radius=(0.2, 0.1))}, r"posts\.radius needs"),
        (
            {"family": "posts", "posts": PostsConfig(num_posts=(-1, 3))},
            r"posts\.num_posts needs 0 <= min <= max",
        ),
        (
            {"family": "office", "office": OfficeConfig(side_door_prob=1.5)},
            r"office\.side_door_prob must be in \[0, 1\]",
        ),
        (
            {"family": "office", "arena_size": 5.0, "max_goal_distance": 3.0},
            r"office: a 5 m arena is too small",
        ),
        (
            {"family": "warehouse", "arena_size": 3.0, "max_goal_distance": 2.0},
            r"warehouse: a 3 m arena is too small for a row of racks",
        ),
        (
            {"family": "traps", "min_goal_distance": 0.5, "max_goal_distance": 1.0},
            r"traps: max_goal_distance 1 leaves no room for a trap",
        ),
        (
            {"family": "office", "max_attempts": 1, "min_goal_distance": 13.0,
             "max_goal_distance": 13.5},
            r"cannot lay out a office world in a 10 m arena .* after 1 attempts",
        ),
    ],
)  # fmt: skip
def test_impossible_family_settings_raise_scenario_error(kwargs, message):
    with pytest.raises(ScenarioError, match=message):
        generate_scenario(ScenarioConfig(**kwargs), MODEL, 0)


# --------------------------------------------------------------------------------- plumbing


def test_simulation_family_from_config_and_per_reset():
    from box2d_sim.simulation import Simulation, SimulationConfig

    sim = Simulation(SimulationConfig(generate=True, family="office", num_moving_obstacles=0))
    assert "_office_" in sim.world_id
    assert "_posts_" in sim.reset(seed=4, family="posts").world_id
    assert "_office_" in sim.reset(seed=4).world_id  # None keeps the configured family
    clutter = sim.reset(seed=4, family="clutter").world_id
    assert clutter == "scenario_seed4_arena10_static20_moving0_goal1-8"
    with pytest.raises(ConfigError, match="family: must be one of"):
        SimulationConfig(generate=True, family="maze")
    with pytest.raises(ScenarioError, match="family must be one of"):
        sim.reset(seed=4, family="maze")


def test_curriculum_and_env_choose_the_family_per_reset():
    from training.curriculum import CurriculumConfig, CurriculumError
    from training.envs import CURRICULUM_KEYS, InProcessNavEnv, NavEnvConfig

    assert "family" in CURRICULUM_KEYS
    stages = [{"family": "warehouse", "num_moving_obstacles": 1}, {"family": "traps"}]
    assert CurriculumConfig(stages=stages).stages == stages
    with pytest.raises(CurriculumError, match=r"stages\[0\]\.family: must be one of"):
        CurriculumConfig(stages=[{"family": "maze"}])
    env = InProcessNavEnv(NavEnvConfig(sim={"generate": True, "num_moving_obstacles": 0}))
    env.set_curriculum(stages[0])
    _, info = env.reset(seed=1)
    assert "_warehouse_" in info["world_id"]
    _, info = env.reset(options={"scenario": {"family": "posts"}})
    assert "_posts_" in info["world_id"]


def test_every_family_has_test_sets_and_static_moving_are_unchanged():
    from training.evaluate import TEST_SETS, generated_set

    assert TEST_SETS["static"] == {
        "num_static_obstacles": 12,
        "num_moving_obstacles": 0,
        "min_goal_distance": 2.0,
        "max_goal_distance": 6.0,
    }
    assert TEST_SETS["moving"] == {**TEST_SETS["static"], "num_moving_obstacles": 4}
    for family in NEW_FAMILIES:
        for name, people in ((family, 0), (f"{family}_moving", 4)):
            task_set = generated_set(name, 1_000_000, 2)
            assert task_set.sim["family"] == family
            assert task_set.sim["num_moving_obstacles"] == people
            assert [t.seed for t in task_set.tasks] == [1_000_000, 1_000_001]


@pytest.mark.ros
def test_sim_node_family_parameter_and_reset_field(ros_nodes, rospy_client):
    from box2d_sim.srv import Reset

    process = ros_nodes.rosrun(
        "box2d_sim", "sim_node", "_mode:=lockstep", "_generate:=true", "_family:=warehouse"
    )
    name = f"{ros_nodes.namespace}/sim/reset"
    rospy_client.wait_for_service(name, timeout=30.0)
    reset = rospy_client.ServiceProxy(name, Reset)
    try:
        fields = dict(
            seed=3,
            num_static_obstacles=-1,
            num_moving_obstacles=-1,
            min_goal_distance=0.0,
            max_goal_distance=0.0,
            arena_size=0.0,
        )
        configured = reset(**fields)
        assert configured.success, configured.message
        assert configured.world_id.startswith("scenario_seed3_warehouse_")
        chosen = reset(**fields, family="traps")
        assert chosen.success, chosen.message
        assert chosen.world_id.startswith("scenario_seed3_traps_")
        refused = reset(**fields, family="maze")
        assert not refused.success and "family must be one of" in refused.message
    finally:
        reset.close()
        assert process.alive(), process.log()


def test_a_span_inverted_by_rounding_is_its_point_and_a_real_inversion_is_an_error():
    """A wall across the way as thick as the room between start and goal (the passage
    family's `min(passage_length, far - near - 2 clear)`) leaves its centre a span whose
    bounds meet only on paper: this one, from a real draw, is inverted by one ulp, and numpy
    raised "high - low < 0" on it, ending a training run."""
    from box2d_sim.families import _uniform

    near, far, clear = 2.4165090022879685, 9.63433050348921, 0.30000000000000004
    thickness = far - near - 2.0 * clear
    span = (near + clear + 0.5 * thickness, far - clear - 0.5 * thickness)
    assert span[1] < span[0]
    with pytest.raises(ValueError, match="high - low < 0"):
        np.random.default_rng(0).uniform(*span)
    assert _uniform(np.random.default_rng(0), span) == span[0]
    draws = [_uniform(np.random.default_rng(1), (1.0, 2.0)) for _ in range(2)]
    assert draws[0] == draws[1] == float(np.random.default_rng(1).uniform(1.0, 2.0))
    with pytest.raises(ScenarioError, match=r"empty range \(2.0, 1.0\)"):
        _uniform(np.random.default_rng(0), (2.0, 1.0))
