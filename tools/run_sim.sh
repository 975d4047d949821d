#!/usr/bin/env bash
# `make sim`: the simulator alone on the shipped default world, free-running at real time.
# Uses the master in ROS_MASTER_URI if one answers, else starts one and stops it on exit.
# Extra arguments go to sim_node (e.g. `make sim ARGS="_real_time_factor:=0"`).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
source catkin_ws/devel/setup.bash
export ROS_MASTER_URI=${ROS_MASTER_URI:-http://127.0.0.1:11311/}
master_pid=""
cleanup() {
  [ -n "${sim_pid:-}" ] && kill -INT "$sim_pid" 2>/dev/null && wait "$sim_pid" 2>/dev/null
  [ -n "$master_pid" ] && kill -INT "$master_pid" 2>/dev/null && wait "$master_pid" 2>/dev/null
  true
}
trap cleanup EXIT INT TERM
if ! rosnode list >/dev/null 2>&1; then
  port=$(echo "$ROS_MASTER_URI" | sed -E 's#.*:([0-9]+)/?$#\1#')
  echo "run_sim: starting rosmaster on port $port"
  rosmaster --core -p "$port" >/dev/null 2>&1 &
  master_pid=$!
  for _ in $(seq 50); do rosnode list >/dev/null 2>&1 && break; sleep 0.1; done
fi
echo "run_sim: ROS_MASTER_URI=$ROS_MASTER_URI; try 'rostopic hz /scan' in another shell"
rosrun box2d_sim sim_node "$@" &
sim_pid=$!
wait "$sim_pid"
