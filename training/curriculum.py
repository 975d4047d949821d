"""Curriculum: scenario stages that grow obstacle count and start-goal distance.

The trainer calls :meth:`Curriculum.record` once per finished episode and, when it returns
True, hands :attr:`Curriculum.params` to ``VecNavEnv.set_curriculum`` (applied at each env's
next reset). A stage is passed when at least ``min_episodes`` episodes were played in it and
the success rate of its last ``window`` episodes reaches ``threshold``. The last stage is
kept for the rest of the run.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Mapping, Optional, Union

from box2d_sim.config import ConfigError, check, load_dataclass
from box2d_sim.scenario import FAMILIES

__all__ = [
    "DEFAULT_STAGES",
    "STAGE_KEYS",
    "Curriculum",
    "CurriculumConfig",
    "CurriculumError",
    "CurriculumStage",
]

# DESIGN.md section 7's prototype: 2 -> 12 static obstacles, goals 1-2 m -> 2-6 m.
DEFAULT_STAGES: List[Dict[str, Any]] = [
    {"num_static_obstacles": 2, "num_moving_obstacles": 0, "min_goal_distance": 1.0,
     "max_goal_distance": 2.0},
    {"num_static_obstacles": 4, "num_moving_obstacles": 0, "min_goal_distance": 1.0,
     "max_goal_distance": 3.0},
    {"num_static_obstacles": 6, "num_moving_obstacles": 1, "min_goal_distance": 1.5,
     "max_goal_distance": 4.0},
    {"num_static_obstacles": 9, "num_moving_obstacles": 2, "min_goal_distance": 2.0,
     "max_goal_distance": 5.0},
    {"num_static_obstacles": 12, "num_moving_obstacles": 3, "min_goal_distance": 2.0,
     "max_goal_distance": 6.0},
]  # fmt: skip


class CurriculumError(ConfigError):
    """A curriculum config is malformed, or a saved state does not fit it."""


@dataclass
class CurriculumStage:
    """The scenario settings one stage may set; a key left out keeps the env's own value.

    Stages travel as plain dicts (``VecNavEnv.set_curriculum``, the checkpoint's state); this
    class is what each dict is checked against.
    """

    num_static_obstacles: Optional[int] = None
    num_moving_obstacles: Optional[int] = None
    min_goal_distance: Optional[float] = None
    """[m]"""
    max_goal_distance: Optional[float] = None
    """[m]"""
    arena_size: Optional[float] = None
    """Side of the square arena [m]."""
    family: Optional[Union[str, List[str]]] = None
    """World family of the scenario generator (box2d_sim.scenario.FAMILIES), or a list of
    them: each episode draws one (a family mix)."""

    def __post_init__(self) -> None:
        for name in ("num_static_obstacles", "num_moving_obstacles"):
            count = getattr(self, name)
            check(count is None or count >= 0, name, f"must be >= 0, got {count}")
        check(
            self.arena_size is None or self.arena_size > 0,
            "arena_size",
            f"must be > 0, got {self.arena_size}",
        )
        families = self.family if isinstance(self.family, list) else [self.family]
        check(
            bool(families) and all(f is None or f in FAMILIES for f in families),
            "family",
            f"must be one of {', '.join(FAMILIES)} or a non-empty list of them, "
            f"got {self.family!r}",
        )
        lo, hi = self.min_goal_distance, self.max_goal_distance
        check(
            lo is None or hi is None or 0 < lo <= hi,
            "min_goal_distance",
            f"need 0 < min_goal_distance <= max_goal_distance, got {lo}, {hi}",
        )


STAGE_KEYS = tuple(f.name for f in fields(CurriculumStage))
"""Scenario parameters a stage may set (training.envs.CURRICULUM_KEYS)."""


@dataclass
class CurriculumConfig:
    """Stages and the rule to pass one; loaded from the ``curriculum:`` block of a config."""

    stages: List[Dict[str, Any]] = field(default_factory=lambda: [dict(s) for s in DEFAULT_STAGES])
    """Scenario parameters per stage, easiest first (keys from STAGE_KEYS)."""
    threshold: float = 0.8
    """Success rate over the window that passes a stage."""
    window: int = 100
    """Episodes the success rate is measured over."""
    min_episodes: int = 200
    """Episodes to play in a stage before it can be passed (>= window)."""

    def __post_init__(self) -> None:
        if not isinstance(self.stages, list) or not self.stages:
            raise CurriculumError("stages: must be a non-empty list")
        self.stages = [dict(s) if isinstance(s, Mapping) else s for s in self.stages]
        for i, stage in enumerate(self.stages):
            load_dataclass(CurriculumStage, stage, f"stages[{i}]", error=CurriculumError)
        if not 0.0 < float(self.threshold) <= 1.0:
            raise CurriculumError(f"threshold: must be in (0, 1], got {self.threshold}")
        if int(self.window) < 1 or int(self.min_episodes) < int(self.window):
            raise CurriculumError(
                f"window: need window >= 1 and min_episodes >= window, got "
                f"{self.window}, {self.min_episodes}"
            )

    @classmethod
    def from_dict(
        cls, data: Optional[Mapping[str, Any]], where: str = "curriculum"
    ) -> CurriculumConfig:
        """From the ``curriculum:`` block; CurriculumError names any bad key from the top."""
        return load_dataclass(cls, data, where, error=CurriculumError)


class Curriculum:
    """Tracks the current stage; ``record(success) -> advanced``."""

    def __init__(
        self,
        stages: Optional[List[Dict[str, Any]]] = None,
        threshold: float = 0.8,
        window: int = 100,
        min_episodes: int = 200,
    ) -> None:
        stages = [dict(s) for s in DEFAULT_STAGES] if stages is None else stages
        self.config = CurriculumConfig(stages, threshold, window, min_episodes)
        self.stage = 0
        self.episodes_in_stage = 0
        self._recent: deque = deque(maxlen=int(window))

    @classmethod
    def from_config(cls, cfg: CurriculumConfig) -> Curriculum:
        return cls(cfg.stages, cfg.threshold, cfg.window, cfg.min_episodes)

    @property
    def num_stages(self) -> int:
        return len(self.config.stages)

    @property
    def params(self) -> Dict[str, Any]:
        """Scenario parameters of the current stage (a copy)."""
        return dict(self.config.stages[self.stage])

    @property
    def success_rate(self) -> float:
        """Over the last ``window`` episodes of this stage (0 before any)."""
        return sum(self._recent) / len(self._recent) if self._recent else 0.0

    def record(self, success: bool) -> bool:
        """Count one finished episode; True when this moved to the next stage."""
        self.episodes_in_stage += 1
        self._recent.append(bool(success))
        last = self.stage == self.num_stages - 1
        if (
            last
            or self.episodes_in_stage < self.config.min_episodes
            or len(self._recent) < self.config.window
            or self.success_rate < self.config.threshold
        ):
            return False
        self.stage += 1
        self.episodes_in_stage = 0
        self._recent.clear()
        return True

    def state_dict(self) -> Dict[str, Any]:
        return {
            "stages": [dict(s) for s in self.config.stages],
            "stage": self.stage,
            "episodes_in_stage": self.episodes_in_stage,
            "recent": list(self._recent),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if list(state["stages"]) != self.config.stages:
            raise CurriculumError("saved curriculum stages differ from the configured ones")
        self.stage = int(state["stage"])
        self.episodes_in_stage = int(state["episodes_in_stage"])
        self._recent.clear()
        self._recent.extend(bool(x) for x in state["recent"])
