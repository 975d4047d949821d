"""The ROS bridge env against the in-process env: same seed and actions -> same episode."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from training.envs import InProcessNavEnv, NavEnvConfig

pytestmark = pytest.mark.ros

CONFIG = NavEnvConfig(
    sim={
        "generate": True,
        "num_static_obstacles": 8,
        "num_moving_obstacles": 2,
        "min_goal_distance": 2.0,
        "max_goal_distance": 5.0,
    }
)


# The time since progress as a fifth input and the reward's cost on it: both transports
# must count it the same way, or the same run would learn another reward over ROS.
CONFIG_NO_PROGRESS = NavEnvConfig(
    sim=dict(CONFIG.sim),
    observation={"progress_horizon": 10},
    reward={"no_progress": -5.0},
)


@pytest.fixture(params=["paper", "no_progress"])
def bridge(request, ros_nodes, rospy_client, tmp_path):
    from training.ros_env import RosBridgeNavEnv

    config = CONFIG if request.param == "paper" else CONFIG_NO_PROGRESS
    env = RosBridgeNavEnv(ros_nodes.namespace, config, start_world=True, log_dir=tmp_path)
    try:
        yield env
    finally:
        env.close()


def test_bridge_and_in_process_give_identical_episodes(bridge):
    local = InProcessNavEnv(bridge.cfg)
    for seed in (7, 8):
        obs_a, info_a = bridge.reset(seed=seed)
        obs_b, info_b = local.reset(seed=seed)
        assert info_a["world_id"] == info_b["world_id"]
        np.testing.assert_array_equal(obs_a["maps"], obs_b["maps"])
        np.testing.assert_allclose(obs_a["vector"], obs_b["vector"], rtol=0, atol=1e-6)
        rng = np.random.default_rng(seed)
        steps = 0
        stuck_steps = 0  # steps whose reward carried the no_progress cost
        while True:
            # Mostly forward, so episodes end by arrival or collision as well as by time.
            action = int(rng.choice([17, 24, 10, 3, 26, 20]))
            a = bridge.step(action)
            b = local.step(action)
            steps += 1
            np.testing.assert_array_equal(a[0]["maps"], b[0]["maps"], err_msg=f"step {steps}")
            # The yaw crosses ROS as a quaternion: the float32 goal vector may differ by an ulp.
            np.testing.assert_allclose(a[0]["vector"], b[0]["vector"], rtol=0, atol=1e-6)
            assert a[1] == pytest.approx(b[1], abs=1e-6)
            assert a[2:4] == b[2:4]
            assert a[4]["collision"] == b[4]["collision"]
            stuck_steps += bridge.without_progress() > 0.0
            if a[2] or a[3]:
                break
        assert steps >= 1
        if bridge.cfg.reward.no_progress:
            assert stuck_steps > 0, "the episode never paid the no_progress cost"


def test_bridge_passes_check_env(bridge):
    check_env(bridge, skip_render_check=True)


def test_the_bridge_knows_when_costmap_node_is_wired_to_the_sim(ros_nodes, rospy_client):
    """Found by CI: the bridge waited only for its own connections, so a reset scan published
    before costmap_node had connected to the sim was lost and the reset timed out. It now also
    waits until sim_node reports a connection to costmap_node on each topic it reads."""
    from tests.test_costmap_node import rosrun_costmap_node
    from tests.test_sim_node import _wait_for
    from training.ros_env import unwired_topics

    ns = ros_nodes.namespace
    caller = rospy_client.get_name()
    sim = ros_nodes.rosrun("box2d_sim", "sim_node", "_mode:=lockstep")
    rospy_client.wait_for_service(f"{ns}/sim/reset", timeout=30.0)
    # costmap_node is not running: nothing of the sim's reaches it.
    assert unwired_topics(caller, f"{ns}/sim", f"{ns}/costmap") == ["(not registered)"]
    costmap = rosrun_costmap_node(ros_nodes)
    _wait_for(
        lambda: unwired_topics(caller, f"{ns}/sim", f"{ns}/costmap") == [],
        30.0,
        "costmap_node wired to the sim",
        costmap,
    )
    # Gone again: no longer wired (the master drops its registrations on shutdown).
    costmap.stop()
    _wait_for(lambda: unwired_topics(caller, f"{ns}/sim", f"{ns}/costmap") != [], 10.0, "unwired")
    assert sim.alive()
