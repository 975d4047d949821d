"""Curriculum: advancement rule, default stages, config errors, resume state."""

from __future__ import annotations

import pytest

from training.curriculum import DEFAULT_STAGES, Curriculum, CurriculumConfig, CurriculumError


def test_default_curriculum_grows_obstacles_and_goal_distance():
    stages = Curriculum().config.stages
    assert len(stages) == 5 and stages == DEFAULT_STAGES
    assert stages[0]["num_static_obstacles"] == 2 and stages[-1]["num_static_obstacles"] == 12
    assert (stages[0]["min_goal_distance"], stages[0]["max_goal_distance"]) == (1.0, 2.0)
    assert (stages[-1]["min_goal_distance"], stages[-1]["max_goal_distance"]) == (2.0, 6.0)
    assert [s["num_moving_obstacles"] for s in stages] == sorted(
        s["num_moving_obstacles"] for s in stages
    )


def test_advances_after_min_episodes_at_threshold_and_stays_on_the_last():
    stages = [{"num_static_obstacles": n} for n in (1, 2, 3)]
    cur = Curriculum(stages, threshold=0.75, window=4, min_episodes=6)
    # 5 successes: not yet min_episodes
    assert [cur.record(True) for _ in range(5)] == [False] * 5
    assert cur.record(False) is True  # 6 episodes, last 4 = T T T F -> 0.75
    assert cur.stage == 1 and cur.params == {"num_static_obstacles": 2}
    outcomes = [True, False, True, False, True, False, True, True, True]
    advanced = [cur.record(x) for x in outcomes]
    # 6th and 7th: last 4 = T F T F, F T F T -> 0.5; 8th: T F T T -> 0.75
    assert advanced.index(True) == 7
    assert cur.stage == 2
    assert not any(cur.record(True) for _ in range(20))  # last stage
    assert cur.stage == 2


def test_state_round_trip():
    cur = Curriculum([{"num_static_obstacles": 1}, {"num_static_obstacles": 2}], 0.5, 2, 3)
    cur.record(True)
    cur.record(False)
    other = Curriculum([{"num_static_obstacles": 1}, {"num_static_obstacles": 2}], 0.5, 2, 3)
    other.load_state_dict(cur.state_dict())
    assert other.record(True) is cur.record(True) is True
    with pytest.raises(CurriculumError, match="stages differ"):
        Curriculum().load_state_dict(cur.state_dict())


def test_config_errors_name_the_key():
    with pytest.raises(CurriculumError, match=r"^curriculum\.treshold: unknown key"):
        CurriculumConfig.from_dict({"treshold": 0.5})
    with pytest.raises(CurriculumError, match=r"^curriculum\.stages\[0\]\.obstacles: unknown key"):
        CurriculumConfig.from_dict({"stages": [{"obstacles": 3}]})
    with pytest.raises(
        CurriculumError, match=r"^curriculum\.stages\[1\]\.num_static_obstacles: expected an int"
    ):
        CurriculumConfig.from_dict({"stages": [{}, {"num_static_obstacles": "many"}]})
    with pytest.raises(CurriculumError, match=r"^curriculum\.window: expected an integer"):
        CurriculumConfig.from_dict({"window": 2.5})
    with pytest.raises(CurriculumError, match="min_goal_distance <= max_goal_distance"):
        CurriculumConfig(stages=[{"min_goal_distance": 3.0, "max_goal_distance": 1.0}])
    with pytest.raises(CurriculumError, match="min_episodes >= window"):
        CurriculumConfig(window=10, min_episodes=5)


def test_a_stage_may_mix_world_families_and_each_episode_draws_one():
    import numpy as np

    from training.envs import InProcessNavEnv, NavEnvConfig, episode_family

    CurriculumConfig(stages=[{"family": ["clutter", "warehouse", "traps"]}])
    for bad in (["clutter", "forest"], []):
        with pytest.raises(CurriculumError, match="family"):
            CurriculumConfig(stages=[{"family": bad}])
    rng = np.random.default_rng(0)
    draws = {episode_family(["clutter", "traps"], rng) for _ in range(50)}
    assert draws == {"clutter", "traps"}
    assert episode_family("warehouse", rng) == "warehouse"
    assert episode_family(None, rng) is None
    # Through the env: the world family of each episode comes from the mix.
    env = InProcessNavEnv(NavEnvConfig())
    env.set_curriculum({"num_static_obstacles": 4, "family": ["warehouse", "traps"]})
    ids = [env.reset(seed=s)[1]["world_id"] for s in range(8)]
    env.close()
    families = {f for f in ("warehouse", "traps") if any(f"_{f}_" in i for i in ids)}
    assert families == {"warehouse", "traps"}, ids
