"""Gymnasium envs over the project's own core classes (no second copy of anything).

`InProcessNavEnv` calls the simulator core (`box2d_sim.simulation.Simulation`), the costmap
core (`drl_local_planner.costmap.LocalCostmap`, updated exactly as `costmap_node` does it),
the global planner and the planner's `ObservationBuilder` directly. The ROS bridge env
(`training.ros_env`) drives the same classes through topics and services; `NavTask` holds
what both share: the reward, termination and the episode's global path.

Observation: `{"maps": float32 (3, 60, 60) oldest..newest, "vector": float32 (goal x, goal y
in the robot frame, v, w)}`. Action: Discrete(28), the paper's action table.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import gymnasium as gym
import numpy as np

from box2d_sim.config import check, load_dataclass
from box2d_sim.simulation import Simulation, SimulationConfig
from drl_local_planner.actions import ActionTable
from drl_local_planner.costmap import CostmapConfig, LocalCostmap, ScanInput
from drl_local_planner.global_planner import PlanningError, plan_path
from drl_local_planner.observation import Observation, ObservationBuilder, ObservationConfig
from drl_local_planner.planner import straight_path
from drl_local_planner.safety import CostmapView, StopZone
from training.goal_distance import GoalDistanceField

__all__ = [
    "InProcessNavEnv",
    "NavEnvBase",
    "NavEnvConfig",
    "NavTask",
    "RewardConfig",
    "VecNavEnv",
    "make_vec_env",
]

#: Scenario keys the curriculum may change at each reset (SimulationConfig names).
CURRICULUM_KEYS = (
    "num_static_obstacles",
    "num_moving_obstacles",
    "min_goal_distance",
    "max_goal_distance",
    "arena_size",
    "family",
)


PROGRESS_MEASURES = ("straight", "path")


@dataclass
class RewardConfig:
    """The paper's reward; every weight is a config value."""

    arrival: float = 500.0
    collision: float = -500.0
    step: float = -5.0
    progress_per_metre: float = 100.0
    """eps: reward per metre of progress towards the goal. The paper's eps = 10 only adds up
    with distances in 0.1 m cells, i.e. 100 per metre; see README (reward scale)."""
    goal_tolerance: float = 0.2
    """Arrival: closer to the goal than this [m]."""
    progress: str = "straight"
    """What "closer to the goal" measures: ``straight``, the straight-line distance (the
    paper's), or ``path``, the distance through the static world's free space for the
    robot's footprint (``training.goal_distance``), which falls along a detour round a wall
    instead of rising. Arrival is the straight-line distance either way."""
    no_progress: float = 0.0
    """Reward per step at the full time since progress, scaled by the observation's time
    since progress (0 just after progress, 1 from ``observation.progress_horizon`` periods
    without it on). Negative: standing still, or turning in place, costs more the longer it
    lasts. The paper's reward has none (0.0). With gamma 0.99 and the step reward -5, a
    robot that stands forever is worth -5 / (1 - 0.99) = -500, a collision's reward, so the
    paper's reward cannot tell an endless stall from a crash; -5 here makes it -1000. It is
    a function of the observation (Markov) only with the time since progress in it, so it
    needs ``observation.progress_horizon`` > 0."""

    def __post_init__(self) -> None:
        tolerance = self.goal_tolerance
        check(tolerance > 0.0, "goal_tolerance", f"must be > 0, got {tolerance}")
        check(
            self.progress in PROGRESS_MEASURES,
            "progress",
            f"must be one of {list(PROGRESS_MEASURES)}, got {self.progress!r}",
        )


