"""Dueling double DQN with prioritized replay (D3QN): config, targets, agent, update.

Read top to bottom: :class:`D3QNConfig` (Table 1 of Chen et al. where the paper says),
the pure pieces (:func:`double_dqn_target`, :func:`max_target`,
:func:`advantage_learning_target`, :func:`epsilon_at`, :func:`beta_at`), then
:class:`D3QNAgent` (act, update, target sync, state). The dueling aggregation lives in
the network (``drl_local_planner.qnetwork.dueling_aggregate``), the replay in
:mod:`training.replay`, the loop in :mod:`training.trainer`.

Termination vs truncation (Gymnasium): ``terminated`` (arrival, collision) ends the return,
so the target is ``r``; ``truncated`` (step limit) does not: the target is still
``r + gamma * Q(s', .)`` since the robot could have gone on.

n-step (``n_step`` > 1): the replay forms the return of up to n rewards and the observation
that many steps on (training.replay), and the target discounts it by ``gamma ** m`` of each
sample instead of ``gamma``.

Advantage learning (``advantage_learning`` > 0, off by default): the target of a sampled
action that the target net does not rank first is lowered by alpha times its gap to the
best, which widens the action gap (see the field's note).

Device: the agent's networks live on ``device`` (the CPU by default; training.apex puts its
learner on CUDA when there is one); arrays go in and come out as numpy on the CPU.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Dict, Mapping, Optional, Union

import numpy as np
import torch
from torch import nn

from training.replay import Batch

__all__ = [
    "D3QNAgent",
    "D3QNConfig",
    "D3QNConfigError",
    "adam",
    "advantage_learning_target",
    "beta_at",
    "bf16_layout",
    "double_dqn_target",
    "epsilon_at",
    "epsilon_greedy",
    "forward_q",
    "lr_at",
    "max_target",
]


class D3QNConfigError(ValueError):
    """A D3QN config key is unknown or its value is invalid."""


@dataclass
class D3QNConfig:
    """Hyper-parameters of the learner; the ``d3qn:`` block of a training config."""

    lr: float = 5e-4
    """Adam learning rate (paper Table 1); with ``lr_end`` set, the rate until
    ``lr_decay_start``."""
    lr_end: Optional[float] = None
    """The learning rate at the end of a linear decay from ``lr``, which runs from env step
    ``lr_decay_start`` over ``lr_decay_steps`` and stays there; None (the paper's): constant.
    Why: the recipe's validation plateaus after about 100k steps and falls late in some
    runs, which a rate that is still large late lets one batch of bad targets do."""
    lr_decay_start: int = 0
    """Env step where the learning rate starts to fall towards ``lr_end``."""
    lr_decay_steps: int = 1
    """Env steps over which the learning rate falls from ``lr`` to ``lr_end``."""
    gamma: float = 0.99
    """Discount (paper Table 1)."""
    batch_size: int = 1024
    """Minibatch (paper Table 1; 128 trains faster per second on a CPU)."""
    replay_capacity: int = 200_000
    """Transitions kept (paper Table 1)."""
    learning_starts: int = 10_000
    """Env transitions collected before the first update."""
    train_every: int = 4
    """Env transitions per gradient update."""
    target_sync_every: int = 1000
    """Gradient updates between copies of the online net into the target net."""
    epsilon_start: float = 1.0
    epsilon_end: float = 0.1
    """Exploration 1 -> 0.1 (paper Table 1), linear."""
    epsilon_decay_steps: int = 500_000
    """Env transitions over which epsilon falls from start to end."""
    per_alpha: float = 0.6
    """Priority exponent (Schaul et al.: 0.6 for proportional PER)."""
    per_beta_start: float = 0.4
    """IS exponent at step 0, annealed linearly to 1."""
    per_beta_steps: int = 1_000_000
    """Env transitions over which beta rises linearly to 1, then stays there. Its own key, not
    the run's total_steps, so extending a run (``--total-steps`` on ``--resume``) does not
    change the schedule. The default is TrainConfig's default total_steps; each shipped
    config names its own."""
    per_eps: float = 1e-6
    """Added to |td| so no transition gets priority 0."""
    grad_clip: float = 10.0
    """Max global gradient norm (0 turns clipping off)."""
    double: bool = True
    """Double DQN target (False: plain max target, for ablations)."""
    huber_delta: float = 1.0
    """Huber loss threshold (smooth L1)."""
    num_threads: int = 2
    """torch.set_num_threads for training (process-wide)."""
    n_step: int = 1
    """Steps of reward in each target (1: the one-step target; Ape-X uses 3)."""
    advantage_learning: float = 0.0
    """Advantage learning's alpha (Bellemare et al. 2016, "Increasing the Action Gap"), in
    [0, 1); 0 turns it off. The target loses ``alpha * (max_b Q_target(s, b) -
    Q_target(s, a))``, which widens the gap between the best action and the others about
    ``1 / (1 - alpha)`` times and leaves the best action's value as it was. Why: at the
    deployed planner's stalls the best in-place turn leads the best move by 0.3-4 while
    the values are about 400 (RESULTS.md, the family-mix section), so a small error in
    the approximation decides between driving on and turning forever."""
    mirror: float = 0.0
    """Fraction of each minibatch mirrored left-right before the update (training.mirror:
    maps flipped, goal y and w negated, action (v, w) -> (v, -w)); 0 turns it off."""
    bf16: bool = False
    """Opt-in: the networks' forward passes (update and acting) under bfloat16 autocast, the
    nets and their map inputs in channels_last. Faster on CPUs with bf16 matrix instructions
    (AVX512-BF16, AMX), but the Q values move by ~1% and a near tie can pick another action:
    off by default, so runs stay bit for bit what they were."""

    def __post_init__(self) -> None:
        positive_int = ("batch_size", "replay_capacity", "train_every", "target_sync_every")
        positive_int += ("epsilon_decay_steps", "per_beta_steps", "num_threads", "n_step")
        positive_int += ("lr_decay_steps",)
        for name in positive_int:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise D3QNConfigError(f"d3qn {name} must be a positive integer, got {value!r}")
        if isinstance(self.learning_starts, bool) or not isinstance(self.learning_starts, int):
            raise D3QNConfigError(
                f"d3qn learning_starts must be an integer, got {self.learning_starts!r}"
            )
        if self.learning_starts < 0:
            raise D3QNConfigError(f"d3qn learning_starts must be >= 0, got {self.learning_starts}")
        start = self.lr_decay_start
        if isinstance(start, bool) or not isinstance(start, int) or start < 0:
            raise D3QNConfigError(f"d3qn lr_decay_start must be an integer >= 0, got {start!r}")
        if self.lr_end is not None:
            end = self.lr_end
            if isinstance(end, bool) or not isinstance(end, (int, float)):
                hint = (
                    " (YAML reads 5e-5 as a string: write 5.0e-5)" if isinstance(end, str) else ""
                )
                raise D3QNConfigError(f"d3qn lr_end must be a number or null, got {end!r}{hint}")
            if not (math.isfinite(end) and end > 0.0):
                raise D3QNConfigError(f"d3qn lr_end must be > 0 (null: no decay), got {end}")
            self.lr_end = float(end)
        for name in ("double", "bf16"):
            if not isinstance(getattr(self, name), bool):
                raise D3QNConfigError(
                    f"d3qn {name} must be true or false, got {getattr(self, name)!r}"
                )
        ranges = {
            "lr": (0.0, math.inf, False),
            "gamma": (0.0, 1.0, True),
            "epsilon_start": (0.0, 1.0, True),
            "epsilon_end": (0.0, 1.0, True),
            "per_alpha": (0.0, math.inf, True),
            "per_beta_start": (0.0, 1.0, True),
            "per_eps": (0.0, math.inf, False),
            "grad_clip": (0.0, math.inf, True),
            "mirror": (0.0, 1.0, True),
            "advantage_learning": (0.0, 1.0, True),
            "huber_delta": (0.0, math.inf, False),
        }
        for name, (lo, hi, closed) in ranges.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise D3QNConfigError(f"d3qn {name} must be a number, got {value!r}")
            value = float(value)
            ok = math.isfinite(value) and (lo <= value if closed else lo < value) and value <= hi
            if not ok:
                raise D3QNConfigError(f"d3qn {name}={value} is outside its range ({lo}, {hi})")
            setattr(self, name, value)
        if self.advantage_learning >= 1.0:  # the gap would grow without bound
            raise D3QNConfigError(
                f"d3qn advantage_learning must be below 1 (0: off), got {self.advantage_learning}"
            )

    @classmethod
    def from_dict(cls, data: Optional[Mapping[str, Any]]) -> D3QNConfig:
        data = dict(data or {})
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise D3QNConfigError(f"unknown d3qn key(s): {', '.join(unknown)}")
        return cls(**data)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- pure pieces


Discount = Union[float, torch.Tensor]
"""gamma, or (B,) per-sample discounts ``gamma ** m`` of n-step samples."""


def double_dqn_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q_online: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: Discount,
) -> torch.Tensor:
    """``r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))`` (van Hasselt).

    Shapes (B,), (B,) bool, (B, n), (B, n). Truncated transitions are *not* masked.
    """
    best = next_q_online.argmax(dim=1, keepdim=True)
    next_value = next_q_target.gather(1, best).squeeze(1)
    return rewards + gamma * (~terminated).to(rewards.dtype) * next_value


def advantage_learning_target(
    target: torch.Tensor, q_target: torch.Tensor, actions: torch.Tensor, alpha: float
) -> torch.Tensor:
    """``target - alpha * (max_b Q_target(s, b) - Q_target(s, a))`` (advantage learning).

    ``target``: (B,) the usual (double DQN or max) target; ``q_target``: (B, A) the target
    net at the sampled states ``s``; ``actions``: (B,) the actions taken. The best action's
    target is unchanged; every other action's is lowered by alpha times its gap.
    """
    gap = q_target.max(dim=1).values - q_target.gather(1, actions[:, None]).squeeze(1)
    return target - alpha * gap


def max_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: Discount,
) -> torch.Tensor:
    """Plain DQN: ``r + gamma * (1 - terminated) * max_a Q_target(s', a)``."""
    next_value = next_q_target.max(dim=1).values
    return rewards + gamma * (~terminated).to(rewards.dtype) * next_value


def epsilon_at(step: int, cfg: D3QNConfig) -> float:
    """Linear from epsilon_start at step 0 to epsilon_end at epsilon_decay_steps, then flat."""
    frac = min(max(step, 0) / cfg.epsilon_decay_steps, 1.0)
    return cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)


