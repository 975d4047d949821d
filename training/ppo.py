"""PPO baseline over the raw laser scan, after Long et al. 2018 (the paper's Table 2 "PPO").

Long et al., "Towards optimally decentralized multi-robot collision avoidance via deep
reinforcement learning" (ICRA 2018), adapted to this env. Read top to bottom:

- observation (:class:`ScanObsWrapper`, over ``drl_local_planner.ppo_policy``'s
  ``preprocess_scan`` and ``ScanHistory``, the very functions the robot runs):
  the last 3 scans, 360 beams min-pooled in groups of 4 to 90, misses (+inf) set to
  ``range_max``, divided by ``range_max`` (so in [0, 1]); plus the local goal in the robot
  frame (``lookahead`` metres along ``env.path``) as polar (distance, angle) and the robot's
  velocity (v, w). Observation dict: ``{"scan": float32 (3, 90) oldest..newest, "vector":
  float32 (goal distance, goal angle, v, w)}``;
- network (``ppo_policy.ScanPolicyNet``): Conv1d(3->32, k5, s2) -> Conv1d(32->32, k3, s2), ReLU,
  -> FC 256 -> concat (goal, velocity) -> FC 128 -> policy logits over the env's 28 actions
  and a value head;
- PPO pieces, pure and tested by hand (:func:`compute_gae`, :func:`clipped_surrogate`);
- :class:`PPOConfig` (YAML, unknown keys rejected), :func:`train_ppo` (CSV log + checkpoint);
- the trained policy runs as ``drl_local_planner.ppo_policy.PPOPlanner``, the same
  ``LocalPlanner`` interface as every other planner (planner_node ``_planner:=ppo``).

Adaptations to Long et al. (who drove continuous (v, w) from a Gaussian policy, trained with
the adaptive-KL-penalty form of PPO, separate policy and value parameters, their own reward):
- actions: a categorical policy over the SAME 28 discrete actions as the D3QN, so that both
  methods choose from one action table;
- objective: the clipped surrogate (clip 0.2) with an entropy bonus and a value loss, one
  network with two heads and one Adam optimizer;
- reward: this env's (the paper's) reward, multiplied by ``reward_scale`` for learning only
  (returns in the log are unscaled); +-500 targets make the value loss dominate otherwise;
- scan: this robot's 360-beam 180-degree laser, pooled to 90 beams (Long et al.: 512 beams);
- a truncated episode (step limit) is bootstrapped from the value of its final observation.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Deque, Dict, List, Mapping, Optional, Tuple, Union

import gymnasium as gym
import numpy as np
import torch
import yaml
from torch import nn

from drl_local_planner.fileio import atomic_open
from drl_local_planner.ppo_policy import (
    CHECKPOINT_FORMAT,
    ScanHistory,
    ScanPolicyNet,
    goal_velocity_vector,
    preprocess_scan,
)

__all__ = [
    "PPO_LOG_COLUMNS",
    "PPOConfig",
    "PPOConfigError",
    "PPOResult",
    "ScanHistory",
    "ScanObsWrapper",
    "ScanPolicyNet",
    "clipped_surrogate",
    "compute_gae",
    "make_scan_vec_env",
    "preprocess_scan",
    "train_ppo",
]

PPO_LOG_COLUMNS = [
    "step",
    "updates",
    "episodes",
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "mean_return",
    "mean_length",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "lr",
    "env_steps_per_s",
]


# --------------------------------------------------------------------------- observation


def scan_observation(env: Any, history: ScanHistory, lookahead: float) -> Dict[str, np.ndarray]:
    """Push the env's newest scan into ``history`` and build the PPO observation."""
    reading = env.last_scan()
    frame = (
        None
        if reading is None
        else preprocess_scan(reading.ranges, float(reading.range_max), history.beams)
    )
    vector = goal_velocity_vector(env.path, env.robot_pose(), env.robot_velocity(), lookahead)
    return {"scan": history.push(frame), "vector": vector}


class ScanObsWrapper:
    """An ``InProcessNavEnv`` whose observations are the PPO scan observation.

    Same reset/step/step_velocity signatures (so ``VecNavEnv`` steps a list of these); the
    scan history is cleared at every reset. Other attributes are the wrapped env's.
    """

    def __init__(self, env: Any, beams: int = 90, history: int = 3, lookahead: float = 2.0):
        self.env = env
        self.lookahead = float(lookahead)
        self.scans = ScanHistory(history, beams)
        self.action_space = env.action_space
        self.observation_space = gym.spaces.Dict(
            {
                "scan": gym.spaces.Box(0.0, 1.0, (history, beams), np.float32),
                "vector": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
            }
        )

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (e.g. during copy): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def _observe(self) -> Dict[str, np.ndarray]:
        return scan_observation(self.env, self.scans, self.lookahead)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        _, info = self.env.reset(seed=seed, options=options)
        self.scans.reset()
        return self._observe(), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(), reward, terminated, truncated, info

    def step_velocity(self, v: float, w: float):
        _, reward, terminated, truncated, info = self.env.step_velocity(v, w)
        return self._observe(), reward, terminated, truncated, info

    def set_curriculum(self, params: Dict[str, Any]) -> None:
        self.env.set_curriculum(params)

    def close(self) -> None:
        self.env.close()