@dataclass
class NavEnvConfig:
    """The training config's `env:` block; every sub-block is checked when this is built."""

    sim: Dict[str, Any] = field(default_factory=lambda: {"generate": True})
    """SimulationConfig fields (the scenario generator by default)."""
    costmap: Dict[str, Any] = field(default_factory=dict)
    """CostmapConfig fields (defaults match costmap_node's)."""
    observation: Dict[str, Any] = field(default_factory=dict)
    """ObservationConfig fields."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_steps: int = 300
    """Episode limit (truncation) [steps]."""
    plan_resolution: float = 0.05
    """Raster of the static world for the episode's global path [m]."""
    stop_zone: bool = False
    """Train through the deployed stop zone: an action whose footprint, swept along its arc
    for one control period plus the braking at the robot's own deceleration (the node's
    ``~stop_zone_decel``), would touch a lethal cell of the local costmap is executed as a
    zero command, as planner_node's safety layer does. The transition keeps the action the
    policy chose, so the network learns that pressing into an obstacle moves nothing
    (deployed, the safety layer holds such a robot still; without this, training episodes
    end at contact and never show those states). Stepping only (``step``); evaluation's
    ``step_velocity`` gets commands the planner's own safety layer has filtered."""

    def __post_init__(self) -> None:
        # sim, costmap and observation stay plain dicts (the ROS transport passes them on as
        # rosparams), but each is loaded into the dataclass that will consume it now, so a
        # typo is named here and not inside an env constructor minutes later.
        load_dataclass(SimulationConfig, self.sim, "sim")
        load_dataclass(CostmapConfig, self.costmap, "costmap")
        observation = load_dataclass(ObservationConfig, self.observation, "observation")
        if isinstance(self.reward, dict):
            self.reward = load_dataclass(RewardConfig, self.reward, "reward")
        check(
            self.reward.no_progress == 0.0 or observation.progress_horizon > 0,
            "reward.no_progress",
            f"{self.reward.no_progress} needs observation.progress_horizon > 0 (the time since"
            " progress it is scaled by must be in the observation), got progress_horizon"
            f" {observation.progress_horizon}",
        )
        check(self.max_steps >= 1, "max_steps", f"must be >= 1, got {self.max_steps}")
        check(
            self.plan_resolution > 0.0,
            "plan_resolution",
            f"must be > 0, got {self.plan_resolution}",
        )

    @classmethod
    def from_dict(cls, data: Optional[Dict[str, Any]], where: str = "env") -> NavEnvConfig:
        """From the YAML `env:` mapping; ConfigError (a ValueError) names any bad key."""
        return load_dataclass(cls, data, where)


class NavTask:
    """Reward, termination and global path of one episode; shared by both transports."""

    def __init__(self, reward: RewardConfig, max_steps: int) -> None:
        self.reward_cfg = reward
        self.max_steps = max_steps
        self.goal = (0.0, 0.0)
        self.steps = 0
        self.previous_distance = 0.0
        self.goal_distance: Optional[GoalDistanceField] = None

    def start(
        self,
        robot_xy,
        goal_xy,
        max_steps: Optional[int] = None,
        static: Optional[Tuple[np.ndarray, float, Tuple[float, float]]] = None,
        robot_radius: float = 0.0,
    ) -> None:
        """A new episode; ``max_steps`` overrides the configured limit for this one only.
        ``static`` (grid, resolution, origin) and ``robot_radius`` are the world the
        ``path`` progress measure is computed on; the ``straight`` one needs neither."""
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        self.steps = 0
        self.episode_max_steps = self.max_steps if max_steps is None else int(max_steps)
        self.goal_distance = None
        if self.reward_cfg.progress == "path":
            if static is None:
                raise ValueError("reward.progress 'path' needs the episode's static map")
            grid, resolution, origin = static
            self.goal_distance = GoalDistanceField(
                grid, resolution, origin, self.goal, robot_radius
            )
        self.previous_distance = self.progress_distance(robot_xy)

    def distance(self, robot_xy) -> float:
        """Straight-line distance to the goal [m] (arrival, and the episode facts)."""
        return math.hypot(self.goal[0] - robot_xy[0], self.goal[1] - robot_xy[1])

    def progress_distance(self, robot_xy) -> float:
        """The distance whose decrease the progress term pays for (``reward.progress``)."""
        if self.goal_distance is None:
            return self.distance(robot_xy)
        return self.goal_distance.distance(robot_xy)

    def step(
        self, robot_xy, collided: bool, without_progress: float = 0.0
    ) -> Tuple[float, bool, bool, Dict[str, Any]]:
        """(reward, terminated, truncated, facts) after one control period.
        ``without_progress`` is the observation's time since progress, 0..1, which
        ``reward.no_progress`` is scaled by."""
        cfg = self.reward_cfg
        self.steps += 1
        distance = self.distance(robot_xy)
        arrived = distance < cfg.goal_tolerance
        # The straight-line measure is the distance just computed: no second hypot per step.
        progress_distance = (
            distance if self.goal_distance is None else self.goal_distance.distance(robot_xy)
        )
        reward = cfg.step + cfg.progress_per_metre * (self.previous_distance - progress_distance)
        reward += cfg.no_progress * without_progress
        if collided:
            reward += cfg.collision
        elif arrived:
            reward += cfg.arrival
        self.previous_distance = progress_distance
        terminated = bool(collided or arrived)
        limit = getattr(self, "episode_max_steps", self.max_steps)
        truncated = bool(not terminated and self.steps >= limit)
        facts = {
            "arrived": bool(arrived and not collided),
            "collision": bool(collided),
            "timeout": truncated,
            "distance": distance,
        }
        return float(reward), terminated, truncated, facts


