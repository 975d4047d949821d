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

Two ways in: :meth:`PrioritizedReplay.add` takes observations as the env gives them;
:meth:`PrioritizedReplay.extend` takes :class:`Steps`, transitions already reduced to what a
slot holds (:func:`pack_steps`: the newest frame quantized), which is what actor processes
send (training.apex). :meth:`PrioritizedReplay.drop_open_episodes` forgets an episode that
will never be finished (its actor died): its slots become unsampleable and are written over
next, so no half episode stays behind.

n-step targets (``n_step`` of :meth:`PrioritizedReplay.sample`) are formed at sample time
from the stored 1-step stream: the return of up to ``n`` rewards of the same episode, cut at
its end or at the newest stored step, and the observation that many steps on; the batch
carries the discount ``gamma ** m`` of each sample (``m`` <= n steps taken).

Memory: per slot ``S*S`` bytes of frame + 16 (vector) + 4 (action) + 4 (reward) + 2 (flags)
+ 4 (step) + 1 (valid) + 16 (two trees, float64, leaves; up to 2x for the power of two).
For 2e5 slots of 60x60: 0.72 GB frames + ~0.01 GB rest (:func:`replay_nbytes`). The
``state_dict`` (``.npz`` by :meth:`PrioritizedReplay.save`) is the same size uncompressed.
"""

from __future__ import annotations

import ast
import os
from typing import Any, Dict, Iterable, List, Mapping, NamedTuple, Optional, Union

import numpy as np

from drl_local_planner.fileio import atomic_open

__all__ = [
    "Batch",
    "PrioritizedReplay",
    "ReplayError",
    "Steps",
    "SumMinTree",
    "pack_steps",
    "quantize",
    "replay_nbytes",
]


class ReplayError(ValueError):
    """The replay was used against its contract (bad shapes, broken episode stream)."""


class Batch(NamedTuple):
    """One sampled minibatch; maps float32 in [0, 1] (or uint8, ``uint8_maps``), oldest
    frame first."""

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
    discounts: Optional[np.ndarray] = None
    """(B,) float32 ``gamma ** m`` of n-step samples (``rewards`` then holds the discounted
    sum of m rewards and ``next_*`` the observation m steps on); None for 1-step batches,
    whose discount is the learner's gamma."""


