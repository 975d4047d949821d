"""Proportional prioritized replay (Schaul et al. 2016) that stores each map frame once.

Layout: the capacity is split into one circular segment per env (``slots_per_env =
capacity // num_envs``); flat slot index ``i = env * slots_per_env + row``. A slot is one
*step* of one env: the newest map frame of the observation at that step (uint8,
``round(value * 255)``), its vector, and the transition that starts there (action, reward,
terminated, truncated). The next observation of slot ``i`` is slot ``i + 1`` of the same
segment, so an episode of ``T`` transitions takes ``T + 1`` slots: the last one holds the
final observation (``infos["final_obs"]`` of an auto-resetting env) and starts no transition.

Stacks are rebuilt at sample time: with ``t`` the step of slot ``i`` within its episode,
frame ``k`` back is row ``row - min(k, t)``, so at an episode start the first frame repeats
exactly as :class:`~drl_local_planner.observation.ObservationBuilder` does (``[f0, f0, f0]``,
``[f0, f0, f1]``, ...). Segments never mix envs, and ``min(k, t)`` never reaches into the
previous episode. When the write pointer wraps and overwrites the oldest slot, the few
transitions whose history needed it are made unsampleable (priority 0).

Frames come back as ``q / 255``: within 1/510 of the env's values (costmap values k/100).

Memory: per slot ``S*S`` bytes of frame + 16 (vector) + 4 (action) + 4 (reward) + 2 (flags)
+ 4 (step) + 1 (valid) + 16 (two trees, float64, leaves; up to 2x for the power of two).
For 2e5 slots of 60x60: 0.72 GB frames + ~0.01 GB rest (:func:`replay_nbytes`). The
``state_dict`` (``.npz`` by :meth:`PrioritizedReplay.save`) is the same size uncompressed.
"""

from __future__ import annotations

import ast
import os
from typing import Any, Dict, Mapping, NamedTuple, Optional, Union

import numpy as np

from drl_local_planner.fileio import atomic_open

__all__ = ["Batch", "PrioritizedReplay", "ReplayError", "SumMinTree", "replay_nbytes"]


class ReplayError(ValueError):
    """The replay was used against its contract (bad shapes, broken episode stream)."""


class Batch(NamedTuple):
    """One sampled minibatch; maps float32 in [0, 1], oldest frame first."""

    maps: np.ndarray  # (B, H, S, S) float32
    vector: np.ndarray  # (B, V) float32
    actions: np.ndarray  # (B,) int64
    rewards: np.ndarray  # (B,) float32
    next_maps: np.ndarray  # (B, H, S, S) float32
    next_vector: np.ndarray  # (B, V) float32
    terminated: np.ndarray  # (B,) bool: no bootstrap
    truncated: np.ndarray  # (B,) bool: still bootstraps from next_obs
    weights: np.ndarray  # (B,) float32 importance-sampling weights, max 1 over the buffer
    indices: np.ndarray  # (B,) int64 slot indices for update_priorities


