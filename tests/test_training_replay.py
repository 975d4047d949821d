"""Prioritized replay: frame stacks by index, priorities and IS weights by hand, resume."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from training.replay import (
    PrioritizedReplay,
    ReplayError,
    SumMinTree,
    pack_steps,
    replay_nbytes,
)

S = 6  # small maps keep these tests fast; the index arithmetic does not depend on the size


def frame(env: int, episode: int, t: int) -> np.ndarray:
    """A frame that names its env, episode and step (values k / 255 survive uint8 exactly)."""
    f = np.zeros((S, S), dtype=np.float32)
    f[0, 0], f[0, 1], f[0, 2] = env + 1, episode % 250 + 1, t % 250 + 1
    return f / 255.0


class StreamWriter:
    """Plays the observation builder for several envs and records every transition."""

    def __init__(self, replay: PrioritizedReplay, rng: np.random.Generator) -> None:
        self.replay = replay
        self.rng = rng
        self.n = replay.num_envs
        self.episode = [0] * self.n
        self.t = [0] * self.n
        self.hist = [self._start(e) for e in range(self.n)]
        self.transitions = {}  # id (stored as the action) -> (obs maps, next maps, term, trunc)
        self.next_id = 0
        self.slots_written = [0] * self.n  # per env: one per step plus one per episode start

    def _start(self, e: int) -> deque:
        f0 = frame(e, self.episode[e], 0)
        return deque([f0] * 3, maxlen=3)

    def step(self, e: int, end_prob: float = 0.2) -> None:
        obs = {"maps": np.stack(self.hist[e]), "vector": np.full(4, self.t[e], np.float32)}
        self.slots_written[e] += 1 + (self.t[e] == 0)
        self.t[e] += 1
        self.hist[e].append(frame(e, self.episode[e], self.t[e]))
        nxt = {"maps": np.stack(self.hist[e]), "vector": np.full(4, self.t[e], np.float32)}
        ended = self.rng.random() < end_prob
        term = bool(ended and self.rng.random() < 0.5)
        trunc = bool(ended and not term)
        tid = self.next_id
        self.next_id += 1
        self.replay.add(e, obs, tid, float(tid) * 0.5, nxt, term, trunc)
        self.transitions[tid] = (
            obs["maps"],
            nxt["maps"],
            obs["vector"],
            nxt["vector"],
            term,
            trunc,
        )
        if ended:
            self.episode[e] += 1
            self.t[e] = 0
            self.hist[e] = self._start(e)

    def check_all(self) -> int:
        """Every sampleable transition comes back exactly; returns how many there are."""
        idx = np.flatnonzero(self.replay.valid)
        batch = self.replay.batch_at(idx)
        for i, tid in enumerate(batch.actions):
            maps, next_maps, vec, next_vec, term, trunc = self.transitions[int(tid)]
            np.testing.assert_array_equal(batch.maps[i], maps)
            np.testing.assert_array_equal(batch.next_maps[i], next_maps)
            np.testing.assert_array_equal(batch.vector[i], vec)
            np.testing.assert_array_equal(batch.next_vector[i], next_vec)
            assert batch.terminated[i] == term and batch.truncated[i] == trunc
            assert batch.rewards[i] == np.float32(tid * 0.5)
        return len(idx)


def test_episode_start_repeats_the_first_frame():
    replay = PrioritizedReplay(20, num_envs=1, map_size=S, seed=0)
    w = StreamWriter(replay, np.random.default_rng(0))
    for _ in range(3):
        w.step(0, end_prob=0.0)
    batch = replay.batch_at(np.flatnonzero(replay.valid))
    f = [frame(0, 0, t) for t in range(4)]
    np.testing.assert_array_equal(batch.maps[0], np.stack([f[0], f[0], f[0]]))
    np.testing.assert_array_equal(batch.next_maps[0], np.stack([f[0], f[0], f[1]]))
    np.testing.assert_array_equal(batch.maps[2], np.stack([f[0], f[1], f[2]]))
    np.testing.assert_array_equal(batch.next_maps[2], np.stack([f[1], f[2], f[3]]))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    num_envs=st.integers(1, 4),
    slots=st.integers(5, 17),
    steps=st.integers(1, 150),
)
def test_interleaved_envs_and_wraparound_never_mix_frames(seed, num_envs, slots, steps):
    rng = np.random.default_rng(seed)
    replay = PrioritizedReplay(slots * num_envs, num_envs=num_envs, map_size=S, seed=seed)
    w = StreamWriter(replay, rng)
    for _ in range(steps):
        w.step(int(rng.integers(num_envs)), end_prob=float(rng.choice([0.0, 0.1, 0.5, 1.0])))
    n = w.check_all()
    assert n <= replay.capacity
    if max(w.slots_written) <= slots:  # nothing overwritten: everything is there
        assert n == w.next_id
    assert n >= min(w.next_id, 1)  # the newest transition is always sampleable
    if n:
        w.check_all()
        replay.sample(8, beta=0.4)  # and sampling only returns complete transitions
        b = replay.sample(64, beta=0.4)
        assert np.all(replay.valid[b.indices])


def test_add_batch_equals_per_env_adds():
    rng = np.random.default_rng(3)
    a = PrioritizedReplay(24, num_envs=2, map_size=S, seed=1)
    b = PrioritizedReplay(24, num_envs=2, map_size=S, seed=1)
    hist = [deque([frame(e, 0, 0)] * 3, maxlen=3) for e in range(2)]
    for t in range(1, 9):
        obs = {"maps": np.stack([np.stack(h) for h in hist]), "vector": rng.random((2, 4))}
        for e in range(2):
            hist[e].append(frame(e, 0, t))
        nxt = {"maps": np.stack([np.stack(h) for h in hist]), "vector": rng.random((2, 4))}
        act, rew = np.array([t, -t]), np.array([0.1 * t, 0.2 * t], np.float32)
        no = np.zeros(2, bool)
        a.add_batch(obs, act, rew, nxt, no, no)
        for e in range(2):
            b.add(e, {k: v[e] for k, v in obs.items()}, act[e], rew[e],
                  {k: v[e] for k, v in nxt.items()}, False, False)  # fmt: skip
    for k, v in a.state_dict().items():
        np.testing.assert_array_equal(v, b.state_dict()[k], err_msg=k)


def test_a_wrong_obs_stream_is_an_error():
    replay = PrioritizedReplay(20, num_envs=1, map_size=S)
    f = [frame(0, 0, t) for t in range(3)]
    o0 = {"maps": np.stack([f[0]] * 3), "vector": np.zeros(4)}
    o1 = {"maps": np.stack([f[0], f[0], f[1]]), "vector": np.zeros(4)}
    replay.add(0, o0, 1, 0.0, o1, False, False)
    with pytest.raises(ReplayError, match="not the next_obs of the previous add"):
        replay.add(0, o0, 1, 0.0, o1, False, False)
    replay.end_episodes()
    with pytest.raises(ReplayError, match="must repeat its frame"):
        replay.add(0, o1, 1, 0.0, o1, False, False)
    with pytest.raises(ReplayError, match="maps must be"):
        replay.add(0, {"maps": np.zeros((3, 4, 4)), "vector": np.zeros(4)}, 0, 0.0, o1, 0, 0)


def test_extend_of_packed_steps_stores_what_add_stores():
    rng = np.random.default_rng(7)
    a = PrioritizedReplay(40, num_envs=2, map_size=S, seed=1)
    b = PrioritizedReplay(40, num_envs=2, map_size=S, seed=1)
    add = a.add

    def add_to_both(e, obs, action, reward, nxt, term, trunc):
        starts = [a.open_slot[e] < 0]
        add(e, obs, action, reward, nxt, term, trunc)
        one = lambda o: {k: np.asarray(v)[None] for k, v in o.items()}  # noqa: E731
        steps = pack_steps(starts, one(obs), [action], [reward], one(nxt), [term], [trunc])
        assert steps.actions.shape == (1, 1)
        b.extend(e, steps.of_env(0))

    a.add = add_to_both
    w = StreamWriter(a, rng)
    for _ in range(70):  # 20 slots per env: the segments wrap
        w.step(int(rng.integers(2)), end_prob=0.25)
    for k, v in a.state_dict().items():
        np.testing.assert_array_equal(v, b.state_dict()[k], err_msg=k)


def test_dropped_open_episodes_leave_no_half_episode_and_their_slots_are_reused():
    replay = PrioritizedReplay(20, num_envs=2, map_size=S, seed=0)
    w = StreamWriter(replay, np.random.default_rng(0))
    w.step(0, end_prob=0.0)
    w.step(0, end_prob=1.0)  # env 0: a finished episode of 2 transitions (slots 0-2)
    for _ in range(3):
        w.step(0, end_prob=0.0)  # ... and 3 of an open one (slots 3-6)
    for _ in range(2):
        w.step(1, end_prob=0.0)  # env 1: 2 transitions of an open one
    assert replay.drop_open_episodes([0]) == 3
    assert len(replay) == 4 and replay.open_slot[0] == -1 and replay.open_slot[1] >= 0
    assert not replay.valid[3:7].any() and replay.tree.leaves()[3:7].sum() == 0.0
    assert w.check_all() == 4
    # continuing the dropped episode is refused; a new one is written over it
    steps = pack_steps(
        [False],
        {"maps": np.zeros((1, 3, S, S)), "vector": np.zeros((1, 4))},
        [0], [0.0],
        {"maps": np.zeros((1, 3, S, S)), "vector": np.zeros((1, 4))},
        [False], [False],
    )  # fmt: skip
    with pytest.raises(ReplayError, match="does not hold"):
        replay.extend(0, steps.of_env(0))
    w.episode[0], w.t[0] = 2, 0
    w.hist[0] = w._start(0)
    w.step(0, end_prob=0.0)
    assert replay.valid[3] and replay.step_in_episode[3] == 0  # where the dropped one began
    assert w.check_all() == 5
    assert replay.drop_open_episodes([0, 1]) == 3 and len(replay) == 2


def test_n_step_returns_by_hand():
    replay = PrioritizedReplay(40, num_envs=1, map_size=S, seed=0)
    f = {(ep, t): frame(0, ep, t) for ep in range(2) for t in range(5)}

    def obs(ep, t):
        stack = [f[ep, max(t - k, 0)] for k in (2, 1, 0)]
        return {"maps": np.stack(stack), "vector": np.full(4, t, np.float32)}

    # episode 0: rewards 1, 2, 4, 8, terminated at its end (slots 0-4); episode 1: 16, 32 so
    # far, open (slots 5-7)
    for t, r in enumerate([1.0, 2.0, 4.0, 8.0]):
        replay.add(0, obs(0, t), t, r, obs(0, t + 1), t == 3, False)
    for t, r in enumerate([16.0, 32.0]):
        replay.add(0, obs(1, t), t, r, obs(1, t + 1), False, False)
    idx = np.flatnonzero(replay.valid)
    assert list(idx) == [0, 1, 2, 3, 5, 6]
    one = replay.batch_at(idx)
    assert one.discounts is None and list(one.rewards) == [1, 2, 4, 8, 16, 32]
    b = replay.batch_at(idx, n_step=3, gamma=0.5)
    np.testing.assert_array_equal(b.rewards, [1 + 1 + 1, 2 + 2 + 2, 4 + 4, 8, 16 + 16, 32])
    np.testing.assert_array_equal(b.discounts, [0.125, 0.125, 0.25, 0.5, 0.25, 0.5])
    assert list(b.terminated) == [False, True, True, True, False, False]
    # the observation m steps on: t + 3, the final one, or the newest stored (open) one
    for i, (ep, t) in enumerate([(0, 3), (0, 4), (0, 4), (0, 4), (1, 2), (1, 2)]):
        np.testing.assert_array_equal(b.next_maps[i], obs(ep, t)["maps"])
        np.testing.assert_array_equal(b.next_vector[i], obs(ep, t)["vector"])
    np.testing.assert_array_equal(b.maps, one.maps)
    raw = replay.batch_at(idx, n_step=3, gamma=0.5, uint8_maps=True)
    assert raw.maps.dtype == np.uint8
    np.testing.assert_array_equal(raw.next_maps.astype(np.float32) / np.float32(255), b.next_maps)


def three_item_replay(alpha: float) -> PrioritizedReplay:
    replay = PrioritizedReplay(8, num_envs=1, map_size=S, alpha=alpha, eps=1e-6, seed=0)
    w = StreamWriter(replay, np.random.default_rng(0))
    for _ in range(3):
        w.step(0, end_prob=0.0)
    assert len(replay) == 3
    return replay


def test_priorities_set_sampling_probabilities_by_hand():
    replay = three_item_replay(alpha=1.0)
    idx = np.flatnonzero(replay.valid)
    np.testing.assert_allclose(replay.probabilities()[idx], [1 / 3] * 3)  # all at max priority
    replay.update_priorities(idx, np.array([1.0, -2.0, 3.0]) - 1e-6 * np.sign([1, -2, 3]))
    # p = |td| + eps = 1, 2, 3 -> P = 1/6, 2/6, 3/6
    np.testing.assert_allclose(replay.probabilities()[idx], [1 / 6, 2 / 6, 3 / 6], rtol=1e-9)
    counts = np.bincount(replay.sample(6000, beta=0.4).indices, minlength=replay.capacity)[idx]
    np.testing.assert_allclose(counts / 6000, [1 / 6, 2 / 6, 3 / 6], atol=0.01)  # stratified

    replay2 = three_item_replay(alpha=0.5)
    replay2.update_priorities(idx, np.array([1.0, 4.0, 9.0]) - 1e-6)
    # p^alpha = 1, 2, 3 again
    np.testing.assert_allclose(replay2.probabilities()[idx], [1 / 6, 2 / 6, 3 / 6], rtol=1e-9)


def test_importance_weights_by_hand():
    replay = three_item_replay(alpha=1.0)
    idx = np.flatnonzero(replay.valid)
    replay.update_priorities(idx, np.array([1.0, 2.0, 3.0]) - 1e-6)
    batch = replay.sample(300, beta=0.5)
    # w_i = (N P_i)^-beta / max_j (N P_j)^-beta = sqrt(P_min / P_i): 1, sqrt(1/2), sqrt(1/3)
    expected = {idx[0]: 1.0, idx[1]: 0.5**0.5, idx[2]: (1 / 3) ** 0.5}
    for i, w in zip(batch.indices, batch.weights):
        assert w == pytest.approx(expected[int(i)], rel=1e-6)
    # beta 1: w = P_min / P_i
    batch = replay.sample(300, beta=1.0)
    for i, w in zip(batch.indices, batch.weights):
        assert w == pytest.approx(expected[int(i)] ** 2, rel=1e-6)


def test_new_transitions_enter_at_max_priority():
    replay = three_item_replay(alpha=0.5)
    idx = np.flatnonzero(replay.valid)
    replay.update_priorities(idx, np.array([0.0, 16.0, 1.0]))
    replay.end_episodes()
    w = StreamWriter(replay, np.random.default_rng(1))
    w.step(0, end_prob=0.0)  # a fresh episode
    new = int(np.flatnonzero(replay.valid)[-1])
    assert replay.tree.leaves()[new] == pytest.approx((16.0 + 1e-6) ** 0.5)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 10.0), min_size=1, max_size=40), st.integers(0, 2**16))
def test_sum_tree_never_picks_an_empty_leaf(values, seed):
    tree = SumMinTree(len(values))
    tree.set(np.arange(len(values)), np.array(values))
    if tree.total == 0:
        return
    np.testing.assert_allclose(tree.total, sum(values), rtol=1e-9)
    u = np.random.default_rng(seed).random(64) * tree.total
    u = np.concatenate([u, [0.0, np.nextafter(tree.total, 0.0)]])
    assert np.all(np.asarray(values)[tree.find(u)] > 0)


def test_state_round_trip_and_npz(tmp_path):
    rng = np.random.default_rng(5)
    replay = PrioritizedReplay(30, num_envs=3, map_size=S, seed=2)
    w = StreamWriter(replay, rng)
    for _ in range(40):
        w.step(int(rng.integers(3)))
    replay.update_priorities(*(lambda b: (b.indices, rng.random(8)))(replay.sample(8, 0.4)))
    replay.save(tmp_path / "replay.npz")
    other = PrioritizedReplay(30, num_envs=3, map_size=S, seed=99)
    other.load(tmp_path / "replay.npz")
    a, b = replay.sample(16, 0.7), other.sample(16, 0.7)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ReplayError, match="capacity, num_envs or map size differ"):
        PrioritizedReplay(60, num_envs=3, map_size=S).load(tmp_path / "replay.npz")


def test_memory_of_the_paper_capacity():
    nbytes = replay_nbytes(200_000)
    replay = PrioritizedReplay(200_000, num_envs=8)  # np.zeros: pages are touched lazily
    print(f"replay 2e5 x 60x60: {nbytes / 1e9:.3f} GB (frames {200_000 * 3600 / 1e9:.2f} GB)")
    assert replay.nbytes == nbytes
    assert nbytes < 1.5e9
