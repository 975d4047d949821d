"""Acting: epsilon-greedy over a vectorised env, with the transitions packed for the replay.

The single-process trainer (training.trainer) and every Ape-X actor (training.apex) step
their envs through a :class:`Collector`, so for the same env seed, weights, epsilon and
random stream both hand the learner the same transitions. A collector's output is
:class:`~training.replay.Steps` with leading axes (vector steps, envs), which
``PrioritizedReplay.extend`` stores env by env, and the summaries of the episodes that
ended, in the order they ended.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from training.d3qn import epsilon_greedy
from training.replay import Steps, pack_steps

__all__ = ["Collector", "EnvSpec", "Episode", "QFunction", "env_spec"]

QFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(maps (n, H, S, S) float32, vector (n, V) float32) -> Q values (n, actions)."""

Episode = Tuple[int, Dict[str, Any]]
"""(env index within the collector, ``infos[i]["episode"]`` of the env that finished it)."""


class EnvSpec(NamedTuple):
    """What the learner needs to know of envs it may not hold: the replay's shapes
    (``observation_space``) and, for exported networks, the action table and observation
    config of the worlds (None for stand-in envs)."""

    observation_space: Any
    actions: Any
    obs_cfg: Any


def env_spec(env: Any) -> EnvSpec:
    """The :class:`EnvSpec` of a VecNavEnv-like object."""
    first = getattr(env, "envs", [None])[0]
    return EnvSpec(
        getattr(env, "observation_space", None),
        getattr(first, "actions", None),
        getattr(first, "obs_cfg", None),
    )


class Collector:
    """Steps an auto-resetting vectorised env (the VecNavEnv contract) epsilon-greedily.

    ``steps`` counts the transitions made so far (all envs together); ``epsilon(steps)``
    is asked before each vector step, so a schedule over the run's env steps (the
    reference trainer's) and a constant (an Ape-X actor's) are both a function of it.
    ``starts[i]`` says whether env i's current observation is the first of its episode.
    """

    def __init__(self, env: Any, rng: np.random.Generator) -> None:
        self.env = env
        self.rng = rng
        self.num_envs = int(env.num_envs)
        self.obs: Dict[str, np.ndarray] = {}
        self.starts = np.ones(self.num_envs, dtype=bool)
        self.steps = 0

    def reset(self, seed: Optional[int], steps: int = 0) -> None:
        """New episodes in every env (env i seeded ``seed + i``); ``steps`` so far."""
        self.obs, _ = self.env.reset(seed=seed)
        self.starts[:] = True
        self.steps = int(steps)

    def collect(
        self, q_values: QFunction, epsilon: Callable[[int], float], vector_steps: int
    ) -> Tuple[Steps, List[Episode]]:
        """``vector_steps`` steps of every env: the packed transitions (vector_steps, envs)
        and the episodes that ended, in order."""
        packed, episodes = [], []
        for _ in range(int(vector_steps)):
            maps = np.asarray(self.obs["maps"], dtype=np.float32)
            vector = np.asarray(self.obs["vector"], dtype=np.float32)
            actions = epsilon_greedy(q_values(maps, vector), epsilon(self.steps), self.rng)
            next_obs, rewards, terminated, truncated, infos = self.env.step(actions)
            # the auto-reset env returns the new episode's first obs; the replay needs the last
            true_next = {k: np.array(v, copy=True) for k, v in next_obs.items()}
            for i, info in enumerate(infos):
                if terminated[i] or truncated[i]:
                    for k in true_next:
                        true_next[k][i] = info["final_obs"][k]
                if "episode" in info:
                    episodes.append((i, info["episode"]))
            step = (self.starts, self.obs, actions, rewards, true_next, terminated, truncated)
            packed.append(pack_steps(*step))
            self.starts = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
            self.obs = next_obs
            self.steps += self.num_envs
        return Steps(*(np.concatenate(field) for field in zip(*packed))), episodes