def lr_at(step: int, cfg: D3QNConfig) -> float:
    """The learning rate at env step ``step``: ``lr`` until ``lr_decay_start``, then linear to
    ``lr_end`` over ``lr_decay_steps``, then flat; ``lr`` throughout without ``lr_end``."""
    if cfg.lr_end is None:
        return cfg.lr
    frac = min(max(step - cfg.lr_decay_start, 0) / cfg.lr_decay_steps, 1.0)
    return cfg.lr + frac * (cfg.lr_end - cfg.lr)


def beta_at(step: int, cfg: D3QNConfig) -> float:
    """IS exponent: linear from per_beta_start at step 0 to 1 at per_beta_steps, then flat."""
    frac = min(max(step, 0) / cfg.per_beta_steps, 1.0)
    return cfg.per_beta_start + frac * (1.0 - cfg.per_beta_start)


def forward_q(network: nn.Module, maps: Any, vector: Any, bf16: bool = False) -> torch.Tensor:
    """``network(maps, vector)`` as float32 Q values; with ``bf16``, under bfloat16 autocast
    with the maps in channels_last (the layout the bf16 convolutions run fastest in)."""
    if not bf16:
        return network(maps, vector)
    maps = maps.contiguous(memory_format=torch.channels_last)
    with torch.autocast(maps.device.type, dtype=torch.bfloat16):
        return network(maps, vector).float()