def task_options(options: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """The ``options["task"]`` of a reset: a fixed ``start`` (x, y, yaw), ``goal`` (x, y) and
    ``max_steps``, each optional (world files only; generated worlds pick their own)."""
    task = dict((options or {}).get("task") or {})
    unknown = sorted(set(task) - {"start", "goal", "max_steps"})
    if unknown:
        raise ValueError(f"reset options: unknown task key(s) {unknown} (start, goal, max_steps)")
    return task


def episode_family(family: Any, rng: np.random.Generator) -> Optional[str]:
    """The world family of one episode: a stage's ``family`` as it is, or one draw from a
    list of families (a family mix), so that every env of a vector env sees the whole mix."""
    if isinstance(family, (list, tuple)):
        return str(family[int(rng.integers(len(family)))])
    return family


def global_path(static_grid, resolution, origin, start_xy, goal_xy, robot_radius) -> np.ndarray:
    """The episode's plan: A* on the static raster, a straight line if A* finds none."""
    try:
        return plan_path(static_grid, resolution, origin, start_xy, goal_xy, robot_radius)
    except PlanningError:
        # The generator guarantees a path for the footprint; a raster-rounding miss is
        # no reason to lose the episode.
        return straight_path(start_xy, goal_xy)


def obs_dict(observation: Observation) -> Dict[str, np.ndarray]:
    return {"maps": observation.maps, "vector": observation.vector}


class NavEnvBase(gym.Env):
    """What both transports share: spaces, action table, observation builder, task."""

    metadata = {"render_modes": []}

    def __init__(self, config: Optional[NavEnvConfig] = None) -> None:
        self.cfg = config or NavEnvConfig()
        self.obs_cfg = ObservationConfig(**self.cfg.observation)
        self.actions = ActionTable()
        self.builder = ObservationBuilder(self.obs_cfg)
        self.task = NavTask(self.cfg.reward, self.cfg.max_steps)
        self.curriculum: Dict[str, Any] = {}
        self.path = np.zeros((0, 2))
        self._stop_zone: Optional[StopZone] = None
        size = self.obs_cfg.size
        self.observation_space = gym.spaces.Dict(
            {
                "maps": gym.spaces.Box(0.0, 1.0, (self.obs_cfg.history, size, size), np.float32),
                "vector": gym.spaces.Box(-np.inf, np.inf, (self.obs_cfg.vector_dim,), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(self.actions.n_actions)

    def planner_inputs(self):
        """What a deployed local planner gets this step (``local_planner.PlannerInputs``)."""
        raise NotImplementedError

    def without_progress(self) -> float:
        """The observation's time since progress, 0..1 (0 without ``progress_horizon``): what
        ``reward.no_progress`` is scaled by. Counted per observation built, so a step with
        ``observe=False`` leaves it as it was."""
        horizon = self.obs_cfg.progress_horizon
        if horizon <= 0:
            return 0.0
        return min(self.builder.periods_since_progress, horizon) / horizon

    def clear_costmap(self) -> None:
        """Forget the local costmap's obstacles, as costmap_node's ``clear_costmaps`` does
        (the recovery behaviour ``clear_costmap``); the next scan fills it again."""
        raise NotImplementedError

    def replan(self) -> None:
        """Plan again from the robot's pose now, as planner_node does at ``planner_frequency``;
        a failed plan keeps the old one (as the node does)."""
        raise NotImplementedError

    def _replanned(self, static, robot_xy, radius: float) -> None:
        grid, resolution, origin = static
        try:
            self.path = plan_path(grid, resolution, origin, robot_xy, self.task.goal, radius)
        except PlanningError:
            return  # e.g. the robot grazes an inflated cell: the node keeps its old plan too

    def set_curriculum(self, params: Dict[str, Any]) -> None:
        """Scenario settings for the following resets (SimulationConfig names)."""
        unknown = sorted(set(params) - set(CURRICULUM_KEYS))
        if unknown:
            raise ValueError(f"curriculum: unknown scenario key(s) {unknown}")
        self.curriculum = dict(params)

    def step(self, action):
        v, w = self.actions.command(int(action))
        reason = self.stop_zone_reason(v, w) if self.cfg.stop_zone else None
        if reason is not None:
            v, w = 0.0, 0.0
        obs, reward, terminated, truncated, info = self.step_velocity(v, w)
        info["stop_zone"] = reason
        return obs, reward, terminated, truncated, info

    def stop_zone_reason(self, v: float, w: float) -> Optional[str]:
        """Why the deployed stop zone would zero (v, w) now; None when it lets it pass."""
        raise NotImplementedError

    def step_velocity(self, v: float, w: float, observe: bool = True):
        """One control period under (v, w). ``observe=False`` skips building the policy
        observation (the obs returned is None): evaluation's planners build their own from
        ``planner_inputs()``, so the env's copy would be built for nothing every step."""
        raise NotImplementedError


class InProcessNavEnv(NavEnvBase):
    """One world, stepped in-process; same classes, same order of updates as the ROS graph."""

    def __init__(self, config: Optional[NavEnvConfig] = None) -> None:
        super().__init__(config)
        self.sim = Simulation(SimulationConfig(**dict(self.cfg.sim)))
        self.costmap_cfg = CostmapConfig(**self.cfg.costmap)
        self.costmap = LocalCostmap(self.costmap_cfg)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        params = {**self.curriculum, **((options or {}).get("scenario", {}))}
        params["family"] = episode_family(params.get("family"), self.np_random)
        task = task_options(options)
        episode = self.sim.reset(
            seed=episode_seed,
            num_static=params.get("num_static_obstacles"),
            num_moving=params.get("num_moving_obstacles"),
            min_goal_distance=params.get("min_goal_distance"),
            max_goal_distance=params.get("max_goal_distance"),
            arena_size=params.get("arena_size"),
            family=params.get("family"),
            start=task.get("start"),
            goal=task.get("goal"),
        )
        self.costmap = LocalCostmap(self.costmap_cfg)
        self.builder.reset()
        grid, origin = self.sim.rasterize(self.cfg.plan_resolution)
        self._static = (grid.astype(np.int8), self.cfg.plan_resolution, origin)
        pose = self.sim.robot_pose()
        self.path = global_path(*self._static, pose[:2], episode.goal, self.sim.footprint_radius())
        self.task.start(
            pose[:2],
            episode.goal,
            task.get("max_steps"),
            static=self._static,
            robot_radius=self.sim.footprint_radius(),
        )
        observation = self._observe(self.sim.last_report, pose)
        info = {
            "episode_seed": episode_seed,
            "world_id": episode.world_id,
            "start": episode.start,
            "goal": episode.goal,
        }
        return obs_dict(observation), info

    def _update_costmap(self, report, pose) -> None:
        # The order costmap_node uses for each scan: move the window to the robot, then
        # mark/clear, then inflate.
        x, y, _ = pose
        for reading in self.sim.laser_readings(report):
            self.costmap.update_origin(x, y)
            self.costmap.mark_and_clear(
                ScanInput(
                    reading.angle_min,
                    reading.angle_increment,
                    reading.range_min,
                    reading.range_max,
                    reading.ranges,
                ),
                reading.laser_pose,
            )
            self.costmap.compute_costs()

    def _observe(self, report, pose=None, observe: bool = True) -> Optional[Observation]:
        """Costmap update and observation; `pose` is the sim's robot pose now (read if None)."""
        if pose is None:
            pose = self.sim.robot_pose()
        self._update_costmap(report, pose)
        if not observe:
            return None
        return self.builder.build(
            self.costmap.occupancy(),
            self.costmap.resolution,
            self.costmap.origin,
            pose,
            self.path,
            self.sim.robot_velocity(),
        )

    def step_velocity(self, v: float, w: float, observe: bool = True):
        self.sim.command(v, w)
        report = self.sim.step()
        pose = self.sim.robot_pose()
        observation = self._observe(report, pose, observe)
        reward, terminated, truncated, facts = self.task.step(
            pose[:2], bool(report.collisions), self.without_progress()
        )
        info = dict(
            facts, pose=pose, goal=self.task.goal, hit=sorted({c.hit for c in report.collisions})
        )
        obs = None if observation is None else obs_dict(observation)
        return obs, reward, terminated, truncated, info

    def stop_zone_reason(self, v: float, w: float) -> Optional[str]:
        radius = self.sim.footprint_radius()
        decel = self.sim.drive.config.max_linear_accel
        zone = self._stop_zone
        if zone is None or (zone.footprint_radius, zone.brake_decel) != (radius, decel):
            # The node's stop zone, configured for this robot: its radius (which may change
            # per episode) and the deceleration its base brakes at (~stop_zone_decel).
            zone = StopZone(radius, horizon=self.sim.control_period, brake_decel=decel)
            self._stop_zone = zone
        grid, resolution, origin = self.costmap_view()
        return zone.check(CostmapView(grid, resolution, tuple(origin), self.robot_pose()), (v, w))

    def planner_inputs(self):
        from drl_local_planner.local_planner import PlannerInputs

        # The costmap frame is the world frame here (the sim's map -> odom is the identity);
        # every input is as fresh as the step, as in the lock-step ROS graph. The time goes
        # through whole nanoseconds, as a ROS stamp does, so that the goal monitor's patience
        # test flips at the same step on both transports.
        now = round(self.sim.time * 1e9) * 1e-9
        return PlannerInputs(
            grid=self.costmap.occupancy(),
            resolution=self.costmap.resolution,
            origin=self.costmap.origin,
            robot_pose=self.robot_pose(),
            velocity=self.robot_velocity(),
            plan=self.path,
            now=now,
            stamps={"costmap": now, "odom": now, "scan": now},
            scan=self.last_scan(),
        )

    def replan(self) -> None:
        self._replanned(self._static, self.sim.robot_pose()[:2], self.sim.footprint_radius())

    def clear_costmap(self) -> None:
        self.costmap = LocalCostmap(self.costmap_cfg)

    # Classical baselines read the robot state, the raw sensors and the costmap.
    def robot_pose(self) -> Tuple[float, float, float]:
        return tuple(self.sim.robot_pose())

    def robot_velocity(self) -> Tuple[float, float]:
        return tuple(self.sim.robot_velocity())

    def last_scan(self):
        scans = self.sim.laser_readings(self.sim.last_report)
        return scans[-1] if scans else None

    def costmap_view(self) -> Tuple[np.ndarray, float, Tuple[float, float]]:
        return self.costmap.occupancy(), self.costmap.resolution, self.costmap.origin

    def describe(self) -> Dict[str, Any]:
        return {
            "sim": dict(self.cfg.sim),
            "costmap": dict(self.cfg.costmap),
            "observation": self.obs_cfg.to_dict(),
            "reward": asdict(self.cfg.reward),
            "max_steps": self.cfg.max_steps,
        }


class VecNavEnv:
    """N in-process envs stepped in turn, auto-resetting finished episodes.

    The obs returned for a finished env is the first obs of its next episode; the last obs
    of the finished one is in `infos[i]["final_obs"]`, its summary in `infos[i]["episode"]`.
    """

    def __init__(self, envs: List[InProcessNavEnv]) -> None:
        self.envs = envs
        self.num_envs = len(envs)
        self.action_space = envs[0].action_space
        self.observation_space = envs[0].observation_space
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    def set_curriculum(self, params: Dict[str, Any]) -> None:
        for env in self.envs:
            env.set_curriculum(params)

    def reset(self, seed: Optional[int] = None):
        observations, infos = [], []
        for i, env in enumerate(self.envs):
            obs, info = env.reset(seed=None if seed is None else seed + i)
            observations.append(obs)
            infos.append(info)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        return _stack(observations), infos

    def step(self, actions: np.ndarray):
        observations, rewards, terminated, truncated, infos = [], [], [], [], []
        for i, (env, action) in enumerate(zip(self.envs, actions)):
            obs, reward, term, trunc, info = env.step(int(action))
            self._returns[i] += reward
            self._lengths[i] += 1
            if term or trunc:
                info["final_obs"] = obs
                info["episode"] = {
                    "return": float(self._returns[i]),
                    "length": int(self._lengths[i]),
                    "success": info["arrived"],
                    "collision": info["collision"],
                    "timeout": info["timeout"],
                }
                self._returns[i], self._lengths[i] = 0.0, 0
                obs, reset_info = env.reset()
                info["reset_info"] = reset_info
            observations.append(obs)
            rewards.append(reward)
            terminated.append(term)
            truncated.append(trunc)
            infos.append(info)
        return (
            _stack(observations),
            np.asarray(rewards, dtype=np.float32),
            np.asarray(terminated),
            np.asarray(truncated),
            infos,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _stack(observations: List[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def make_vec_env(num_envs: int, seed: int = 0, **env_kwargs) -> VecNavEnv:
    """`num_envs` in-process worlds; `env_kwargs` are NavEnvConfig fields."""
    config = NavEnvConfig.from_dict(env_kwargs)
    envs = [InProcessNavEnv(config) for _ in range(num_envs)]
    vec = VecNavEnv(envs)
    return vec