def quantize(maps: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] as a slot stores them: uint8 ``round(value * 255)``."""
    return np.rint(np.clip(maps, 0.0, 1.0) * 255.0).astype(np.uint8)


class Steps(NamedTuple):
    """Transitions reduced to what the replay keeps of them (:meth:`PrioritizedReplay.extend`).

    Leading axes ``(T,)`` for T consecutive transitions of one env, or ``(T, M)`` for T
    vector steps of M envs (:meth:`of_env` picks one env). Frames are the newest map of an
    observation, quantized (:func:`quantize`).
    """

    starts: np.ndarray  # bool: obs is the first observation of its episode
    frames: np.ndarray  # uint8 (..., S, S): newest frame of obs
    vectors: np.ndarray  # float32 (..., V): vector of obs
    actions: np.ndarray  # int64
    rewards: np.ndarray  # float32
    next_frames: np.ndarray  # uint8 (..., S, S): newest frame of the true next obs
    next_vectors: np.ndarray  # float32 (..., V)
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool

    def of_env(self, env: int) -> Steps:
        """The ``(T,)`` steps of env ``env`` out of ``(T, M)`` ones."""
        return Steps(*(a[:, env] for a in self))

    @property
    def num_transitions(self) -> int:
        return int(self.actions.size)


def pack_steps(
    starts: np.ndarray,
    obs: Mapping[str, np.ndarray],
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: Mapping[str, np.ndarray],
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> Steps:
    """One vector step of M envs (arrays with a leading M axis, maps (M, H, S, S)) as
    :class:`Steps` with leading axes (1, M). ``next_obs`` is the true next observation (the
    final one where an episode ended). An episode's first observation must repeat its frame
    (ObservationBuilder's ``[f0, f0, f0]``): the replay rebuilds its stack from one frame."""
    starts = np.asarray(starts, dtype=bool)
    maps = np.asarray(obs["maps"])
    frames = quantize(maps[:, -1])
    for e in np.flatnonzero(starts):
        if not all(np.array_equal(quantize(f), frames[e]) for f in maps[e, :-1]):
            raise ReplayError(
                f"env {e}: the first observation of an episode must repeat its frame "
                "(ObservationBuilder's [f0, f0, f0])"
            )
    steps = Steps(
        starts=starts,
        frames=frames,
        vectors=np.asarray(obs["vector"], dtype=np.float32),
        actions=np.asarray(actions, dtype=np.int64),
        rewards=np.asarray(rewards, dtype=np.float32),
        next_frames=quantize(np.asarray(next_obs["maps"])[:, -1]),
        next_vectors=np.asarray(next_obs["vector"], dtype=np.float32),
        terminated=np.asarray(terminated, dtype=bool),
        truncated=np.asarray(truncated, dtype=bool),
    )
    return Steps(*(a[None] for a in steps))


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
        self._touched: List[int] = []  # slots written whose priorities are not set yet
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
        self.valid[lost] = False
        self._touched.extend(lost)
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
            first = quantize(maps)
            if self.validate and not all(np.array_equal(f, first[-1]) for f in first):
                raise ReplayError(
                    f"env {env}: the first observation of an episode must repeat its frame "
                    "(ObservationBuilder's [f0, f0, f0])"
                )
            self._begin(env, first[-1], obs["vector"])
        elif self.validate and not np.array_equal(quantize(maps[-1]), self.frames[slot]):
            raise ReplayError(
                f"env {env}: obs is not the next_obs of the previous add (pass the final obs, "
                "not the auto-reset one, as next_obs)"
            )
        next_frame = quantize(next_maps[-1])
        self._append(env, action, reward, next_frame, next_obs["vector"], terminated, truncated)
        self._settle()

    def _begin(self, env: int, frame: np.ndarray, vector: np.ndarray) -> None:
        """Write an episode's first observation; it becomes the env's open slot."""
        self.open_slot[env] = self._write_slot(env, frame, np.asarray(vector), 0)

    def _append(
        self,
        env: int,
        action: int,
        reward: float,
        next_frame: np.ndarray,
        next_vector: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """The transition from the env's open slot (at max priority) and its next obs."""
        slot = int(self.open_slot[env])
        t = int(self.step_in_episode[slot])
        nxt = self._write_slot(env, next_frame, np.asarray(next_vector), t + 1)
        self.actions[slot] = int(action)
        self.rewards[slot] = float(reward)
        self.terminated[slot] = bool(terminated)
        self.truncated[slot] = bool(truncated)
        self.valid[slot] = True
        self._touched.append(slot)
        self.open_slot[env] = -1 if (terminated or truncated) else nxt

    def _settle(self) -> None:
        """Bring the priority tree up to date with the slots written since the last call:
        one tree update for a whole batch of writes. A slot written is either unsampleable
        now (priority 0) or a new transition (max priority)."""
        if not self._touched:
            return
        slots = np.unique(np.asarray(self._touched, dtype=np.int64))
        self._touched.clear()
        new = self.max_priority**self.alpha
        self.tree.set(slots, np.where(self.valid[slots], new, 0.0))

    def extend(self, env: int, steps: Steps) -> None:
        """Store consecutive transitions of env ``env`` (:class:`Steps` with a (T,) axis).

        Each transition must start an episode exactly when none is open for the env
        (``starts``), and otherwise continue the open one: its frame is checked against the
        stored one (``validate``).
        """
        if not 0 <= env < self.num_envs:
            raise ReplayError(f"env index {env} outside 0..{self.num_envs - 1}")
        shape = (self.map_size, self.map_size)
        if steps.frames.shape[1:] != shape or steps.next_frames.shape[1:] != shape:
            raise ReplayError(f"frames must be {shape}, got {steps.frames.shape[1:]}")
        try:
            for k in range(len(steps.actions)):
                slot = int(self.open_slot[env])
                if steps.starts[k]:
                    if slot >= 0:
                        raise ReplayError(f"env {env}: an episode starts while one is still open")
                    self._begin(env, steps.frames[k], steps.vectors[k])
                elif slot < 0:
                    raise ReplayError(
                        f"env {env}: a transition continues an episode this replay does not hold "
                        "(dropped or closed)"
                    )
                elif self.validate and not np.array_equal(steps.frames[k], self.frames[slot]):
                    raise ReplayError(f"env {env}: obs is not the next obs of the previous step")
                self._append(
                    env,
                    steps.actions[k],
                    steps.rewards[k],
                    steps.next_frames[k],
                    steps.next_vectors[k],
                    steps.terminated[k],
                    steps.truncated[k],
                )
        finally:
            self._settle()  # what was written stays consistent, also after an error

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

    def drop_open_episodes(self, envs: Iterable[int]) -> int:
        """Forget the open episodes of these envs with their stored transitions (an actor
        died mid-episode: the rest will never come). Their slots become unsampleable and the
        env's next episode is written over them. Returns the number of transitions dropped."""
        seg = self.slots_per_env
        dropped = 0
        for env in envs:
            slot = int(self.open_slot[env])
            if slot < 0:
                continue
            t = int(self.step_in_episode[slot])
            n = min(t + 1, seg)  # the episode's slots, its open observation included
            row = slot - env * seg
            slots = env * seg + (row - np.arange(n)) % seg
            dropped += int(np.count_nonzero(self.valid[slots]))
            self.valid[slots] = False
            self.tree.set(slots, np.zeros(n))
            self.next_row[env] = (row - (n - 1)) % seg
            self.open_slot[env] = -1
        return dropped

    # ------------------------------------------------------------------ sampling

    def _stack(self, slots: np.ndarray, t: np.ndarray, uint8_maps: bool = False) -> np.ndarray:
        seg = self.slots_per_env
        base = (slots // seg) * seg
        row = slots % seg
        back = np.arange(self.history - 1, -1, -1)  # oldest first
        rows = (row[:, None] - np.minimum(back[None, :], t[:, None])) % seg
        frames = self.frames[base[:, None] + rows]
        return frames if uint8_maps else frames.astype(np.float32) / np.float32(255.0)

    def probabilities(self) -> np.ndarray:
        """P(i) = p_i^alpha / sum_k p_k^alpha for every slot (0 for unsampleable)."""
        return self.tree.leaves() / self.tree.total

    def sample(
        self,
        batch_size: int,
        beta: float,
        n_step: int = 1,
        gamma: float = 0.99,
        uint8_maps: bool = False,
    ) -> Batch:
        """``batch_size`` transitions drawn with P(i) ~ p_i^alpha (stratified, with repeats);
        ``n_step`` > 1 gives n-step returns with discount ``gamma`` (module docstring)."""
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
        return self.batch_at(slots, weights, n_step, gamma, uint8_maps)

    def batch_at(
        self,
        indices: np.ndarray,
        weights: Optional[np.ndarray] = None,
        n_step: int = 1,
        gamma: float = 0.99,
        uint8_maps: bool = False,
    ) -> Batch:
        """The transitions at these slot indices (weights 1 unless given); no checks.

        ``uint8_maps``: maps come back as stored (uint8, ``value * 255``), for a learner that
        converts them on its own device.
        """
        slots = np.asarray(indices, dtype=np.int64)
        if weights is None:
            weights = np.ones(len(slots), dtype=np.float32)
        if not 1 <= n_step < self.slots_per_env:
            raise ReplayError(f"n_step must be in 1..{self.slots_per_env - 1}, got {n_step}")
        seg = self.slots_per_env
        t = self.step_in_episode[slots].astype(np.int64)
        rewards = self.rewards[slots].copy()
        terminated = self.terminated[slots].copy()
        truncated = self.truncated[slots].copy()
        discounts, ahead = None, 1
        if n_step > 1:
            rewards, terminated, truncated, ahead = self._n_step(slots, t, n_step, gamma)
            discounts = (float(gamma) ** ahead).astype(np.float32)
        nxt = (slots // seg) * seg + (slots % seg + ahead) % seg
        return Batch(
            maps=self._stack(slots, t, uint8_maps),
            vector=self.vectors[slots].copy(),
            actions=self.actions[slots].astype(np.int64),
            rewards=rewards,
            next_maps=self._stack(nxt, t + ahead, uint8_maps),
            next_vector=self.vectors[nxt].copy(),
            terminated=terminated,
            truncated=truncated,
            weights=weights,
            indices=slots,
            discounts=discounts,
        )

    def _n_step(self, slots: np.ndarray, t: np.ndarray, n_step: int, gamma: float):
        """(discounted return, terminated, truncated, steps taken) of up to n steps from each
        slot, within its episode and the stored stream."""
        seg = self.slots_per_env
        base, row = (slots // seg) * seg, slots % seg
        ret = self.rewards[slots].astype(np.float64)
        terminated = self.terminated[slots].copy()
        truncated = self.truncated[slots].copy()
        ahead = np.ones(len(slots), dtype=np.int64)
        going = ~(terminated | truncated)
        for k in range(1, n_step):
            s = base + (row + k) % seg
            # a later step of the same episode that starts a stored transition
            going &= self.valid[s] & (self.step_in_episode[s] == t + k)
            ret += np.where(going, float(gamma) ** k * self.rewards[s], 0.0)
            ahead += going
            terminated = np.where(going, self.terminated[s], terminated)
            truncated = np.where(going, self.truncated[s], truncated)
            going &= ~(self.terminated[s] | self.truncated[s])
        return ret.astype(np.float32), terminated, truncated, ahead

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
