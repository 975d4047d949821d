#!/usr/bin/env bash
# One-command setup for a fresh Debian 12 machine (idempotent; `make setup` calls it).
#   1. apt: the ROS 1 (Noetic-era) packages Debian ships, Xvfb and rviz
#   2. .venv from Debian's /usr/bin/python3 with --system-site-packages (so rospy imports)
#   3. pinned pip dependencies from requirements.txt
#   4. catkin_make of catkin_ws inside the venv (generates the box2d_sim services and the
#      dynamic_reconfigure modules of drl_local_planner/cfg)
# Each stage leaves a stamp in .venv/.stamps so a second run only redoes what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
STAMPS=.venv/.stamps

APT_PACKAGES=(
  python3-rospy python3-rosmaster python3-roslaunch rosbash rospack-tools
  python3-rostopic python3-rosservice python3-rosnode python3-rosparam python3-rosmsg
  python3-actionlib python3-actionlib-msgs python3-tf2-ros python3-tf2-geometry-msgs
  python3-std-msgs python3-std-srvs python3-geometry-msgs python3-sensor-msgs
  python3-nav-msgs python3-visualization-msgs python3-map-msgs python3-move-base-msgs
  python3-rosgraph-msgs python3-rosbag
  python3-dynamic-reconfigure libdynamic-reconfigure-config-init-mutex-dev
  catkin ros-message-generation ros-message-runtime python3-genpy python3-genmsg
  ros-std-msgs ros-geometry-msgs ros-sensor-msgs ros-nav-msgs ros-std-srvs
  python3-venv python3-dev xvfb rviz
)

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv from /usr/bin/python3"
  /usr/bin/python3 -m venv --system-site-packages .venv
fi
mkdir -p "$STAMPS"

req_hash=$(sha256sum requirements.txt | cut -c1-16)
if [ ! -f "$STAMPS/pip-$req_hash" ]; then
  echo "setup: installing pinned Python packages"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r requirements.txt
  rm -f "$STAMPS"/pip-*; touch "$STAMPS/pip-$req_hash"
fi

# The packages' pure cores import without catkin: put their src folders and the repo
# root (for `training`) on the venv's path.
site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
printf '%s\n' "$ROOT/box2d_sim/src" "$ROOT/drl_local_planner/src" "$ROOT" > "$site/drl_nav_project.pth"

# Rebuild the workspace when a package manifest, CMakeLists, msg, srv or cfg changed.
build_hash=$(cat box2d_sim/package.xml box2d_sim/CMakeLists.txt drl_local_planner/package.xml \
  drl_local_planner/CMakeLists.txt box2d_sim/srv/* box2d_sim/msg/* drl_local_planner/cfg/* \
  2>/dev/null | sha256sum | cut -c1-16)
if [ ! -f "$STAMPS/catkin-$build_hash" ] || [ ! -f catkin_ws/devel/setup.bash ]; then
  echo "setup: catkin_make in catkin_ws"
  (
    # shellcheck disable=SC1091
    . .venv/bin/activate
    cd catkin_ws
    # Only Python message code is needed; skip the C++/Lisp/JS generators.
    export ROS_LANG_DISABLE="gencpp:geneus:genlisp:gennodejs"
    catkin_make -DPYTHON_EXECUTABLE="$ROOT/.venv/bin/python" -DCATKIN_ENABLE_TESTING=OFF \
      -DCMAKE_BUILD_TYPE=Release > "$ROOT/catkin_ws/catkin_make.log" 2>&1 \
      || { tail -n 40 "$ROOT/catkin_ws/catkin_make.log"; exit 1; }
  )
  rm -f "$STAMPS"/catkin-*; touch "$STAMPS/catkin-$build_hash"
fi
echo "setup: ok (source catkin_ws/devel/setup.bash to use rosrun)"
