"""The one typed config loader (box2d_sim.config) and the config blocks built with it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Union

import pytest
import yaml

from box2d_sim.config import ConfigError, check, join_key, load_dataclass
from training.envs import NavEnvConfig, RewardConfig

CONFIGS = Path(__file__).resolve().parents[1] / "training" / "configs"


@dataclass
class _Limits:
    speed: float = 1.0

    def __post_init__(self) -> None:
        check(self.speed > 0, "speed", "must be > 0")


@dataclass
class _NodeParams:
    name: str = "node"
    limits: _Limits = field(default_factory=_Limits)
    gains: Dict[str, float] = field(default_factory=dict)
    topics: List[str] = field(default_factory=list)
    rate: Optional[float] = None
    mode: Union[int, str] = 0

    def __post_init__(self) -> None:
        # A node that names its parameters itself, as planner_node does.
        if self.name == "forbidden":
            raise ConfigError(f"~name must not be 'forbidden', got {self.name!r}")


def test_join_key_rosparam_and_dotted():
    assert join_key("~", "mode") == "~mode"
    assert join_key("/ns/", "mode") == "/ns/mode"
    assert join_key("env.sim", "seed") == "env.sim.seed"
    assert join_key("", "seed") == "seed"


def test_loads_nested_blocks_and_converts_types():
    params = load_dataclass(
        _NodeParams,
        {"limits": {"speed": 2}, "gains": {"p": 1}, "topics": ["a"], "rate": 5, "mode": "x"},
        "~",
    )
    assert params.limits == _Limits(2.0) and isinstance(params.limits.speed, float)
    assert params.gains == {"p": 1.0} and params.topics == ["a"]
    assert params.rate == 5.0 and params.mode == "x"
    assert load_dataclass(_NodeParams, None, "~") == _NodeParams()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"nmae": "a"}, r"^~nmae: unknown key \(known: gains, limits, mode, name, rate, topics\)"),
        ({"limits": {"sped": 1.0}}, r"^~limits\.sped: unknown key"),
        ({"limits": {"speed": "fast"}}, r"^~limits\.speed: expected a number, got str 'fast'"),
        ({"limits": {"speed": True}}, r"^~limits\.speed: expected a number, got bool"),
        ({"limits": {"speed": float("nan")}}, r"^~limits\.speed: NaN is not allowed"),
        ({"limits": {"speed": -1.0}}, r"^~limits\.speed: must be > 0$"),
        ({"gains": {"p": "high"}}, r"^~gains\.p: expected a number"),
        ({"topics": ["a", 3]}, r"^~topics\[1\]: expected a string, got int 3"),
        ({"rate": "often"}, r"^~rate: expected a number"),
        ({"mode": 1.5}, r"^~mode: float 1\.5 fits none of"),
        ({"name": "forbidden"}, r"^~name must not be 'forbidden'"),
        ([1, 2], r"^~: expected a mapping, got list"),
    ],
)
def test_a_bad_key_or_value_is_named_from_the_top(data, message):
    with pytest.raises(ConfigError, match=message):
        load_dataclass(_NodeParams, data, "~")


def test_config_error_is_a_value_error():
    # Training code and callers that only know "a bad value" catch ValueError.
    with pytest.raises(ValueError, match="unknown key"):
        load_dataclass(_Limits, {"x": 1}, "limits")


def test_a_module_gets_its_own_error_class_with_the_same_message():
    class LimitsError(ValueError):
        pass

    with pytest.raises(LimitsError, match=r"^limits\.speed: expected a number"):
        load_dataclass(_Limits, {"speed": "fast"}, "limits", error=LimitsError)
    with pytest.raises(LimitsError, match=r"^limits\.speed: must be > 0$"):
        load_dataclass(_Limits, {"speed": -1.0}, "limits", error=LimitsError)


def test_a_required_key_is_named():
    @dataclass
    class _Required:
        path: str

    with pytest.raises(ConfigError, match=r"^file\.yaml\.path: required key is missing"):
        load_dataclass(_Required, {}, "file.yaml")


# ------------------------------------------------------------------ the training env block


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"max_step": 10}, r"^env\.max_step: unknown key"),
        ({"sim": {"num_static": 3}}, r"^env\.sim\.num_static: unknown key"),
        ({"costmap": {"widht_m": 4.0}}, r"^env\.costmap\.widht_m: unknown key"),
        ({"observation": {"colour": 1}}, r"^env\.observation\.colour: unknown key"),
        ({"reward": {"arival": 1.0}}, r"^env\.reward\.arival: unknown key"),
    ],
)
def test_env_block_unknown_key_at_each_level_is_named(data, message):
    with pytest.raises(ConfigError, match=message):
        NavEnvConfig.from_dict(data)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"max_steps": "many"}, r"^env\.max_steps: expected an integer, got str 'many'"),
        ({"plan_resolution": True}, r"^env\.plan_resolution: expected a number, got bool"),
        ({"sim": {"arena_size": "big"}}, r"^env\.sim\.arena_size: expected a number"),
        ({"sim": {"generate": "yes"}}, r"^env\.sim\.generate: expected true or false"),
        ({"costmap": {"resolution": "fine"}}, r"^env\.costmap\.resolution: expected a number"),
        ({"observation": {"size": 1.5}}, r"^env\.observation\.size: expected an integer"),
        ({"reward": {"arrival": "lots"}}, r"^env\.reward\.arrival: expected a number"),
        ({"sim": [1, 2]}, r"^env\.sim: expected a mapping, got list"),
    ],
)
def test_env_block_wrong_type_is_named(data, message):
    with pytest.raises(ConfigError, match=message):
        NavEnvConfig.from_dict(data)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"max_steps": 0}, r"^env\.max_steps: must be >= 1"),
        ({"reward": {"goal_tolerance": 0.0}}, r"^env\.reward\.goal_tolerance: must be > 0"),
        ({"sim": {"control_period": -1.0}}, r"^env\.sim\.control_period: must be > 0"),
        ({"costmap": {"resolution": -0.1}}, r"^env\.costmap: resolution must be"),
        ({"observation": {"size": 4}}, r"^env\.observation: size must be >= 8"),
    ],
)
def test_env_block_bad_value_is_named(data, message):
    with pytest.raises(ConfigError, match=message):
        NavEnvConfig.from_dict(data)


def test_env_block_is_checked_when_built_directly_too():
    with pytest.raises(ConfigError, match=r"^sim\.num_static: unknown key"):
        NavEnvConfig(sim={"num_static": 3})
    with pytest.raises(ConfigError, match=r"^reward\.arival: unknown key"):
        NavEnvConfig(reward={"arival": 1.0})  # type: ignore[arg-type]


def test_env_block_loads_and_keeps_the_sub_blocks_as_given():
    cfg = NavEnvConfig.from_dict(
        {"sim": {"generate": True, "lidar_noise_std": 0.1}, "reward": {"arrival": 100}}
    )
    assert cfg.sim == {"generate": True, "lidar_noise_std": 0.1}
    assert cfg.reward == RewardConfig(arrival=100.0)
    assert NavEnvConfig.from_dict(None) == NavEnvConfig()


@pytest.mark.parametrize(
    "path", sorted(CONFIGS.rglob("*.yaml")), ids=lambda p: str(p.relative_to(CONFIGS))
)
def test_every_shipped_training_config_has_a_valid_env_block(path):
    data = yaml.safe_load(path.read_text())
    NavEnvConfig.from_dict(data.get("env"), where=f"{path.name}.env")


def test_ppo_config_checks_its_env_block_at_load_time():
    from training.ppo import PPOConfig, PPOConfigError

    with pytest.raises(PPOConfigError, match=r"^env\.reward\.arival: unknown key"):
        PPOConfig.from_dict({"env": {"reward": {"arival": 1.0}}})
    with pytest.raises(PPOConfigError, match=r"^env\.sim\.lidar_beams: expected an integer"):
        PPOConfig.from_dict({"env": {"sim": {"lidar_beams": "many"}}})


# ------------------------------------------------------- blocks that travel in checkpoints


def test_planner_blocks_name_a_bad_key_with_their_own_error_class():
    from drl_local_planner.actions import ActionTable, ActionTableError
    from drl_local_planner.architecture import ArchitectureConfig
    from drl_local_planner.costmap import CostmapConfig, CostmapError
    from drl_local_planner.observation import ObservationConfig, ObservationError

    with pytest.raises(ActionTableError, match=r"^action_table\.w_values: required key"):
        ActionTable.from_dict({"v_values": [0.1]})
    with pytest.raises(ActionTableError, match=r"^action_table\.v_values\[1\]: expected a num"):
        ActionTable.from_dict({"v_values": [0.1, "fast"], "w_values": [0.0]})
    with pytest.raises(ObservationError, match=r"^observation\.size: expected an integer"):
        ObservationConfig.from_dict({"size": "big"})
    with pytest.raises(CostmapError, match=r"^costmap\.resolution: expected a number"):
        CostmapConfig.from_dict({"resolution": True})
    with pytest.raises(ConfigError, match=r"^architecture\.hparams\.hidden: expected an integer"):
        ArchitectureConfig.from_dict({"hidden": 1.5})
    with pytest.raises(ConfigError, match=r"^architecture\.hparams\.depth: unknown key"):
        ArchitectureConfig.from_dict({"depth": 3})
