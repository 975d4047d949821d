"""rviz with the shipped layout: `bringup --rviz` on a private Xvfb display renders every display.

The test starts Xvfb (it picks a free display itself, `-displayfd`), runs the whole graph with
`bringup --rviz`, waits until rviz subscribed to every topic of its layout and had time to
draw, takes a screenshot with Pillow (XCB), and checks that:
- the picture shows what the displays draw (costmap colour scheme, scan, plan, footprint, the
  observation image), not a blank or black window;
- no display reports an error or a warning (their names in the Displays tree are not red or
  orange), and rviz subscribed to every topic of the layout;
- rviz's log holds no error besides two known, harmless lines of Debian's rviz on Mesa;
- rviz stops with the rest of the graph on Ctrl-C: the display is black again, nothing left.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import time
import xmlrpc.client
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Set

import numpy as np
import pytest

from drl_local_planner.processes import ManagedProcess
from tests.test_bringup import _assert_nothing_left, _env

REPO_ROOT = Path(__file__).resolve().parents[1]
RVIZ_CONFIG = REPO_ROOT / "drl_local_planner" / "rviz" / "drl_local_planner.rviz"
RVIZ_NODE = "/bringup_rviz"
SCREEN = (1280, 900)
RENDER_S = 8.0
"""Wall seconds between "rviz subscribed to everything" and the screenshot."""

DISPLAY_TOPICS = {
    "/map",
    "/move_base/local_costmap/costmap",
    "/move_base/local_costmap/costmap_updates",
    "/scan",
    "/move_base/local_costmap/footprint",
    "/planner/global_plan",
    "/planner/local_goal",
    "/sim/markers",
    "/planner/markers",
    "/planner/observation",
    "/tf",
    "/tf_static",
}

# Debian's rviz 1.14 prints these on every start under Mesa; the map still renders.
KNOWN_HARMLESS = (
    "[rospack] Error: no such package media_export",
    "[librospack]: error while executing command",
    "indexed_8bit_image",
    "GLSL link result",
    "active samplers with a different type refer to the same texture image unit",
)
BAD_WORDS = re.compile(r"error|no transform|missing|fatal|segmentation|abort", re.IGNORECASE)

pytestmark = [
    pytest.mark.ros,
    pytest.mark.skipif(
        shutil.which("Xvfb") is None or shutil.which("rviz") is None,
        reason="Xvfb or rviz not installed (make setup installs both from Debian)",
    ),
]


@contextlib.contextmanager
def _xvfb(log_dir: Path) -> Iterator[str]:
    """Xvfb in its own process group on a display it picks itself; yields ':N'."""
    read_fd, write_fd = os.pipe()
    args = ["Xvfb", "-displayfd", str(write_fd), "-screen", "0", "{}x{}x24".format(*SCREEN)]
    with open(log_dir / "xvfb.log", "wb") as log:
        xvfb = subprocess.Popen(
            [*args, "-nolisten", "tcp"],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            pass_fds=(write_fd,),
        )
    try:
        os.close(write_fd)
        with os.fdopen(read_fd) as stream:
            number = stream.readline().strip()  # written once the server accepts clients
        if not number.isdigit():
            pytest.fail(f"Xvfb did not start: {(log_dir / 'xvfb.log').read_text()}")
        yield f":{number}"
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(xvfb.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                xvfb.wait(timeout=5)


def _grab(display: str) -> np.ndarray:
    from PIL import ImageGrab

    return np.asarray(ImageGrab.grab(xdisplay=display).convert("RGB"))


def _rviz_subscriptions(master_uri: str) -> Set[str]:
    try:
        _, _, state = xmlrpc.client.ServerProxy(master_uri).getSystemState("/test_rviz")
    except OSError:
        return set()
    return {topic for topic, nodes in state[1] if RVIZ_NODE in nodes}


def _near(image: np.ndarray, colour, tol: int = 40) -> np.ndarray:
    return np.abs(image.astype(int) - np.array(colour)).max(axis=2) <= tol


def _green_dominates(image: np.ndarray, margin: int = 60) -> np.ndarray:
    pixels = image.astype(int)
    return pixels[..., 1] - np.maximum(pixels[..., 0], pixels[..., 2]) > margin


def _wait_for(predicate, timeout: float, proc: ManagedProcess, what: str, detail=lambda: ""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        assert proc.alive(), f"bringup exited while waiting for {what}:\n{proc.log()}"
        time.sleep(0.25)
    pytest.fail(f"not {what} within {timeout:.0f} s {detail()}:\n{proc.log()}")


def test_rviz_config_names_every_display_topic_and_the_nav_goal_tool():
    import yaml

    config = yaml.safe_load(RVIZ_CONFIG.read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    topics: Dict[str, List[str]] = {}
    for display in manager["Displays"]:
        for key in ("Topic", "Marker Topic", "Image Topic"):
            if key in display:
                topics.setdefault(display["Class"], []).append(display[key])
    assert topics["rviz/Map"] == ["/map", "/move_base/local_costmap/costmap"]
    costmap = next(d for d in manager["Displays"] if d.get("Color Scheme") == "costmap")
    assert costmap["Update Topic"] == "/move_base/local_costmap/costmap_updates"
    assert topics["rviz/MarkerArray"] == ["/sim/markers", "/planner/markers"]
    assert topics["rviz/Image"] == ["/planner/observation"]
    for cls, topic in [
        ("rviz/LaserScan", "/scan"),
        ("rviz/Polygon", "/move_base/local_costmap/footprint"),
        ("rviz/Path", "/planner/global_plan"),
        ("rviz/Pose", "/planner/local_goal"),
    ]:
        assert topics[cls] == [topic]
    assert {"Class": "rviz/SetGoal", "Topic": "/move_base_simple/goal"} in manager["Tools"]
    view = manager["Views"]["Current"]
    assert (view["Class"], view["X"], view["Y"]) == ("rviz/TopDownOrtho", 5, 5)


class _RvizCrashed(Exception):
    """rviz died of a signal while the graph came up (seen once in ~15 runs under llvmpipe)."""


def _run_with_rviz(display: str, out: Path, log_path: Path):
    """bringup --rviz until rendered, screenshot, Ctrl-C: (shot, after, exit code, rviz log)."""
    env = _env()
    env.update(DISPLAY=display, LIBGL_ALWAYS_SOFTWARE="1")
    args = ["rosrun", "drl_local_planner", "bringup", "--rviz", "--no-bag"]
    args += ["--goals", "4.5,1.5 8,8", "--goal-timeout", "20", "--output", str(out)]
    bringup = ManagedProcess("bringup", args, env, log_path)
    try:

        def master_uri() -> Optional[str]:
            found = re.search(r"ROS master (http://\S+)", bringup.log())
            return found.group(1) if found else None

        def graph_up() -> bool:
            if re.search(r"rviz exited with code -\d+ during start-up", bringup.log()):
                raise _RvizCrashed(bringup.log())
            return "graph up" in bringup.log()

        uri = _wait_for(master_uri, 30, bringup, "ROS master line seen")
        _wait_for(graph_up, 40, bringup, "'graph up' seen")
        _wait_for(
            lambda: _rviz_subscriptions(uri) >= DISPLAY_TOPICS,
            20,
            bringup,
            "rviz subscribed to every display topic",
            lambda: f"missing {sorted(DISPLAY_TOPICS - _rviz_subscriptions(uri))}",
        )
        time.sleep(RENDER_S)
        assert bringup.alive(), bringup.log()
        shot = _grab(display)
        rviz_log = (out / "logs" / "rviz.log").read_text(errors="replace")
        code = bringup.stop(timeout=30)
        return shot, _grab(display), code, rviz_log
    finally:
        bringup.stop(timeout=30)


def test_bringup_rviz_renders_every_display_and_stops_with_the_graph(tmp_path):
    from PIL import Image, features

    if not features.check("xcb"):
        pytest.fail("this Pillow has no XCB support: ImageGrab cannot read the Xvfb screen")
    out = tmp_path / "out"
    log_path = tmp_path / "bringup.log"
    with _xvfb(tmp_path) as display:
        try:
            shot, after, code, rviz_log = _run_with_rviz(display, out, log_path)
        except _RvizCrashed as crash:
            # A crash inside Debian's rviz/Mesa at start-up, not in our config: one more try.
            print(f"rviz crashed at start-up, trying once more:\n{crash}")
            out, log_path = tmp_path / "out2", tmp_path / "bringup2.log"
            shot, after, code, rviz_log = _run_with_rviz(display, out, log_path)
    Image.fromarray(shot).save(tmp_path / "rviz.png")
    log = log_path.read_text(errors="replace")

    assert shot.shape[:2] == (SCREEN[1], SCREEN[0])
    assert shot.std() > 40, "the screenshot is (nearly) uniform: rviz drew nothing"
    view = shot[:, 400:]  # the 3D view, right of the left dock (Displays, Observation)
    # The costmap colour scheme over the white map: inscribed cells cyan, the gradient blue.
    cyan = _near(view, (102, 255, 255)).sum()
    gradient = ((view[..., 2] > 150) & (view[..., 1] < 90) & (view[..., 0] < 200)).sum()
    assert cyan > 300 and gradient > 300, f"no costmap colours (cyan {cyan}, blue {gradient})"
    white = (view.min(axis=2) > 235).sum()
    assert white > 0.3 * view.shape[0] * view.shape[1], f"no map (free cells white): {white}"
    counts = {
        "scan (red)": _near(view, (255, 40, 40)).sum(),
        "global plan (light blue)": _near(view, (0, 170, 255)).sum(),
        # The footprint is a 1-pixel anti-aliased ring: blended over the costmap's cyan or the
        # white map it is far from pure green, so count pixels where green dominates instead.
        "footprint (green)": _green_dominates(view).sum(),
    }
    assert all(n > 20 for n in counts.values()), counts
    observation = shot[620:800, :380]  # the Observation panel at the bottom of the left dock
    assert (observation.min(axis=2) > 200).sum() > 200, "no observation image"

    # rviz's display status, read off the Displays tree: names of displays in Error are drawn
    # red, in Warn orange, the others blue; "Global Status" is red or orange with any of them.
    tree = shot[85:560, 44:225]
    status = {
        "ok (blue)": _near(tree, (40, 120, 197), tol=30).sum(),
        "error (red)": _near(tree, (192, 32, 32), tol=30).sum(),
        "warn (orange)": _near(tree, (192, 128, 0), tol=30).sum(),
    }
    assert status["ok (blue)"] > 300, f"no Displays tree where the layout puts it: {status}"
    assert status["error (red)"] < 20 and status["warn (orange)"] < 20, (
        f"a display reports an error or a warning (see the screenshot): {status}"
    )
    lines = [line for line in rviz_log.splitlines() if BAD_WORDS.search(line)]
    bad = [line for line in lines if not any(ok in line for ok in KNOWN_HARMLESS)]
    assert bad == [], "rviz logged errors:\n" + rviz_log

    assert code == 130, log
    assert after.max() == 0, "something is still drawn on the display after bringup stopped"
    _assert_nothing_left(out)
