"""costmap_2d parameters (a robot's ``local_costmap_params.yaml`` and
``costmap_common_params.yaml``, as move_base users have them) -> costmap_node's: pure.

Where they come from (:func:`node_params`, lowest precedence first):

1. ``~costmap_yaml``: one file or a list of files, merged in order (a later file's key wins,
   namespaces merge). A file's top-level ``local_costmap:`` is unwrapped, as move_base reads
   it; ``global_costmap:`` is not this node's and is named in a warning.
2. ``~local_costmap/``: the same file loaded with ``rosparam`` (``<rosparam file="..."
   command="load"/>`` inside the node), which keeps that top-level key.
3. The node's own private parameters. costmap_2d names loaded straight into ``~`` map too.

What maps (:func:`from_costmap2d`): ``width``, ``height``, ``resolution``, ``global_frame``,
``robot_base_frame``, ``transform_tolerance``, ``robot_radius``, ``footprint`` (a list, or
costmap_2d's string ``"[[x, y], ...]"``), ``footprint_padding`` (added as costmap_2d pads),
``inflation_radius`` and ``cost_scaling_factor`` (also in an inflation layer's namespace),
``obstacle_range``, ``raytrace_range`` and ``track_unknown_space`` (also in an obstacle
layer's namespace or an observation source's), ``observation_sources`` with each source's
``topic`` (default: the source's name) and ``data_type: LaserScan``, and ``plugins`` (which
namespaces are the obstacle, voxel, inflation and static layers; without ``plugins`` the
default names ``obstacle_layer``, ``voxel_layer``, ``inflation_layer``, ``static_layer``).
Precedence inside the parameters: a source's value over its layer's over the top level.

Everything else costmap_2d knows (``update_frequency``, ``rolling_window: false``,
``static_map``, ``origin_x``, a PointCloud source, ``combination_method``, ...) is named in a
warning, with why it has no effect here, and is not fatal; so is a key nobody knows in a
file. In the node's own namespace a key nobody knows still stops the node (a typo such as
``_widht:=4`` must not pass). ``publish_frequency`` is the node's own parameter (0: after
every scan); costmap_2d's, from a file or ``~local_costmap``, is ignored with a warning, as
this costmap updates and publishes with each scan.
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import yaml

from box2d_sim.config import ConfigError

__all__ = [
    "NODE_NAMES",
    "from_costmap2d",
    "node_params",
    "parse_footprint",
    "read_costmap_files",
    "robot_radius_of",
]

NODE_NAMES = (
    "sensors",
    "global_frame",
    "robot_base_frame",
    "width",
    "height",
    "resolution",
    "robot_radius",
    "footprint",
    "inflation_radius",
    "cost_scaling_factor",
    "obstacle_range",
    "raytrace_range",
    "track_unknown_space",
    "transform_tolerance",
    "publish_frequency",
    "sensor_timeout",
)
"""costmap_node's own parameter names (CostmapNodeParams' fields)."""

# costmap_2d's top-level keys that map one to one.
_SAME = (
    "global_frame",
    "robot_base_frame",
    "width",
    "height",
    "resolution",
    "robot_radius",
    "inflation_radius",
    "cost_scaling_factor",
    "obstacle_range",
    "raytrace_range",
    "track_unknown_space",
    "transform_tolerance",
)

_EVENT_DRIVEN = (
    "costmap_node updates and publishes with every scan; ~publish_frequency sets a timer"
)
_ROLLING = "costmap_node's window always rolls with the robot"
_3D = "the costmap is 2-D, of LaserScans"
_SOURCE_ONLY = "every LaserScan source both marks and clears here"

# costmap_2d (and move_base) keys with no effect here, and why.
_IGNORED_TOP = {
    "update_frequency": _EVENT_DRIVEN,
    "publish_frequency": _EVENT_DRIVEN,
    "always_send_full_costmap": "full grids go out when the window moves, updates otherwise",
    "origin_x": _ROLLING,
    "origin_y": _ROLLING,
    "origin_z": _3D,
    "z_resolution": _3D,
    "z_voxels": _3D,
    "unknown_threshold": _3D,
    "mark_threshold": _3D,
    "publish_voxel_map": _3D,
    "max_obstacle_height": _3D,
    "min_obstacle_height": _3D,
    "map_topic": "there is no static layer in a local costmap of scans",
    "subscribe_to_updates": "there is no static layer in a local costmap of scans",
    "first_map_only": "there is no static layer in a local costmap of scans",
    "trinary_costmap": "there is no static layer in a local costmap of scans",
    "use_maximum": "one obstacle layer: nothing to combine",
    "combination_method": "one obstacle layer: nothing to combine",
    "footprint_clearing_enabled": "the cells under the footprint are not cleared here",
    "lethal_cost_threshold": "costmap_2d's value table is fixed here",
    "unknown_cost_value": "costmap_2d's value table is fixed here",
    "inflate_unknown": "unknown cells are not inflated, as costmap_2d's default",
    "enabled": "every layer of this node is always on",
    "map_type": _3D,
    "rolling_window": _ROLLING,
    "static_map": "there is no static layer in a local costmap of scans",
}
_IGNORED_SOURCE = {
    "sensor_frame": "the scan's own frame_id is used, as costmap_2d's default does",
    "observation_persistence": "each sensor's latest scan is used, as costmap_2d's default 0",
    "expected_update_rate": "a silent sensor drops out after ~sensor_timeout instead",
    "inf_is_valid": "+inf always clears (REP 117)",
    "max_obstacle_height": _3D,
    "min_obstacle_height": _3D,
    "marking": _SOURCE_ONLY,
    "clearing": _SOURCE_ONLY,
}
# Keys whose value here is what this node does anyway: no warning.
_AS_HERE: Dict[str, Any] = {
    "rolling_window": True,
    "static_map": False,
    "map_type": "costmap",
    "enabled": True,
    "marking": True,
    "clearing": True,
    "observation_persistence": 0.0,
    "inf_is_valid": True,
    "sensor_frame": "",
}
_NOTHING = object()
# costmap_node's names that costmap_2d does not have (accepted in a file too).
_OWN_ONLY = ("sensors", "sensor_timeout")
_OBSTACLE_TYPES = ("ObstacleLayer", "VoxelLayer")
_DEFAULT_LAYERS = {
    "obstacle_layer": "ObstacleLayer",
    "voxel_layer": "VoxelLayer",
    "inflation_layer": "InflationLayer",
    "static_layer": "StaticLayer",
}


def parse_footprint(value: Any, key: str = "footprint") -> Optional[List[List[float]]]:
    """A footprint as costmap_2d takes it: ``[[x, y], ...]``, or that list as a string (how
    dynamic_reconfigure and many YAML files give it). Empty (``""``, ``"[]"``, ``[]``) is
    None: the robot is round (``robot_radius``). ConfigError naming `key` when unreadable."""
    if value is None:
        return None
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return None
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"{key}: not a list of [x, y] points: {text!r}") from None
    if isinstance(value, (list, tuple)) and not value:
        return None
    points = []
    ok = isinstance(value, (list, tuple))
    for point in value if ok else ():
        if (
            not isinstance(point, (list, tuple))
            or len(point) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in point)
        ):
            ok = False
            break
        points.append([float(point[0]), float(point[1])])
    if not ok or len(points) < 3:
        raise ConfigError(f"{key}: must be a list of at least 3 [x, y] points, got {value!r}")
    if not all(math.isfinite(c) for p in points for c in p):
        raise ConfigError(f"{key}: has a non-finite point: {value!r}")
    return points


def robot_radius_of(params: Mapping[str, Any]) -> Optional[float]:
    """The radius a round-robot planner should use for costmap_node parameters `params`
    (:func:`from_costmap2d`'s): the footprint's circumscribed radius, else robot_radius,
    else None."""
    footprint = params.get("footprint")
    if footprint:
        return max(math.hypot(x, y) for x, y in footprint)
    radius = params.get("robot_radius")
    return None if radius is None else float(radius)


def _key(where: str, *parts: str) -> str:
    """A parameter's full name: `where` (``~``, ``~local_costmap/``, ``file.yaml: ``) and the
    costmap_2d name below it (``obstacle_layer/scan/topic``)."""
    return where + "/".join(p for p in parts if p)


def _merge(into: Dict[str, Any], other: Mapping[str, Any]) -> None:
    for key, value in other.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        elif isinstance(value, Mapping):
            into[key] = {}
            _merge(into[key], value)
        else:
            into[key] = value


def read_costmap_files(paths: Sequence[str]) -> Tuple[Dict[str, Any], List[str]]:
    """The costmap_2d parameters of YAML files, merged in order; (parameters, warnings).
    A top-level ``local_costmap:`` is unwrapped; ``global_costmap:`` is left out with a
    warning. ConfigError naming the file when one is missing, unreadable or not a mapping."""
    merged: Dict[str, Any] = {}
    warnings: List[str] = []
    for path in paths:
        if not isinstance(path, str) or not path.strip():
            raise ConfigError(f"~costmap_yaml: expected file names, got {path!r}")
        if not os.path.isfile(path):
            raise ConfigError(f"~costmap_yaml: no such file: {path}")
        try:
            with open(path, encoding="utf-8") as fh:
                data = yaml.safe_load(fh)
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"~costmap_yaml: cannot read {path}: {err}") from None
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"~costmap_yaml: {path} is not a mapping of costmap_2d parameters")
        data = dict(data)
        if "global_costmap" in data:
            data.pop("global_costmap")
            warnings.append(f"{path}: global_costmap: ignored (costmap_node is the local costmap)")
        wrapped = data.pop("local_costmap", None)
        _merge(merged, data)
        if wrapped is not None:
            if not isinstance(wrapped, Mapping):
                raise ConfigError(f"~costmap_yaml: {path}: local_costmap must be a mapping")
            _merge(merged, wrapped)
    return merged, warnings


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    return float(value)


def _layers(params: Mapping[str, Any], where: str) -> Tuple[Dict[str, str], List[str]]:
    """Namespace -> layer type (the part after ``costmap_2d::``), and warnings."""
    warnings: List[str] = []
    plugins = params.get("plugins")
    if plugins is None:
        return {name: kind for name, kind in _DEFAULT_LAYERS.items() if name in params}, []
    if not isinstance(plugins, (list, tuple)):
        raise ConfigError(
            f"{_key(where, 'plugins')}: expected a list of {{name, type}}, got {plugins!r}"
        )
    layers: Dict[str, str] = {}
    for i, plugin in enumerate(plugins):
        if not isinstance(plugin, Mapping) or not isinstance(plugin.get("name"), str):
            raise ConfigError(
                f"{_key(where, 'plugins')}[{i}]: expected {{name, type}}, got {plugin!r}"
            )
        kind = str(plugin.get("type", "")).split("::")[-1]
        layers[plugin["name"]] = kind
        if kind == "StaticLayer":
            warnings.append(
                f"{_key(where, 'plugins')}[{i}] {plugin['name']} ({plugin.get('type')}): ignored "
                "(no static layer in a local costmap of scans)"
            )
        elif kind not in (*_OBSTACLE_TYPES, "InflationLayer"):
            warnings.append(
                f"{_key(where, 'plugins')}[{i}] {plugin['name']} ({plugin.get('type')}): not "
                "a layer costmap_node has, ignored"
            )
    return layers, warnings


def from_costmap2d(
    params: Mapping[str, Any], where: str = "", own: bool = False
) -> Tuple[Dict[str, Any], List[str]]:
    """costmap_2d parameters -> (costmap_node parameters, warnings) (see the module text).

    `where` names where `params` come from in every warning and error (``~``,
    ``~local_costmap/``, ``file.yaml: ``). `own`:
    these are the node's private parameters: its own names keep their meaning
    (``publish_frequency``, ``sensors``, ``sensor_timeout``) and a key nobody knows is a
    ConfigError; otherwise such a key is a warning. A known key with a value that cannot
    work (a footprint that is no polygon, a source without a LaserScan) is a ConfigError
    naming it; the numbers themselves are checked by the node's parameters."""
    out: Dict[str, Any] = {}
    warnings: List[str] = []
    layers, layer_warnings = _layers(params, where)
    warnings += layer_warnings
    obstacle_ns = [n for n, kind in layers.items() if kind in _OBSTACLE_TYPES]
    inflation_ns = [n for n, kind in layers.items() if kind == "InflationLayer"]

    def ns(name: str) -> Mapping[str, Any]:
        value = params.get(name, {})
        if not isinstance(value, Mapping):
            raise ConfigError(f"{_key(where, name)}: expected a namespace (mapping), got {value!r}")
        return value

    # Sources may be named at the top level or in an obstacle layer (costmap_2d: the layer's).
    sources: List[Tuple[str, str]] = []  # (source name, the layer namespace that named it)
    for holder in ["", *obstacle_ns]:
        scope = ns(holder) if holder else params
        if "observation_sources" in scope:
            names = scope["observation_sources"]
            if not isinstance(names, str):
                raise ConfigError(
                    f"{_key(where, holder, 'observation_sources')}: expected space-separated "
                    f"names, got {names!r}"
                )
            sources += [(name, holder) for name in names.split()]
    source_names = {name for name, _ in sources}
    own_names = _OWN_ONLY + (("publish_frequency",) if own else ())

    for key, value in params.items():
        full = _key(where, key)
        if key in layers or key in source_names or key in ("plugins", "observation_sources"):
            continue  # read below
        if key in _SAME or key in own_names:
            out[key] = value
        elif key == "footprint":
            out[key] = parse_footprint(value, full)
        elif key == "footprint_padding" or _AS_HERE.get(key, _NOTHING) == value:
            continue  # padding: applied below; the others: what this node does anyway
        elif key in _IGNORED_TOP:
            warnings.append(f"{full}: ignored ({_IGNORED_TOP[key]})")
        elif isinstance(value, Mapping):
            warnings.append(
                f"{full}: a namespace that is neither a layer (plugins) nor an observation "
                "source: ignored"
            )
        elif own:
            known = ", ".join(sorted({*NODE_NAMES, "costmap_yaml", "local_costmap"}))
            raise ConfigError(f"{full}: unknown key (costmap_node's: {known}; or costmap_2d's)")
        else:
            warnings.append(f"{full}: not a costmap_2d parameter costmap_node knows, ignored")

    for names, mapped, what in (
        (obstacle_ns, ("obstacle_range", "raytrace_range", "track_unknown_space"), "obstacle"),
        (inflation_ns, ("inflation_radius", "cost_scaling_factor"), "inflation"),
    ):
        for name in names:
            for key, value in ns(name).items():
                full = _key(where, name, key)
                if key in mapped:
                    out[key] = value
                elif key in source_names or key == "observation_sources":
                    continue
                elif what == "inflation" and key == "enabled" and value is False:
                    continue  # below
                elif _AS_HERE.get(key, _NOTHING) == value:
                    continue
                elif key in _IGNORED_TOP:
                    warnings.append(f"{full}: ignored ({_IGNORED_TOP[key]})")
                else:
                    warnings.append(f"{full}: not an {what} layer parameter costmap_node knows")

    if any(ns(name).get("enabled") is False for name in inflation_ns):
        out["inflation_radius"] = 0.0  # a disabled inflation layer inflates nothing

    if sources:
        out.update(_read_sources(sources, params, ns, where, warnings))

    if "footprint_padding" in params:
        padding = _number(params["footprint_padding"], _key(where, "footprint_padding"))
        footprint = out.get("footprint")
        if footprint:
            # costmap_2d's padFootprint: each nonzero coordinate moves `padding` outward.
            out["footprint"] = [[_pad(x, padding), _pad(y, padding)] for x, y in footprint]
        else:
            # costmap_2d pads the radius' polygon the same way: a circle `padding` larger.
            radius = out.get("robot_radius", 0.2)
            out["robot_radius"] = _number(radius, _key(where, "robot_radius")) + padding
    return out, warnings


def _pad(coordinate: float, padding: float) -> float:
    return coordinate + math.copysign(padding, coordinate) if coordinate else coordinate


def _read_sources(sources, params, ns, where: str, warnings: List[str]) -> Dict[str, Any]:
    """The LaserScan observation sources as ``sensors`` (and their ranges)."""
    out: Dict[str, Any] = {}
    topics: List[str] = []
    ranges: Dict[str, List[float]] = {"obstacle_range": [], "raytrace_range": []}
    for name, holder in sources:
        prefix = _key(where, holder, name)
        source = (ns(holder) if holder else params).get(name, {})
        if not isinstance(source, Mapping):
            raise ConfigError(f"{prefix}: expected the source's namespace, got {source!r}")
        kind = source.get("data_type", "PointCloud")
        if kind != "LaserScan":
            why = "" if "data_type" in source else " (not given: costmap_2d's default)"
            warnings.append(
                f"{prefix}: data_type {kind}{why}: only LaserScan sources are read, this one "
                "is left out"
            )
            continue
        topic = source.get("topic", name)
        if not isinstance(topic, str) or not topic.strip():
            raise ConfigError(
                f"{_key(where, holder, name, 'topic')}: expected a topic name, got {topic!r}"
            )
        topics.append(topic)
        for key, value in source.items():
            if key in ("data_type", "topic") or _AS_HERE.get(key, _NOTHING) == value:
                continue
            if key in ranges:
                ranges[key].append(_number(value, _key(where, holder, name, key)))
            elif key in _IGNORED_SOURCE:
                warnings.append(
                    f"{_key(where, holder, name, key)}: ignored ({_IGNORED_SOURCE[key]})"
                )
            else:
                warnings.append(
                    f"{_key(where, holder, name, key)}: not a source parameter costmap_node knows"
                )
    if not topics:
        names = " ".join(name for name, _ in sources)
        raise ConfigError(
            f"{_key(where, 'observation_sources')}: no LaserScan source among {names} "
            "(costmap_node reads LaserScans only)"
        )
    out["sensors"] = topics
    for key, values in ranges.items():
        if values:
            if len(set(values)) > 1:
                warnings.append(
                    f"{_key(where, 'observation_sources')}: {key} differs between sources "
                    f"({values}); costmap_node has one for all: the largest, {max(values)}"
                )
            out[key] = max(values)
    return out


def node_params(
    private: Mapping[str, Any], check: Optional[Callable[[Dict[str, Any], str], Any]] = None
) -> Tuple[Dict[str, Any], List[str]]:
    """costmap_node's parameters (CostmapNodeParams' names) from its private namespace:
    the files of ``~costmap_yaml``, then ``~local_costmap/``, then its own parameters (each
    later source wins per key); (parameters, warnings). ConfigError names what is wrong.

    `check(params, where)` (the node's: building CostmapNodeParams) is run on what the files
    and ``~local_costmap`` give before the node's own parameters go on top, so a bad value
    there is named where it was written."""
    private = dict(private)
    files = private.pop("costmap_yaml", [])
    if isinstance(files, str):
        files = [files] if files.strip() else []
    if not isinstance(files, (list, tuple)):
        raise ConfigError(f"~costmap_yaml: expected a file name or a list of them, got {files!r}")
    layered, warnings = read_costmap_files(files)
    namespace = private.pop("local_costmap", None)
    if namespace is not None:
        if not isinstance(namespace, Mapping):
            raise ConfigError(f"~local_costmap: expected a namespace, got {namespace!r}")
        _merge(layered, namespace)
    if "global_costmap" in private:
        private.pop("global_costmap")
        warnings.append("~global_costmap: ignored (costmap_node is the local costmap)")
    out: Dict[str, Any] = {}
    if files or namespace is not None:
        names = list(files) + (["~local_costmap"] if namespace is not None else [])
        where = "~local_costmap/" if not files else " + ".join(names) + ": "
        out, more = from_costmap2d(layered, where=where)
        warnings += more
        if check is not None:
            check(dict(out), where)
    own, more = from_costmap2d(private, where="~", own=True)
    warnings += more
    if "footprint" in own or "robot_radius" in own:
        # An own footprint or radius replaces the file's shape altogether.
        out.pop("footprint", None)
        out.pop("robot_radius", None)
    out.update(own)
    return out, warnings