def bf16_layout(network: nn.Module, bf16: bool) -> nn.Module:
    """The network in channels_last when ``bf16`` (see :func:`forward_q`); as it is if not."""
    return network.to(memory_format=torch.channels_last) if bf16 else network


def adam(params: list, cfg: D3QNConfig) -> torch.optim.Adam:
    """The learner's Adam. fp32: the multi-tensor step (``foreach``), bit for bit the
    single-tensor loop torch picks on a CPU by default, in a quarter of its time. With
    ``bf16`` (whose numbers differ anyway): the fused step, ~8% of such an update faster
    again, where this torch has it."""
    if cfg.bf16:
        try:
            return torch.optim.Adam(params, lr=cfg.lr, fused=True)
        except (RuntimeError, TypeError, ValueError):
            pass  # no fused Adam for this device or torch: the multi-tensor one
    return torch.optim.Adam(params, lr=cfg.lr, foreach=True)


def default_network() -> nn.Module:
    """The paper's network (drl_local_planner.qnetwork.DuelingQNetwork, 28 actions)."""
    from drl_local_planner.qnetwork import ArchitectureConfig

    return network_of(ArchitectureConfig())


def network_of(arch: Any) -> nn.Module:
    """The dueling network of an ``ArchitectureConfig`` (a module-level function, so that a
    ``functools.partial`` of it pickles into env actors)."""
    from drl_local_planner.qnetwork import DuelingQNetwork

    return DuelingQNetwork(arch)


# --------------------------------------------------------------------------- agent


