"""Stand-ins for the trainer tests: a fake vectorised env, a tiny Q network, a small config.

A module of its own (not a test file) so that Ray's actor processes can import them too
(tests/test_training_apex.py).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from training.trainer import TrainConfig


class FakeVecEnv:
    """Auto-resetting "pick the side" task behind the VecNavEnv contract.

    Each episode hides a sign s = +-1 in vector[0]; action 0 (s > 0) or 1 (s < 0) ends the
    episode with +1 (success); any other action costs 0.1; after ``limit`` steps: truncated.
    """

    def __init__(self, num_envs, seed, size=8, n_actions=4, limit=5, fail_at_call=None):
        self.num_envs, self.size, self.limit = num_envs, size, limit
        self.n_actions = n_actions
        self.observation_space = gym.spaces.Dict(
            {
                "maps": gym.spaces.Box(0.0, 1.0, (3, size, size), np.float32),
                "vector": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
            }
        )
        self.fail_at_call = fail_at_call
        self.calls = 0
        self.curricula = []
        self.rngs = [np.random.default_rng(seed + i) for i in range(num_envs)]
        self.sign = np.ones(num_envs)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.ret = np.zeros(num_envs)
        self.hist = [None] * num_envs

    def set_curriculum(self, params):
        self.curricula.append(dict(params))

    def _frame(self, i):
        return np.full((self.size, self.size), self.t[i] / 10.0, np.float32)

    def _reset_one(self, i):
        self.sign[i] = 1.0 if self.rngs[i].random() < 0.5 else -1.0
        self.t[i], self.ret[i] = 0, 0.0
        self.hist[i] = [self._frame(i)] * 3
        return self._obs(i)

    def _obs(self, i):
        vec = np.array([self.sign[i], self.t[i] / 10.0, 0.0, 0.0], np.float32)
        return {"maps": np.stack(self.hist[i]), "vector": vec}

    def reset(self, seed=None):
        if seed is not None:
            self.rngs = [np.random.default_rng(seed + i) for i in range(self.num_envs)]
        obs = [self._reset_one(i) for i in range(self.num_envs)]
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}, [{} for _ in obs]

    def step(self, actions):
        self.calls += 1
        if self.fail_at_call is not None and self.calls >= self.fail_at_call:
            raise KeyboardInterrupt("killed")
        obs, rew, term, trunc, infos = [], [], [], [], []
        for i, a in enumerate(actions):
            right = (a == 0) == (self.sign[i] > 0) and a in (0, 1)
            r = 1.0 if right else -0.1
            self.t[i] += 1
            self.ret[i] += r
            self.hist[i] = [*self.hist[i][1:], self._frame(i)]
            te, tr = bool(right), bool(not right and self.t[i] >= self.limit)
            info = {}
            o = self._obs(i)
            if te or tr:
                info["final_obs"] = o
                info["episode"] = {"return": self.ret[i], "length": int(self.t[i]),
                                   "success": te, "collision": False, "timeout": tr}  # fmt: skip
                o = self._reset_one(i)
            obs.append(o)
            rew.append(r)
            term.append(te)
            trunc.append(tr)
            infos.append(info)
        stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        return stacked, np.asarray(rew, np.float32), np.asarray(term), np.asarray(trunc), infos

    def state_dict(self):
        return {
            "rngs": [r.bit_generator.state for r in self.rngs],
            "sign": self.sign.copy(),
            "t": self.t.copy(),
            "ret": self.ret.copy(),
            "hist": [list(h) for h in self.hist],
        }

    def load_state_dict(self, state):
        for r, s in zip(self.rngs, state["rngs"]):
            r.bit_generator.state = s
        self.sign, self.t, self.ret = state["sign"].copy(), state["t"].copy(), state["ret"].copy()
        self.hist = [list(h) for h in state["hist"]]


class TinyQ(torch.nn.Module):
    def __init__(self, n_actions=4):
        super().__init__()
        self.body = torch.nn.Sequential(
            torch.nn.Linear(4 + 3, 32), torch.nn.ReLU(), torch.nn.Linear(32, n_actions)
        )

    def forward(self, maps, vector):
        return self.body(torch.cat([vector, maps.mean(dim=(2, 3))], dim=1))


def small_config(run_dir, **over):
    d3qn = {
        "lr": 3e-3,
        "batch_size": 32,
        "replay_capacity": 2000,
        "learning_starts": 100,
        "train_every": 2,
        "target_sync_every": 50,
        "epsilon_decay_steps": 800,
        "num_threads": 1,
    }
    d3qn.update(over.pop("d3qn", {}))
    data = {
        "run_dir": str(run_dir),
        "total_steps": 600,
        "num_envs": 4,
        "seed": 3,
        "d3qn": d3qn,
        "curriculum": {
            "threshold": 0.5,
            "window": 10,
            "min_episodes": 10,
            "stages": [{"num_static_obstacles": 1}, {"num_static_obstacles": 2}],
        },
        "checkpoint_every": 200,
        "log_every": 100,
    }
    data.update(over)
    return TrainConfig.from_dict(data)


def fake_factory(**kw):
    return lambda num_envs, seed, **env_kwargs: FakeVecEnv(num_envs, seed, **kw)