# --------------------------------------------------------------------------- network


# --------------------------------------------------------------------------- PPO pieces


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    final_values: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    lam: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """(advantages, returns) of a rollout, arrays (T,) or (T, N).

    ``values[t]`` = V(s_t); step t ends its episode if ``terminated[t]`` (next value 0) or
    ``truncated[t]`` (next value ``final_values[t]`` = V(last obs of that episode), the
    observation the auto-reset replaced). ``last_values`` = V(obs after the last step).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    term = np.asarray(terminated, dtype=bool)
    trunc = np.asarray(truncated, dtype=bool) & ~term
    final_values = np.asarray(final_values, dtype=np.float64)
    advantages = np.zeros_like(rewards)
    running = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        next_values = values[t + 1] if t + 1 < len(rewards) else np.asarray(last_values)
        next_values = np.where(trunc[t], final_values[t], next_values)
        next_values = np.where(term[t], 0.0, next_values)
        delta = rewards[t] + gamma * next_values - values[t]
        running = delta + gamma * lam * (~(term[t] | trunc[t])) * running
        advantages[t] = running
    return advantages, advantages + values


def clipped_surrogate(
    new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip: float
) -> Tuple[torch.Tensor, torch.Tensor]:
    """(loss, ratio): -mean(min(r A, clip(r, 1 - c, 1 + c) A)), r = exp(new - old)."""
    ratio = torch.exp(new_logp - old_logp)
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    return -torch.min(unclipped, clipped).mean(), ratio


# --------------------------------------------------------------------------- config


class PPOConfigError(ValueError):
    """A PPO config is malformed."""


@dataclass
class PPOConfig:
    """A PPO run; loaded from YAML (``PPOConfig.from_yaml``), unknown keys rejected."""

    run_dir: str = "output/ppo"
    """Folder of ``progress.csv``, ``config.yaml`` and ``model.pt``."""
    total_steps: int = 500_000
    """Env transitions (all envs together); rounded up to whole rollouts."""
    num_envs: int = 8
    n_steps: int = 128
    """Steps per env per rollout (batch = num_envs * n_steps)."""
    num_minibatches: int = 4
    update_epochs: int = 4
    lr: float = 3.0e-4
    anneal_lr: bool = False
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    reward_scale: float = 0.01
    """Rewards are multiplied by this for learning (the log's returns are unscaled)."""
    beams: int = 90
    """Scan beams after min-pooling (the raw beam count must be a multiple)."""
    history: int = 3
    lookahead: float = 2.0
    """Local goal: metres along the global path [m]."""
    seed: int = 0
    num_threads: int = 1
    checkpoint_every: int = 10
    """Updates between checkpoints (and one at the end)."""
    stats_window: int = 100
    scenario: Dict[str, Any] = field(default_factory=dict)
    """Fixed scenario (``InProcessNavEnv.set_curriculum`` keys); empty: the generator's."""
    env: Dict[str, Any] = field(default_factory=dict)
    """``training.envs.NavEnvConfig`` fields (sim, reward, max_steps, ...)."""

    def __post_init__(self) -> None:
        positive = (
            "total_steps",
            "num_envs",
            "n_steps",
            "num_minibatches",
            "update_epochs",
            "beams",
            "history",
            "num_threads",
            "checkpoint_every",
            "stats_window",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise PPOConfigError(f"{name} must be a positive integer, got {value!r}")
        if (self.num_envs * self.n_steps) % self.num_minibatches:
            raise PPOConfigError(
                f"num_envs * n_steps ({self.num_envs * self.n_steps}) must be a multiple of "
                f"num_minibatches ({self.num_minibatches})"
            )
        for name in ("lr", "clip_coef", "reward_scale", "max_grad_norm", "lookahead"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise PPOConfigError(f"{name} must be a number > 0, got {value!r}")
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise PPOConfigError(f"{name} must be in [0, 1], got {value!r}")
        for name in ("ent_coef", "vf_coef"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value < 0:
                raise PPOConfigError(f"{name} must be a number >= 0, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise PPOConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in ("scenario", "env"):
            if not isinstance(getattr(self, name), Mapping):
                raise PPOConfigError(f"{name} must be a mapping, got {getattr(self, name)!r}")
            setattr(self, name, dict(getattr(self, name)))
        from training.envs import NavEnvConfig  # lazily, like make_scan_vec_env

        try:  # now, naming the key, not when the first env is built
            NavEnvConfig.from_dict(self.env, where="env")
        except ValueError as exc:
            raise PPOConfigError(str(exc)) from None
        if not isinstance(self.run_dir, str) or not self.run_dir:
            raise PPOConfigError(f"run_dir must be a non-empty string, got {self.run_dir!r}")

    @classmethod
    def from_dict(cls, data: Optional[Mapping[str, Any]]) -> PPOConfig:
        data = {} if data is None else data
        if not isinstance(data, Mapping):
            raise PPOConfigError(f"a PPO config must be a mapping, got {type(data).__name__}")
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise PPOConfigError(f"unknown PPO config key(s): {', '.join(unknown)}")
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: Union[str, os.PathLike]) -> PPOConfig:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
        try:
            return cls.from_dict(data)
        except (PPOConfigError, TypeError) as exc:
            raise PPOConfigError(f"{os.fspath(path)}: {exc}") from None

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- training


def make_scan_vec_env(cfg: PPOConfig):
    """``cfg.num_envs`` in-process worlds, each in a :class:`ScanObsWrapper`, as a VecNavEnv."""
    from training.envs import InProcessNavEnv, NavEnvConfig, VecNavEnv

    env_cfg = NavEnvConfig.from_dict(cfg.env)
    envs = [
        ScanObsWrapper(InProcessNavEnv(env_cfg), cfg.beams, cfg.history, cfg.lookahead)
        for _ in range(cfg.num_envs)
    ]
    vec = VecNavEnv(envs)
    if cfg.scenario:
        vec.set_curriculum(cfg.scenario)
    return vec


def _atomic_torch_save(obj: Any, path: str) -> None:
    with atomic_open(path) as f:
        torch.save(obj, f)


def save_checkpoint(path: str, net: ScanPolicyNet, cfg: PPOConfig, meta: Dict[str, Any]) -> None:
    """Atomically write ``{"format", "config", "arch", "state_dict", "meta"}`` to ``path``."""
    _atomic_torch_save(
        {
            "format": CHECKPOINT_FORMAT,
            "config": cfg.to_dict(),
            "arch": dict(net.arch),
            "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
            "meta": dict(meta),
        },
        path,
    )


@dataclass
class PPOResult:
    """What :func:`train_ppo` hands back (the files are in ``run_dir``)."""

    net: ScanPolicyNet
    step: int
    updates: int
    episodes: int
    rows: List[Dict[str, float]]
    checkpoint: str


def _as_tensors(obs: Dict[str, np.ndarray]) -> Tuple[torch.Tensor, torch.Tensor]:
    return torch.as_tensor(obs["scan"]), torch.as_tensor(obs["vector"])


def train_ppo(
    config: Union[PPOConfig, str, os.PathLike],
    total_steps: Optional[int] = None,
    progress: bool = False,
) -> PPOResult:
    """Train a PPO scan policy from scratch; ``total_steps`` overrides the config's."""
    cfg = config if isinstance(config, PPOConfig) else PPOConfig.from_yaml(config)
    if total_steps is not None:
        cfg.total_steps = int(total_steps)
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    shuffle = np.random.default_rng(cfg.seed)
    os.makedirs(cfg.run_dir, exist_ok=True)
    with open(os.path.join(cfg.run_dir, "config.yaml"), "w", encoding="utf-8") as f:
        yaml.safe_dump(cfg.to_dict(), f, sort_keys=False)
    csv_path = os.path.join(cfg.run_dir, "progress.csv")
    ckpt_path = os.path.join(cfg.run_dir, "model.pt")

    env = make_scan_vec_env(cfg)
    n_actions = int(env.action_space.n)
    net = ScanPolicyNet(cfg.beams, cfg.history, 4, n_actions)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5)

    T, N = cfg.n_steps, cfg.num_envs
    batch = T * N
    minibatch = batch // cfg.num_minibatches
    num_updates = max(1, math.ceil(cfg.total_steps / batch))
    scans = np.zeros((T, N, cfg.history, cfg.beams), np.float32)
    vectors = np.zeros((T, N, 4), np.float32)
    actions = np.zeros((T, N), np.int64)
    logps = np.zeros((T, N), np.float32)
    values = np.zeros((T, N), np.float32)
    rewards = np.zeros((T, N), np.float32)
    terms = np.zeros((T, N), bool)
    truncs = np.zeros((T, N), bool)
    final_values = np.zeros((T, N), np.float32)

    episodes: Deque[Dict[str, Any]] = deque(maxlen=cfg.stats_window)
    n_episodes, step, rows = 0, 0, []
    obs, _ = env.reset(seed=cfg.seed)
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        csv.DictWriter(f, PPO_LOG_COLUMNS).writeheader()

    def value_of(observation: Dict[str, np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            return net(*_as_tensors(observation))[1].numpy()

    for update in range(1, num_updates + 1):
        if cfg.anneal_lr:
            for group in optimizer.param_groups:
                group["lr"] = cfg.lr * (1.0 - (update - 1) / num_updates)
        started = time.perf_counter()
        net.eval()
        for t in range(T):
            scans[t], vectors[t] = obs["scan"], obs["vector"]
            with torch.no_grad():
                logits, value = net(*_as_tensors(obs))
                dist = torch.distributions.Categorical(logits=logits)
                action = dist.sample()
            actions[t] = action.numpy()
            logps[t], values[t] = dist.log_prob(action).numpy(), value.numpy()
            obs, reward, term, trunc, infos = env.step(actions[t])
            rewards[t], terms[t], truncs[t] = reward * cfg.reward_scale, term, trunc
            final_values[t] = 0.0
            cut = [i for i in range(N) if trunc[i] and not term[i]]
            if cut:
                final = {k: np.stack([infos[i]["final_obs"][k] for i in cut]) for k in obs}
                final_values[t, cut] = value_of(final)
            for info in infos:
                if "episode" in info:
                    episodes.append(info["episode"])
                    n_episodes += 1
        step += batch
        advantages, returns = compute_gae(
            rewards, values, terms, truncs, final_values, value_of(obs), cfg.gamma, cfg.gae_lambda
        )

        net.train()
        b_scan = torch.as_tensor(scans.reshape(batch, cfg.history, cfg.beams))
        b_vec = torch.as_tensor(vectors.reshape(batch, 4))
        b_act = torch.as_tensor(actions.reshape(batch))
        b_logp = torch.as_tensor(logps.reshape(batch))
        b_adv = torch.as_tensor(advantages.reshape(batch), dtype=torch.float32)
        b_ret = torch.as_tensor(returns.reshape(batch), dtype=torch.float32)
        stats: Dict[str, List[float]] = {
            k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")
        }
        for _ in range(cfg.update_epochs):
            order = shuffle.permutation(batch)
            for start in range(0, batch, minibatch):
                idx = torch.as_tensor(order[start : start + minibatch])
                logits, value = net(b_scan[idx], b_vec[idx])
                dist = torch.distributions.Categorical(logits=logits)
                new_logp = dist.log_prob(b_act[idx])
                adv = b_adv[idx]
                if cfg.normalize_advantages and len(idx) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss, ratio = clipped_surrogate(new_logp, b_logp[idx], adv, cfg.clip_coef)
                v_loss = 0.5 * ((value - b_ret[idx]) ** 2).mean()
                entropy = dist.entropy().mean()
                loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
                optimizer.step()
                with torch.no_grad():
                    log_ratio = new_logp - b_logp[idx]
                    stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                    clipped = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()
                    stats["clip_fraction"].append(float(clipped))
                stats["policy_loss"].append(pg_loss.item())
                stats["value_loss"].append(v_loss.item())
                stats["entropy"].append(entropy.item())

        var = float(np.var(returns))
        explained = float("nan") if var == 0 else 1.0 - float(np.var(returns - values)) / var
        recent = list(episodes)

        def rate(key: str, recent=recent) -> float:
            return float(np.mean([e[key] for e in recent])) if recent else float("nan")

        row = {
            "step": step,
            "updates": update,
            "episodes": n_episodes,
            "success_rate": rate("success"),
            "collision_rate": rate("collision"),
            "timeout_rate": rate("timeout"),
            "mean_return": rate("return"),
            "mean_length": rate("length"),
            **{k: float(np.mean(v)) for k, v in stats.items()},
            "explained_variance": explained,
            "lr": optimizer.param_groups[0]["lr"],
            "env_steps_per_s": batch / max(time.perf_counter() - started, 1e-9),
        }
        rows.append(row)
        with open(csv_path, "a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, PPO_LOG_COLUMNS).writerow(row)
        if progress:
            print(
                f"step {step} upd {update} ep {n_episodes} success {row['success_rate']:.2f} "
                f"return {row['mean_return']:.1f} kl {row['approx_kl']:.4f}",
                flush=True,
            )
        if update % cfg.checkpoint_every == 0 or update == num_updates:
            save_checkpoint(ckpt_path, net, cfg, {"step": step, "updates": update})
    env.close()
    return PPOResult(net, step, num_updates, n_episodes, rows, ckpt_path)