class SumMinTree:
    """Sum and min over ``capacity`` non-negative leaves; vectorised updates and lookups.

    Empty leaves are 0 in the sum tree and +inf in the min tree (never sampled).
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.size = 1
        while self.size < self.capacity:
            self.size *= 2
        self.sum = np.zeros(2 * self.size, dtype=np.float64)
        self.min = np.full(2 * self.size, np.inf, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.sum[1])

    @property
    def min_positive(self) -> float:
        return float(self.min[1])

    def leaves(self) -> np.ndarray:
        return self.sum[self.size : self.size + self.capacity]

    def set(self, indices: np.ndarray, values: np.ndarray) -> None:
        idx = np.asarray(indices, dtype=np.int64) + self.size
        values = np.asarray(values, dtype=np.float64)
        self.sum[idx] = values
        self.min[idx] = np.where(values > 0.0, values, np.inf)
        idx = np.unique(idx // 2)
        while idx[0] >= 1:
            self.sum[idx] = self.sum[2 * idx] + self.sum[2 * idx + 1]
            self.min[idx] = np.minimum(self.min[2 * idx], self.min[2 * idx + 1])
            if idx[0] == 1:
                break
            idx = np.unique(idx // 2)

    def find(self, values: np.ndarray) -> np.ndarray:
        """Leaf index for each prefix-sum value in [0, total); never a zero leaf."""
        u = np.asarray(values, dtype=np.float64).copy()
        node = np.ones(u.shape, dtype=np.int64)
        while node[0] < self.size:
            left = 2 * node
            left_sum = self.sum[left]
            # float round-off can leave u >= left_sum with an empty right subtree: stay left
            go_right = (u >= left_sum) & (self.sum[left + 1] > 0.0)
            u = np.where(go_right, u - left_sum, u)
            node = np.where(go_right, left + 1, left)
        return node - self.size

    def state_dict(self) -> Dict[str, np.ndarray]:
        return {"sum": self.sum.copy(), "min": self.min.copy()}

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        if state["sum"].shape != self.sum.shape:
            raise ReplayError(f"tree size {state['sum'].shape} != {self.sum.shape}")
        self.sum[:] = state["sum"]
        self.min[:] = state["min"]


def replay_nbytes(capacity: int, map_size: int = 60, vector_dim: int = 4) -> int:
    """Bytes of the preallocated arrays (see the module docstring)."""
    size = 1
    while size < capacity:
        size *= 2
    per_slot = map_size * map_size + 4 * vector_dim + 4 + 4 + 1 + 1 + 4 + 1
    return int(capacity * per_slot + 2 * 2 * size * 8)


class PrioritizedReplay:
    """Proportional PER over per-env step streams; see the module docstring.

    Use: ``add(env, obs, action, reward, next_obs, terminated, truncated)`` once per env step
    (or :meth:`add_batch` for all envs), where ``next_obs`` is the true next observation (the
    final one when the episode ended, not the auto-reset one). ``obs`` is only read at an
    episode start; later it is checked against what was stored (``validate``).
    """

    def __init__(
        self,
        capacity: int,
        num_envs: int = 1,
        history: int = 3,
        map_size: int = 60,
        vector_dim: int = 4,
        alpha: float = 0.6,
        eps: float = 1e-6,
        seed: Optional[int] = None,
        validate: bool = True,
    ) -> None:
        if num_envs < 1 or history < 1:
            raise ReplayError(f"num_envs and history must be >= 1, got {num_envs}, {history}")
        self.slots_per_env = int(capacity) // int(num_envs)
        if self.slots_per_env < history + 2:
            raise ReplayError(
                f"capacity {capacity} gives {self.slots_per_env} slots per env; need >= "
                f"{history + 2}"
            )
        if alpha < 0.0 or eps <= 0.0:
            raise ReplayError(f"alpha must be >= 0 and eps > 0, got {alpha}, {eps}")
        self.num_envs = int(num_envs)
        self.capacity = self.slots_per_env * self.num_envs
        self.history = int(history)
        self.map_size = int(map_size)
        self.vector_dim = int(vector_dim)
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.validate = bool(validate)
        n = self.capacity
        self.frames = np.zeros((n, map_size, map_size), dtype=np.uint8)
        self.vectors = np.zeros((n, vector_dim), dtype=np.float32)
        self.actions = np.zeros(n, dtype=np.int32)
        self.rewards = np.zeros(n, dtype=np.float32)
        self.terminated = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)
        self.step_in_episode = np.zeros(n, dtype=np.int32)
        self.valid = np.zeros(n, dtype=bool)
        self.tree = SumMinTree(n)
        self.max_priority = 1.0  # raw |td| + eps, before ** alpha
        self.next_row = np.zeros(self.num_envs, dtype=np.int64)  # next row to write, per env
        self.open_slot = np.full(self.num_envs, -1, dtype=np.int64)  # slot of the current obs
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ writing

    def __len__(self) -> int:
        """Sampleable transitions."""
        return int(np.count_nonzero(self.valid))

    @property
    def nbytes(self) -> int:
        arrays = (self.frames, self.vectors, self.actions, self.rewards, self.terminated)
        arrays += (self.truncated, self.step_in_episode, self.valid, self.tree.sum, self.tree.min)
        return int(sum(a.nbytes for a in arrays))

    def _quantize(self, maps: np.ndarray) -> np.ndarray:
        return np.rint(np.clip(maps, 0.0, 1.0) * 255.0).astype(np.uint8)

    def _write_slot(self, env: int, frame: np.ndarray, vector: np.ndarray, t: int) -> int:
        """Write one step at the env's next row; returns its flat slot index."""
        seg = self.slots_per_env
        row = int(self.next_row[env])
        slot = env * seg + row
        # Transitions whose history reached back to the overwritten (oldest) slot are lost.
        lost = [slot]
        for k in range(1, self.history):
            q = env * seg + (row + k) % seg
            if self.step_in_episode[q] >= k:
                lost.append(q)
        lost = np.asarray(lost, dtype=np.int64)
        self.valid[lost] = False
        self.tree.set(lost, np.zeros(len(lost)))
        self.frames[slot] = frame
        self.vectors[slot] = vector
        self.step_in_episode[slot] = t
        self.terminated[slot] = False
        self.truncated[slot] = False
        self.next_row[env] = (row + 1) % seg
        return slot

    def add(
        self,
        env: int,
        obs: Mapping[str, np.ndarray],
        action: int,
        reward: float,
        next_obs: Mapping[str, np.ndarray],
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Store one transition of env ``env`` (at max priority)."""
        if not 0 <= env < self.num_envs:
            raise ReplayError(f"env index {env} outside 0..{self.num_envs - 1}")
        maps = np.asarray(obs["maps"])
        next_maps = np.asarray(next_obs["maps"])
        shape = (self.history, self.map_size, self.map_size)
        if maps.shape != shape or next_maps.shape != shape:
            raise ReplayError(f"maps must be {shape}, got {maps.shape} and {next_maps.shape}")
        slot = int(self.open_slot[env])
        if slot < 0:  # episode start
            first = self._quantize(maps)
            if self.validate and not all(np.array_equal(f, first[-1]) for f in first):
                raise ReplayError(
                    f"env {env}: the first observation of an episode must repeat its frame "
                    "(ObservationBuilder's [f0, f0, f0])"
                )
            slot = self._write_slot(env, first[-1], np.asarray(obs["vector"]), 0)
        elif self.validate and not np.array_equal(self._quantize(maps[-1]), self.frames[slot]):
            raise ReplayError(
                f"env {env}: obs is not the next_obs of the previous add (pass the final obs, "
                "not the auto-reset one, as next_obs)"
            )
        t = int(self.step_in_episode[slot])
        nxt = self._write_slot(
            env, self._quantize(next_maps[-1]), np.asarray(next_obs["vector"]), t + 1
        )
        self.actions[slot] = int(action)
        self.rewards[slot] = float(reward)
        self.terminated[slot] = bool(terminated)
        self.truncated[slot] = bool(truncated)
        self.valid[slot] = True
        self.tree.set(np.array([slot]), np.array([self.max_priority**self.alpha]))
        self.open_slot[env] = -1 if (terminated or truncated) else nxt

    def add_batch(
        self,
        obs: Mapping[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: Mapping[str, np.ndarray],
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """One step of all envs (arrays with a leading num_envs axis)."""
        for e in range(self.num_envs):
            self.add(
                e,
                {k: v[e] for k, v in obs.items()},
                actions[e],
                rewards[e],
                {k: v[e] for k, v in next_obs.items()},
                terminated[e],
                truncated[e],
            )

    def end_episodes(self) -> None:
        """Forget the open episodes (e.g. envs reset on resume); stored transitions stay."""
        self.open_slot[:] = -1

    # ------------------------------------------------------------------ sampling

    def _stack(self, slots: np.ndarray, t: np.ndarray) -> np.ndarray:
        seg = self.slots_per_env
        base = (slots // seg) * seg
        row = slots % seg
        back = np.arange(self.history - 1, -1, -1)  # oldest first
        rows = (row[:, None] - np.minimum(back[None, :], t[:, None])) % seg
        return self.frames[base[:, None] + rows].astype(np.float32) / np.float32(255.0)

    def probabilities(self) -> np.ndarray:
        """P(i) = p_i^alpha / sum_k p_k^alpha for every slot (0 for unsampleable)."""
        return self.tree.leaves() / self.tree.total

    def sample(self, batch_size: int, beta: float) -> Batch:
        """``batch_size`` transitions drawn with P(i) ~ p_i^alpha (stratified, with repeats)."""
        n = len(self)
        if n == 0:
            raise ReplayError("cannot sample: the replay holds no complete transition")
        total = self.tree.total
        # one draw per equal segment of the total mass (Schaul et al., appendix B.2.1)
        bounds = np.arange(batch_size, dtype=np.float64) * (total / batch_size)
        u = bounds + self.rng.random(batch_size) * (total / batch_size)
        slots = self.tree.find(np.minimum(u, np.nextafter(total, 0.0)))
        p = self.tree.sum[slots + self.tree.size] / total
        p_min = self.tree.min_positive / total
        # w_i = (N P_i)^-beta / max_j (N P_j)^-beta, the max over the whole buffer
        weights = ((n * p) ** (-beta) / (n * p_min) ** (-beta)).astype(np.float32)
        return self.batch_at(slots, weights)

    def batch_at(self, indices: np.ndarray, weights: Optional[np.ndarray] = None) -> Batch:
        """The transitions at these slot indices (weights 1 unless given); no checks."""
        slots = np.asarray(indices, dtype=np.int64)
        if weights is None:
            weights = np.ones(len(slots), dtype=np.float32)
        seg = self.slots_per_env
        nxt = (slots // seg) * seg + (slots % seg + 1) % seg
        t = self.step_in_episode[slots].astype(np.int64)
        return Batch(
            maps=self._stack(slots, t),
            vector=self.vectors[slots].copy(),
            actions=self.actions[slots].astype(np.int64),
            rewards=self.rewards[slots].copy(),
            next_maps=self._stack(nxt, t + 1),
            next_vector=self.vectors[nxt].copy(),
            terminated=self.terminated[slots].copy(),
            truncated=self.truncated[slots].copy(),
            weights=weights,
            indices=slots,
        )

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """p_i = |td_i| + eps; slots overwritten since sampling are left alone."""
        indices = np.asarray(indices, dtype=np.int64)
        raw = np.abs(np.asarray(td_errors, dtype=np.float64)) + self.eps
        if not np.all(np.isfinite(raw)):
            raise ReplayError("td errors must be finite")
        keep = self.valid[indices]
        if np.any(keep):
            self.tree.set(indices[keep], raw[keep] ** self.alpha)
            self.max_priority = max(self.max_priority, float(raw[keep].max()))

    # ------------------------------------------------------------------ resume

    _ARRAYS = (
        "frames",
        "vectors",
        "actions",
        "rewards",
        "terminated",
        "truncated",
        "step_in_episode",
        "valid",
        "next_row",
        "open_slot",
    )

    def state_dict(self, copy: bool = True) -> Dict[str, Any]:
        """Arrays and scalars that restore this replay exactly, RNG included.

        ``copy=False`` gives views (cheap, for writing to disk at once).
        """
        state: Dict[str, Any] = {
            name: (getattr(self, name).copy() if copy else getattr(self, name))
            for name in self._ARRAYS
        }
        state["max_priority"] = np.float64(self.max_priority)
        state["rng"] = np.array(repr(self.rng.bit_generator.state))
        state["tree_sum"] = self.tree.sum.copy() if copy else self.tree.sum
        state["tree_min"] = self.tree.min.copy() if copy else self.tree.min
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if np.shape(state["frames"]) != self.frames.shape:
            raise ReplayError(
                f"replay state holds frames {np.shape(state['frames'])}, this replay "
                f"{self.frames.shape} (capacity, num_envs or map size differ)"
            )
        for name in self._ARRAYS:
            getattr(self, name)[...] = state[name]
        self.max_priority = float(state["max_priority"])
        self.tree.load_state_dict({"sum": state["tree_sum"], "min": state["tree_min"]})
        self.rng.bit_generator.state = ast.literal_eval(str(state["rng"]))

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write :meth:`state_dict` to an uncompressed ``.npz``, atomically."""
        # Streamed: the buffer is hundreds of MB, too much to hold twice in memory.
        with atomic_open(path) as f:
            np.savez(f, **self.state_dict(copy=False))

    def load(self, path: Union[str, os.PathLike]) -> None:
        with np.load(os.fspath(path), allow_pickle=False) as data:
            self.load_state_dict({k: data[k] for k in data.files})
