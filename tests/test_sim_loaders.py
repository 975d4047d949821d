"""Model, map and world YAML loading, including every kind of bad input."""

from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import cv2
import numpy as np
import pytest

from box2d_sim.config import check, load_dataclass
from box2d_sim.errors import ConfigError
from box2d_sim.loaders import load_map, load_model, load_world
from box2d_sim.plugins import DiffDrive, Lidar
from box2d_sim.world import CircleFootprint, PolygonFootprint, World

PKG = os.path.join(os.path.dirname(__file__), os.pardir, "box2d_sim")


def _write(tmp_path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


MODEL = """\
footprint: {type: circle, radius: 0.2}
plugins:
  - {type: diff_drive, name: drive, max_linear: 1, cmd_timeout: 0.5}
  - {type: lidar, name: laser, offset: [0.1, 0.0, 0.0], beams: 90, range_max: 5.0}
"""


# --------------------------------------------------------------------- load_dataclass
@dataclass
class _Inner:
    radius: float = 1.0

    def __post_init__(self) -> None:
        check(self.radius > 0, "radius", "must be > 0")


@dataclass
class _Outer:
    name: str
    inner: _Inner = field(default_factory=_Inner)
    sizes: List[float] = field(default_factory=list)
    pair: Tuple[float, float] = (0.0, 0.0)
    label: Optional[str] = None
    flag: bool = False


def test_load_dataclass_builds_nested_and_accepts_int_for_float():
    out = load_dataclass(
        _Outer, {"name": "a", "inner": {"radius": 2}, "sizes": [1, 2.5], "pair": [1, 2]}, "p"
    )
    assert out.inner.radius == 2.0 and isinstance(out.inner.radius, float)
    assert out.sizes == [1.0, 2.5] and out.pair == (1.0, 2.0) and out.label is None


@pytest.mark.parametrize(
    "data, message",
    [
        ({"name": "a", "nmae": 1}, r"p\.nmae: unknown key"),
        ({}, r"p\.name: required key is missing"),
        ({"name": 3}, r"p\.name: expected a string"),
        ({"name": "a", "inner": {"radius": "big"}}, r"p\.inner\.radius: expected a number"),
        ({"name": "a", "inner": {"radius": -1.0}}, r"p\.inner\.radius: must be > 0"),
        ({"name": "a", "inner": {"radius": True}}, r"p\.inner\.radius: expected a number"),
        ({"name": "a", "pair": [1.0]}, r"p\.pair: expected 2 values"),
        ({"name": "a", "sizes": [1.0, "x"]}, r"p\.sizes\[1\]: expected a number"),
        ({"name": "a", "flag": 1}, r"p\.flag: expected true or false"),
        ("not a mapping", r"p: expected a mapping"),
    ],
)
def test_load_dataclass_names_the_offending_key(data, message):
    with pytest.raises(ConfigError, match=message):
        load_dataclass(_Outer, data, "p")


# --------------------------------------------------------------------- models
def test_shipped_model_loads():
    model = load_model(os.path.join(PKG, "models", "robot.model.yaml"))
    assert model.footprint == CircleFootprint(0.2)
    world = World()
    robot = world.add_robot("robot", model)
    lidar = robot.get_plugin(Lidar)
    assert lidar.config.beams == 360 and lidar.config.update_rate == 5.0
    assert robot.get_plugin(DiffDrive).config.cmd_timeout == 0.5


def test_model_from_dict_with_polygon_footprint():
    model = load_model(
        {
            "footprint": {
                "type": "polygon",
                "points": [[0.3, 0.2], [-0.3, 0.2], [-0.3, -0.2], [0.3, -0.2]],
            }
        }
    )
    assert isinstance(model.footprint, PolygonFootprint)
    assert model.bounding_radius == pytest.approx(0.3606, abs=1e-4)


@pytest.mark.parametrize(
    "text, message",
    [
        ("footprint: {type: circle, radius: 0.2\n", r"model\.yaml: malformed YAML at line"),
        (
            "footprint: {type: circle, radius: -0.2}\n",
            r"model\.yaml\.footprint\.radius: must be > 0",
        ),
        (
            "footprint: {type: blob}\n",
            r"model\.yaml\.footprint\.type: expected 'circle' or 'polygon'",
        ),
        ("plugins: []\n", r"model\.yaml\.footprint: required key is missing"),
        (
            "footprint: {type: polygon, points: [[0, 0], [1, 0], [0.2, 0.2], [0, 1]]}\n",
            r"footprint\.points: polygon must be convex",
        ),
        (
            "footprint: {type: circle, radius: 0.2}\nplugins:\n  - {type: teleporter}\n",
            r"model\.yaml\.plugins\[0\]\.type: unknown plugin type 'teleporter' "
            r"\(known: diff_drive, lidar, moving_obstacles\)",
        ),
        (
            "footprint: {type: circle, radius: 0.2}\nplugins:\n  - {type: lidar, rnage_max: 3}\n",
            r"model\.yaml\.plugins\[0\]\.rnage_max: unknown key",
        ),
        (
            "footprint: {type: circle, radius: 0.2}\nplugins:\n  - {type: lidar, beams: many}\n",
            r"model\.yaml\.plugins\[0\]\.beams: expected an integer",
        ),
        (
            "footprint: {type: circle, radius: 0.2}\nplugins:\n  - {type: lidar, range_max: -1}\n",
            r"model\.yaml\.plugins\[0\]\.range_max: must be > range_min",
        ),
        (
            "footprint: {type: circle, radius: 0.2}\n"
            "plugins:\n  - {type: diff_drive, cmd_timeout: 0}\n",
            r"plugins\[0\]\.cmd_timeout: must be > 0",
        ),
        ("- just\n- a list\n", r"model\.yaml: expected a mapping at the top level"),
    ],
)
def test_bad_model_files(tmp_path, text, message):
    path = _write(tmp_path, "model.yaml", text)
    with pytest.raises(ConfigError, match=message):
        load_model(path)


def test_missing_model_file(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml: file not found"):
        load_model(str(tmp_path / "nope.yaml"))


# --------------------------------------------------------------------- maps
def _write_map(tmp_path, negate: int = 0) -> str:
    img = np.full((4, 6), 254, np.uint8)
    img[0, 0] = 0  # top-left pixel: the map's highest row
    img[3, 5] = 0  # bottom-right pixel: row 0 of the map
    img[1, 2] = 128  # p = 0.5: below occupied_thresh 0.65
    cv2.imwrite(str(tmp_path / "tiny.png"), img)
    return _write(
        tmp_path,
        "tiny.yaml",
        f"image: tiny.png\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: {negate}\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )


def test_map_image_rows_are_flipped_to_map_order(tmp_path):
    occ = load_map(_write_map(tmp_path))
    assert occ.grid.shape == (4, 6) and occ.resolution == 0.5 and occ.origin == (-1.0, 2.0)
    assert set(zip(*np.nonzero(occ.grid))) == {(3, 0), (0, 5)}
    assert occ.bounds == (-1.0, 2.0, 2.0, 4.0)
    negated = load_map(_write_map(tmp_path, negate=1))
    assert negated.grid.sum() == 4 * 6 - 3  # white is occupied now


def test_shipped_worlds_build_and_map_matches_image():
    for name in ["default.world.yaml", "example_map.world.yaml"]:
        spec = load_world(os.path.join(PKG, "worlds", name))
        world, robots = spec.build(seed=1)
        assert "robot" in robots
        assert world.step(0.2).collisions == []
    spec = load_world(os.path.join(PKG, "worlds", "example_map.world.yaml"))
    world, _ = spec.build(seed=1)
    occ = spec.occupancy
    rows, cols = occ.grid.shape
    grid = world.rasterize(occ.resolution, occ.origin, cols, rows)
    np.testing.assert_array_equal(grid == 100, occ.grid)


# --------------------------------------------------------------------- worlds
def _world(tmp_path, body: str) -> str:
    _write(tmp_path, "robot.model.yaml", MODEL)
    return _write(tmp_path, "w.world.yaml", body)


def test_world_file_with_everything(tmp_path):
    _write_map(tmp_path)
    path = _world(
        tmp_path,
        """\
        bounds: [-1.0, -1.0, 6.0, 6.0]
        map: tiny.yaml
        obstacles:
          - {type: box, name: crate, center: [3.0, 3.0], size: [0.5, 0.5], angle: 0.3}
          - {type: circle, center: [4.0, 1.0], radius: 0.3}
          - {type: polygon, points: [[0.0, 4.0], [1.0, 4.0], [0.5, 5.0]]}
          - {type: wall, start: [5.5, -1.0], end: [5.5, 6.0]}
        robots:
          - {name: r1, model: robot.model.yaml, pose: [1.0, 0.0, 0.0]}
          - {name: r2, model: robot.model.yaml, pose: [1.0, 1.0, 1.0]}
        moving_obstacles: {count: 2, radius: 0.2}
        """,
    )
    world, robots = load_world(path).build(seed=4)
    assert sorted(robots) == ["r1", "r2"]
    assert robots["r2"].pose == pytest.approx((1.0, 1.0, 1.0), abs=1e-6)
    assert world.moving_circles().shape == (2, 3)
    assert world.clearance(3.0, 3.0) == 0.0  # inside the crate
    assert world.clearance(4.0, 1.5) == pytest.approx(0.2, abs=1e-6)


@pytest.mark.parametrize(
    "body, message",
    [
        (
            "obstacles: [{type: box, center: [0, 0], size: [1, 1]}\n",
            r"w\.world\.yaml: malformed YAML",
        ),
        ("map: missing_map.yaml\n", r"missing_map\.yaml: file not found"),
        (
            "obstacles:\n  - {type: box, center: [0, 0], size: [1, 1], colour: red}\n",
            r"obstacles\[0\]\.colour: unknown key",
        ),
        ("obstacles:\n  - {type: blob}\n", r"obstacles\[0\]\.type: unknown obstacle type 'blob'"),
        (
            "obstacles:\n  - {type: circle, center: [0, 0], radius: -1}\n",
            r"obstacles\[0\]\.radius: must be > 0",
        ),
        (
            "obstacles:\n  - {type: circle, center: [0, 0, 0], radius: 1}\n",
            r"obstacles\[0\]\.center: expected 2 values",
        ),
        (
            "robots:\n  - {name: r, model: ghost.yaml}\n",
            r"robots\[0\]\.model: file not found: ghost\.yaml",
        ),
        (
            "robots:\n  - {name: r, model: robot.model.yaml, pose: [0, 0]}\n",
            r"robots\[0\]\.pose: expected 3 values",
        ),
        ("moving_obstacles: {count: 2}\n", r"moving_obstacles\.bounds: required"),
        (
            "moving_obstacles: {count: -1, bounds: [0, 0, 1, 1]}\n",
            r"moving_obstacles\.count: must be >= 0",
        ),
        ("wolrd: 1\n", r"w\.world\.yaml\.wolrd: unknown key"),
        (
            "robots:\n  - {name: r, model: robot.model.yaml}\n"
            "  - {name: r, model: robot.model.yaml}\n",
            r"robot names must be unique",
        ),
    ],
)
def test_bad_world_files(tmp_path, body, message):
    path = _world(tmp_path, body)
    with pytest.raises(ConfigError, match=message):
        load_world(path)


def test_missing_map_image(tmp_path):
    _write(tmp_path, "m.yaml", "image: gone.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    path = _world(tmp_path, "map: m.yaml\n")
    with pytest.raises(ConfigError, match=r"m\.yaml\.image: file not found: gone\.png"):
        load_world(path)


def test_bad_plugin_in_a_model_named_by_a_world(tmp_path):
    _write(
        tmp_path,
        "bad.model.yaml",
        "footprint: {type: circle, radius: 0.2}\nplugins: [{type: sonar}]\n",
    )
    path = _write(tmp_path, "w.world.yaml", "robots:\n  - {name: r, model: bad.model.yaml}\n")
    with pytest.raises(
        ConfigError, match=r"bad\.model\.yaml\.plugins\[0\]\.type: unknown plugin type 'sonar'"
    ):
        load_world(path)


def test_the_shipped_robot_backs_out_of_a_contact(tmp_path):
    """Found by the 2,000-goal soak: the robot stood against an obstacle for every later goal,
    because the shipped model could not reverse (min_linear 0) and sim_node clamped
    planner_node's back-off (-0.1 m/s) to a standstill."""
    from box2d_sim.simulation import Simulation, SimulationConfig

    model = os.path.join(PKG, "models", "robot.model.yaml")
    world = tmp_path / "wall.world.yaml"
    # The wall's face at x = 0.95; the robot (radius 0.2) at 0.77 overlaps it by 0.02 m.
    world.write_text(
        "bounds: [-1.0, -2.0, 3.0, 2.0]\n"
        "obstacles:\n"
        "  - {type: wall, name: wall, start: [1.0, -1.5], end: [1.0, 1.5], thickness: 0.1}\n"
        f"robots:\n  - {{name: robot, model: {model}, pose: [0.77, 0.0, 0.0]}}\n"
    )
    sim = Simulation(SimulationConfig(world_file=str(world)))
    sim.command(0.0, 0.0)
    assert sim.step().collisions, "the robot should start in contact"
    for _ in range(10):  # 2 s at planner_node's back-off speed
        assert not sim.command(-0.1, 0.0), "the back-off speed is within the drive's limits"
        report = sim.step()
    assert sim.robot_pose()[0] < 0.77 - 0.15
    assert sim.robot_velocity()[0] == pytest.approx(-0.1, abs=1e-3)
    assert not report.collisions