def epsilon_greedy(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Actions (n,) from Q values (n, actions): random with probability epsilon, else the
    argmax. Draws the same random numbers whatever epsilon is."""
    n = q.shape[0]
    explore = rng.random(n) < epsilon
    random_actions = rng.integers(0, q.shape[1], size=n)
    return np.where(explore, random_actions, q.argmax(axis=1)).astype(np.int64)


def batch_tensors(batch: Batch, device: Optional[torch.device] = None) -> Dict[str, torch.Tensor]:
    """A replay minibatch as torch tensors on ``device`` (float maps/vectors, int64 actions,
    bool flags); uint8 maps (``uint8_maps``) are scaled to [0, 1] there."""

    def maps(array: np.ndarray) -> torch.Tensor:
        tensor = torch.as_tensor(array, device=device)
        return tensor.float() / 255.0 if tensor.dtype == torch.uint8 else tensor

    tensors = {
        "maps": maps(batch.maps),
        "vector": torch.as_tensor(batch.vector, device=device),
        "next_maps": maps(batch.next_maps),
        "next_vector": torch.as_tensor(batch.next_vector, device=device),
        "actions": torch.as_tensor(batch.actions, dtype=torch.int64, device=device),
        "rewards": torch.as_tensor(batch.rewards, dtype=torch.float32, device=device),
        "terminated": torch.as_tensor(batch.terminated, dtype=torch.bool, device=device),
        "weights": torch.as_tensor(batch.weights, dtype=torch.float32, device=device),
    }
    if batch.discounts is not None:
        tensors["discounts"] = torch.as_tensor(batch.discounts, dtype=torch.float32, device=device)
    return tensors


class D3QNAgent:
    """Online and target nets, Adam, and the PER-weighted Huber update.

    ``network_factory()`` builds any ``nn.Module`` with ``forward(maps, vector) -> Q (B, n)``;
    called twice (online, target), so seed torch before constructing the agent. Both nets
    are moved to ``device``.
    """

    def __init__(
        self,
        cfg: D3QNConfig,
        network_factory: Callable[[], nn.Module] = default_network,
        device: Union[str, torch.device] = "cpu",
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.online = bf16_layout(network_factory().to(self.device), cfg.bf16)
        self.target = bf16_layout(network_factory().to(self.device), cfg.bf16)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.target.eval()
        self.optimizer = adam(list(self.online.parameters()), cfg)
        self.updates = 0

    @torch.no_grad()
    def q_values(self, maps: np.ndarray, vector: np.ndarray) -> np.ndarray:
        q = forward_q(
            self.online,
            torch.as_tensor(maps, device=self.device),
            torch.as_tensor(vector, device=self.device),
            self.cfg.bf16,
        )
        return q.cpu().numpy()

    def act(
        self, obs: Mapping[str, np.ndarray], epsilon: float, rng: np.random.Generator
    ) -> np.ndarray:
        """Epsilon-greedy actions (n,) for a batch of observations.

        Always evaluates the net and draws the same random numbers whatever epsilon is, so
        the stream of random numbers does not depend on epsilon.
        """
        maps = np.asarray(obs["maps"], dtype=np.float32)
        vector = np.asarray(obs["vector"], dtype=np.float32)
        return epsilon_greedy(self.q_values(maps, vector), epsilon, rng)

    def update(self, batch: Batch) -> Dict[str, Any]:
        """One gradient step; returns loss, mean_q, td_abs_mean and td_errors (B,) for PER."""
        cfg = self.cfg
        t = batch_tensors(batch, self.device)
        maps, vector, actions, weights = t["maps"], t["vector"], t["actions"], t["weights"]
        next_maps, next_vector = t["next_maps"], t["next_vector"]
        rewards, terminated = t["rewards"], t["terminated"]
        gamma = t.get("discounts", cfg.gamma)

        bf16 = cfg.bf16
        with torch.no_grad():
            next_q_target = forward_q(self.target, next_maps, next_vector, bf16)
            if cfg.double:
                next_q_online = forward_q(self.online, next_maps, next_vector, bf16)
                target = double_dqn_target(rewards, terminated, next_q_online, next_q_target, gamma)
            else:
                target = max_target(rewards, terminated, next_q_target, gamma)
            if cfg.advantage_learning > 0.0:
                q_target = forward_q(self.target, maps, vector, bf16)
                target = advantage_learning_target(
                    target, q_target, actions, cfg.advantage_learning
                )

        q = forward_q(self.online, maps, vector, bf16).gather(1, actions[:, None]).squeeze(1)
        td = target - q
        per_sample = nn.functional.huber_loss(q, target, reduction="none", delta=cfg.huber_delta)
        loss = (weights * per_sample).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.online.parameters(), cfg.grad_clip)
        self.optimizer.step()
        self.updates += 1

        td_np = td.detach().cpu().numpy()
        return {
            "loss": float(loss.detach()),
            "mean_q": float(q.detach().mean()),
            "td_abs_mean": float(np.abs(td_np).mean()),
            "td_errors": td_np,
        }

    def sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def maybe_sync_target(self) -> bool:
        """Sync after every ``target_sync_every``-th update; True when it did."""
        if self.updates > 0 and self.updates % self.cfg.target_sync_every == 0:
            self.sync_target()
            return True
        return False

    def state_dict(self) -> Dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:
            if not group.get("fused"):
                group["foreach"] = True  # a checkpoint from before it was set says None
        self.updates = int(state["updates"])
