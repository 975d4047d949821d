"""A robot's costmap_2d YAML -> costmap_node's (and planner_node's) parameters: the pure
mapping (costmap2d_params) and costmap_node loading one through a real master."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
import yaml

from box2d_sim.config import ConfigError
from drl_local_planner.costmap import CostmapConfig, LocalCostmap, ScanInput
from drl_local_planner.costmap2d_params import (
    from_costmap2d,
    node_params,
    parse_footprint,
    read_costmap_files,
    robot_radius_of,
)
from drl_local_planner.planner_config import load_config
from tests.rosgraph_harness import REPO_ROOT

EXAMPLE = REPO_ROOT / "drl_local_planner" / "config" / "local_costmap_params.yaml"


def _write(tmp_path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


def test_the_shipped_example_maps_with_warnings_only_for_what_has_no_effect():
    params, warnings = node_params({"costmap_yaml": str(EXAMPLE)})
    assert params == {
        "global_frame": "odom",
        "robot_base_frame": "base_link",
        "transform_tolerance": 0.3,
        "width": 6.0,
        "height": 6.0,
        "resolution": 0.1,
        "robot_radius": 0.2,
        "obstacle_range": 2.5,
        "raytrace_range": 3.0,
        "track_unknown_space": False,
        "inflation_radius": 0.55,
        "cost_scaling_factor": 10.0,
        "sensors": ["scan"],
    }
    assert [w.split(": ")[1] for w in warnings] == ["update_frequency", "publish_frequency"]
    assert all(w.startswith(f"{EXAMPLE}: ") and "every scan" in w for w in warnings)


def test_turtlebot_style_common_and_local_files_old_style_parameters(tmp_path):
    """costmap_common_params.yaml (no plugins: top-level sources and inflation, footprint as
    a string, padding) + local_costmap_params.yaml (wrapped in local_costmap:)."""
    common = _write(
        tmp_path,
        "costmap_common_params.yaml",
        """
        obstacle_range: 3.0
        raytrace_range: 3.5
        footprint: "[[-0.105, -0.105], [-0.105, 0.105], [0.041, 0.105], [0.041, -0.105]]"
        footprint_padding: 0.01
        inflation_radius: 1.0
        cost_scaling_factor: 3.0
        map_type: costmap
        observation_sources: scan bump
        scan: {sensor_frame: base_scan, data_type: LaserScan, topic: scan_front, clearing: true}
        bump: {data_type: PointCloud2, topic: mobile_base/sensors/bumper_pointcloud}
        """,
    )
    local = _write(
        tmp_path,
        "local_costmap_params.yaml",
        """
        local_costmap:
          global_frame: odom
          robot_base_frame: base_footprint
          update_frequency: 10.0
          publish_frequency: 10.0
          transform_tolerance: 0.5
          static_map: false
          rolling_window: true
          width: 3
          height: 3
          resolution: 0.05
          my_own_setting: 7
        global_costmap:
          global_frame: map
        """,
    )
    params, warnings = node_params({"costmap_yaml": [common, local]})
    np.testing.assert_allclose(
        params["footprint"], [[-0.115, -0.115], [-0.115, 0.115], [0.051, 0.115], [0.051, -0.115]]
    )
    assert params["sensors"] == ["scan_front"]
    assert (params["width"], params["height"], params["resolution"]) == (3, 3, 0.05)
    assert (params["inflation_radius"], params["cost_scaling_factor"]) == (1.0, 3.0)
    assert (params["obstacle_range"], params["raytrace_range"]) == (3.0, 3.5)
    assert (params["global_frame"], params["robot_base_frame"]) == ("odom", "base_footprint")
    text = "\n".join(warnings)
    for named in (
        "global_costmap: ignored",
        "update_frequency: ignored",
        "publish_frequency: ignored",
        "my_own_setting: not a costmap_2d parameter",
        "scan/sensor_frame: ignored",
        "bump: data_type PointCloud2: only LaserScan sources are read",
    ):
        assert named in text, (named, text)
    assert "rolling_window" not in text and "static_map" not in text and "map_type" not in text
    # planner_node takes the disc around that footprint from the same files.
    cfg, notes = load_config({"costmap_yaml": [common, local], "planner": "dwa"})
    assert cfg.robot_radius == pytest.approx(math.hypot(0.115, 0.115))
    assert "circumscribed" in notes[0]


def test_layered_plugins_with_their_own_names_and_per_source_ranges():
    layered = {
        "robot_radius": 0.3,
        "footprint_padding": 0.05,
        "plugins": [
            {"name": "map", "type": "costmap_2d::StaticLayer"},
            {"name": "lasers", "type": "costmap_2d::VoxelLayer"},
            {"name": "inflater", "type": "costmap_2d::InflationLayer"},
            {"name": "people", "type": "social_navigation_layers::ProxemicLayer"},
        ],
        "map": {"map_topic": "map"},
        "lasers": {
            "observation_sources": "front rear",
            "track_unknown_space": True,
            "combination_method": 1,
            "front": {"data_type": "LaserScan", "obstacle_range": 2.0, "raytrace_range": 3.0},
            "rear": {"data_type": "LaserScan", "topic": "rear_scan", "obstacle_range": 4.0},
        },
        "inflater": {"inflation_radius": 0.8, "inflate_unknown": False},
        "people": {"amplitude": 77},
    }
    params, warnings = from_costmap2d(layered, where="robot.yaml: ")
    assert params["sensors"] == ["front", "rear_scan"]  # a source's topic defaults to its name
    assert params["obstacle_range"] == 4.0 and params["raytrace_range"] == 3.0
    assert params["track_unknown_space"] is True and params["inflation_radius"] == 0.8
    assert params["robot_radius"] == pytest.approx(0.35)
    text = "\n".join(warnings)
    for named in (
        "robot.yaml: plugins[0] map (costmap_2d::StaticLayer): ignored",
        "plugins[3] people (social_navigation_layers::ProxemicLayer): not a layer",
        "robot.yaml: lasers/combination_method: ignored",
        "robot.yaml: inflater/inflate_unknown: ignored",
        "obstacle_range differs between sources ([2.0, 4.0]); costmap_node has one for all",
    ):
        assert named in text, (named, text)
    # A disabled inflation layer is no inflation.
    off, _ = from_costmap2d({"inflation_layer": {"enabled": False, "inflation_radius": 0.5}})
    assert off == {"inflation_radius": 0.0}


def test_bad_values_are_errors_naming_the_key_and_the_file(tmp_path):
    with pytest.raises(ConfigError, match=r"^a\.yaml: footprint: must be a list of at least 3"):
        from_costmap2d({"footprint": "[[0, 0], [1, 1]]"}, where="a.yaml: ")
    with pytest.raises(ConfigError, match=r"observation_sources: no LaserScan source among pc"):
        from_costmap2d({"observation_sources": "pc", "pc": {"data_type": "PointCloud2"}})
    with pytest.raises(ConfigError, match=r"obstacle_layer/observation_sources: expected"):
        from_costmap2d({"obstacle_layer": {"observation_sources": ["scan"]}})
    with pytest.raises(ConfigError, match=r"~costmap_yaml: no such file: .*nothing\.yaml"):
        read_costmap_files([str(tmp_path / "nothing.yaml")])
    listed = _write(tmp_path, "list.yaml", "- 1\n- 2\n")
    with pytest.raises(ConfigError, match=r"list\.yaml is not a mapping"):
        read_costmap_files([listed])
    with pytest.raises(ConfigError, match=r"~costmap_yaml: expected a file name"):
        node_params({"costmap_yaml": 3})


def test_the_node_parameters_win_and_an_unknown_own_key_still_stops_the_node(tmp_path):
    from drl_local_planner.costmap_node import params_from

    path = _write(tmp_path, "c.yaml", "width: 4.0\nresolution: 0.05\nrobot_radius: 0.3\n")
    params, warnings = params_from({"costmap_yaml": path, "width": 5.0, "publish_frequency": 2.0})
    assert (params.width, params.resolution, params.robot_radius) == (5.0, 0.05, 0.3)
    assert params.publish_frequency == 2.0 and not warnings  # the node's own publish_frequency
    # costmap_2d names loaded straight into ~ map too; its keys with no effect are warnings.
    params, warnings = params_from(
        {"inflation_layer": {"inflation_radius": 0.4}, "update_frequency": 5.0}
    )
    assert params.inflation_radius == 0.4
    assert warnings == [
        "~update_frequency: ignored (costmap_node updates and publishes with every scan; "
        "~publish_frequency sets a timer)"
    ]
    with pytest.raises(ConfigError, match=r"^~widht: unknown key"):
        params_from({"widht": 4.0})
    # A bad value in a file is named in the file, one that only the merge makes bad by '~'.
    bad = _write(tmp_path, "bad.yaml", "inflation_layer: {inflation_radius: -1.0}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: inflation_radius"):
        params_from({"costmap_yaml": bad})
    with pytest.raises(ConfigError, match=r"^~width \(4\.0\) must be a positive multiple"):
        params_from({"costmap_yaml": path, "resolution": 0.3})
    # rosparam keeps a file's top-level local_costmap: ~local_costmap/ reads as the file.
    params, _ = params_from({"local_costmap": yaml.safe_load(EXAMPLE.read_text())["local_costmap"]})
    assert params.sensors == ["scan"] and params.inflation_radius == 0.55


def test_footprint_forms():
    assert parse_footprint("") is None and parse_footprint("[]") is None
    assert parse_footprint([]) is None and parse_footprint(None) is None
    square = [[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1], [0.1, -0.1]]
    assert parse_footprint(str(square)) == square == parse_footprint(square)
    for bad in ("[[0.1, 0.1], [0.2]]", "not a list", [[0, 0], [1, 1], [True, 0]], "[[0,0],[1,"):
        with pytest.raises(ConfigError, match=r"^footprint: "):
            parse_footprint(bad)
    with pytest.raises(ConfigError, match="non-finite"):
        parse_footprint([[0, 0], [1, math.inf], [1, 1]])
    assert robot_radius_of({"footprint": square}) == pytest.approx(math.hypot(0.1, 0.1))
    assert robot_radius_of({"robot_radius": 0.25}) == 0.25 and robot_radius_of({}) is None


def test_retuned_costmap_keeps_obstacles_for_the_same_window_and_reinflates():
    costmap = LocalCostmap(CostmapConfig())
    scan = ScanInput(
        angle_min=-0.1,
        angle_increment=0.01,
        range_min=0.05,
        range_max=10.0,
        ranges=np.full(21, 1.0),
    )
    costmap.update_origin(0.3, 0.0)
    costmap.mark_and_clear(scan, (0.3, 0.0, 0.0))
    wide = costmap.compute_costs()
    narrow = costmap.retuned(CostmapConfig(inflation_radius=0.3))
    np.testing.assert_array_equal(narrow.obstacles, costmap.obstacles)
    assert narrow.origin == costmap.origin
    assert 0 < np.count_nonzero(narrow.costs) < np.count_nonzero(wide)
    resized = costmap.retuned(CostmapConfig(width_m=4.0, height_m=4.0))
    assert resized.costs.shape == (40, 40) and not resized.costs.any()


# --- through a real master -------------------------------------------------------------------


@pytest.mark.ros
def test_costmap_node_loads_a_costmap_2d_yaml_by_file_and_by_rosparam(
    ros_nodes, rospy_client, tmp_path
):
    from tests.test_costmap_node import CostmapWatcher, _start, _wall_cells_ok
    from tests.test_sim_node import _wait_for

    ns = ros_nodes.namespace
    # rosparam load of a robot's file inside the node keeps its top-level local_costmap:.
    loaded = yaml.safe_load(EXAMPLE.read_text())
    loaded["local_costmap"].update(width=4.0, height=4.0, resolution=0.05)
    loaded["local_costmap"]["obstacle_layer"]["scan"]["sensor_frame"] = "laser"
    rospy_client.set_param(f"{ns}/costmap", loaded)
    client, costmap = _start(ros_nodes, rospy_client, tmp_path)
    watcher = CostmapWatcher(rospy_client, ns)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        grid = watcher.wait_grid_at(client.step(0.0, 0.0).stamp, costmap)
        assert grid.data.shape == (80, 80) and grid.resolution == pytest.approx(0.05)
        assert grid.origin == pytest.approx((-2.0, -2.0))
        log = costmap.log()
        assert "~local_costmap/update_frequency: ignored" in log
        assert "~local_costmap/obstacle_layer/scan/sensor_frame: ignored" in log
    finally:
        watcher.close()
        client.close()
        ros_nodes.stop_all()
    rospy_client.delete_param(f"{ns}/costmap")

    # The shipped example by file: the node runs as with its defaults (the file's values).
    client, costmap = _start(ros_nodes, rospy_client, tmp_path, f"_costmap_yaml:={EXAMPLE}")
    watcher = CostmapWatcher(rospy_client, ns)
    try:
        _wait_for(watcher.connected, 10.0, "costmap topics", costmap)
        grid = watcher.wait_grid_at(client.step(0.0, 0.0).stamp, costmap)
        assert grid.data.shape == (60, 60)
        _wall_cells_ok(grid)
        assert f"{EXAMPLE}: update_frequency: ignored" in costmap.log()
        assert costmap.alive()
    finally:
        watcher.close()
        client.close()


def test_navigation_launch_gives_the_file_to_both_nodes():
    import subprocess

    out = subprocess.run(
        [
            "roslaunch",
            "--dump-params",
            "drl_local_planner",
            "navigation.launch",
            f"costmap_yaml:={EXAMPLE}",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    params = yaml.safe_load(out.stdout)
    assert params["/costmap/costmap_yaml"] == params["/planner/costmap_yaml"] == str(EXAMPLE)
