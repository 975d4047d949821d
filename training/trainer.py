"""The training loop: vectorised env -> epsilon-greedy -> replay -> D3QN updates.

Run folder (``run_dir``)::

    config.yaml            the resolved config of the run
    progress.csv           one row per ``log_every`` env steps (columns: LOG_COLUMNS)
    tb/                    TensorBoard scalars, same names as the CSV
    checkpoints/latest     name of the newest complete checkpoint folder (atomic rename)
    checkpoints/step_N/    model.pt (qnetwork.save_checkpoint, float32), state.pt
                           (optimizer, target net, counters, RNG states, curriculum, env,
                           current obs), replay.npz (the whole replay, ~0.73 GB at 2e5)
    model_final_fp16.pt    float16 export at the end of the run
    eval.csv               greedy validation rows (with ``eval_every``)
    model_best_fp16.pt     float16 export of the best validated network so far

Warm start (``init_from``): a new run may begin from another run's checkpoint folder: its
online and target weights, and (``init_replay``) its replay, whose open episodes are
closed. The optimizer, counters and schedules start fresh from this run's config, so a
fine-tuning run can lower the learning rate and epsilon. Its ``config.yaml`` names the
folder it started from.

Validation (``eval_every``): every ``eval_every`` env steps the online network is run
greedily on ``eval_episodes`` fixed tasks per set in ``eval_sets`` (training.evaluate's test
sets, seeds from ``eval_seed``: keep them apart from the test seeds). The mean success rate
is logged; when it beats the best so far the network is exported as
``model_best_fp16.pt``. Picking the shipped network on held-out tasks instead of the last
checkpoint matters because greedy success moves by 20+ points from one checkpoint to the
next late in a run.

Resume: a checkpoint folder is written under a temp name, renamed, and only then named in
``latest``, so a kill at any moment leaves the previous checkpoint usable. ``resume=True``
loads it, cuts the CSV (and TensorBoard, ``purge_step``) back to its step and goes on. If the
env has ``state_dict()/load_state_dict()`` the run continues exactly as an uninterrupted one
would; otherwise the envs are reset with a seed derived from the step (open episodes in the
replay are closed; nothing stored is lost).
"""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Dict, List, Mapping, Optional, Union

import numpy as np
import torch
import yaml

from training.curriculum import Curriculum, CurriculumConfig
from training.d3qn import D3QNAgent, D3QNConfig, beta_at, default_network, epsilon_at
from training.replay import PrioritizedReplay

__all__ = ["LOG_COLUMNS", "TrainConfig", "TrainConfigError", "TrainResult", "train"]

LOG_COLUMNS = [
    "step",
    "episodes",
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "mean_return",
    "mean_length",
    "epsilon",
    "beta",
    "stage",
    "updates",
    "loss",
    "mean_q",
    "td_abs_mean",
    "updates_per_s",
    "env_steps_per_s",
]


class TrainConfigError(ValueError):
    """A training config is malformed or does not match the run being resumed."""


@dataclass
class TrainConfig:
    """A training run; loaded from YAML (``TrainConfig.from_yaml``), unknown keys rejected."""

    run_dir: str = "output/train"
    """Folder of logs and checkpoints (relative paths: to the working directory)."""
    total_steps: int = 1_000_000
    """Env transitions (all envs together) to train for."""
    num_envs: int = 8
    """Worlds stepped in turn by the vectorised env."""
    seed: int = 0
    """Seeds torch (network init), the env, exploration and replay sampling."""
    d3qn: D3QNConfig = field(default_factory=D3QNConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    env: Dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the env factory (training.envs.make_vec_env: NavEnvConfig)."""
    checkpoint_every: int = 50_000
    """Env transitions between checkpoints."""
    log_every: int = 5_000
    """Env transitions between CSV / TensorBoard rows."""
    stats_window: int = 100
    """Episodes the logged success/collision/timeout rates and means are taken over."""
    keep_checkpoints: int = 2
    """Checkpoint folders kept (the newest ones)."""
    init_from: Optional[str] = None
    """Checkpoint folder (``.../checkpoints/step_N``) of another run to warm-start from."""
    init_replay: bool = True
    """With ``init_from``: also load that run's replay."""
    eval_every: int = 0
    """Env steps between greedy validations (0: none)."""
    eval_episodes: int = 50
    """Validation tasks per set."""
    eval_seed: int = 50_000
    """First validation seed (training.evaluate's test sets use 100000 on)."""
    eval_sets: List[str] = field(default_factory=lambda: ["static", "moving"])
    """training.evaluate test sets to validate on."""

    def __post_init__(self) -> None:
        if isinstance(self.d3qn, Mapping):
            self.d3qn = D3QNConfig.from_dict(self.d3qn)
        if isinstance(self.curriculum, Mapping) or self.curriculum is None:
            self.curriculum = CurriculumConfig.from_dict(self.curriculum)
        if not isinstance(self.env, Mapping):
            raise TrainConfigError(f"env must be a mapping, got {self.env!r}")
        self.env = dict(self.env)
        if not isinstance(self.run_dir, str) or not self.run_dir:
            raise TrainConfigError(f"run_dir must be a non-empty string, got {self.run_dir!r}")
        for name in (
            "total_steps",
            "num_envs",
            "checkpoint_every",
            "log_every",
            "stats_window",
            "keep_checkpoints",
            "eval_episodes",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrainConfigError(f"{name} must be a positive integer, got {value!r}")
        for name in ("seed", "eval_every", "eval_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise TrainConfigError(f"{name} must be a non-negative integer, got {value!r}")
        if self.init_from is not None and not isinstance(self.init_from, str):
            raise TrainConfigError(f"init_from must be a folder path, got {self.init_from!r}")
        if not isinstance(self.init_replay, bool):
            raise TrainConfigError(f"init_replay must be true or false, got {self.init_replay!r}")
        from training.evaluate import TEST_SETS

        if not isinstance(self.eval_sets, list) or not self.eval_sets:
            raise TrainConfigError(f"eval_sets must be a non-empty list, got {self.eval_sets!r}")
        unknown = sorted(set(map(str, self.eval_sets)) - set(TEST_SETS))
        if unknown:
            raise TrainConfigError(
                f"eval_sets: unknown test set(s) {unknown}; known: {sorted(TEST_SETS)}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        if not isinstance(data, Mapping):
            raise TrainConfigError(
                f"a training config must be a mapping, got {type(data).__name__}"
            )
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise TrainConfigError(f"unknown training config key(s): {', '.join(unknown)}")
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: Union[str, os.PathLike]) -> TrainConfig:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
        try:
            return cls.from_dict(data or {})
        except ValueError as exc:
            raise TrainConfigError(f"{os.fspath(path)}: {exc}") from None

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class TrainResult:
    """What :func:`train` hands back (the files are in ``run_dir``)."""

    agent: D3QNAgent
    step: int
    updates: int
    episodes: int
    stage: int
    rows: List[Dict[str, float]]
    """The log rows written by this call (not those of an earlier, resumed call)."""
    losses: List[float]
    """Loss of every update made by this call."""


EnvFactory = Callable[..., Any]


def _default_env_factory(num_envs: int, seed: int, **env_kwargs: Any) -> Any:
    from training.envs import make_vec_env

    return make_vec_env(num_envs, seed, **env_kwargs)


# --------------------------------------------------------------------------- files


def _atomic_write_bytes(path: str, data: bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _latest_checkpoint(run_dir: str) -> Optional[str]:
    pointer = os.path.join(run_dir, "checkpoints", "latest")
    if not os.path.exists(pointer):
        return None
    with open(pointer, encoding="utf-8") as f:
        name = f.read().strip()
    folder = os.path.join(run_dir, "checkpoints", name)
    if not os.path.isdir(folder):
        raise TrainConfigError(f"checkpoints/latest names {name!r}, which does not exist")
    return folder


def _export_model(path: str, agent: D3QNAgent, cfg: TrainConfig, env: Any, meta: Dict, dtype: str):
    net = agent.online
    if not hasattr(net, "arch"):  # a stand-in network (tests): plain state dict
        buffer = io.BytesIO()
        torch.save({k: v.to(getattr(torch, dtype)) for k, v in net.state_dict().items()}, buffer)
        _atomic_write_bytes(path, buffer.getvalue())
        return
    from drl_local_planner.actions import ActionTable
    from drl_local_planner.observation import ObservationConfig
    from drl_local_planner.qnetwork import save_checkpoint

    first = getattr(env, "envs", [None])[0]
    actions = getattr(first, "actions", None) or ActionTable()
    obs_cfg = getattr(first, "obs_cfg", None)
    if not isinstance(obs_cfg, ObservationConfig):
        obs_cfg = ObservationConfig.from_dict(cfg.env.get("observation") or {})
    save_checkpoint(path, net, obs_cfg, actions, meta, dtype)


def _cut_csv(path: str, step: int) -> None:
    """Drop rows written after ``step`` by a run that was killed after its last checkpoint.

    For progress.csv and eval.csv alike: the header stays, the first column is the step.
    """
    if not os.path.exists(path):
        return
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    kept = rows[:1] + [r for r in rows[1:] if int(r[0]) <= step]
    out = io.StringIO()
    csv.writer(out).writerows(kept)
    _atomic_write_bytes(path, out.getvalue().encode("utf-8"))


# --------------------------------------------------------------------------- the loop


def train(
    config: Union[TrainConfig, str, os.PathLike],
    resume: bool = False,
    env_factory: Optional[EnvFactory] = None,
    network_factory: Callable[[], torch.nn.Module] = default_network,
    total_steps: Optional[int] = None,
    progress: bool = True,
    validator: Optional[Callable[[D3QNAgent, TrainConfig], Dict[str, float]]] = None,
) -> TrainResult:
    """Train (or, with ``resume``, go on training) the run that ``config`` describes.

    ``env_factory(num_envs, seed, **cfg.env)`` returns a VecNavEnv-like object (default:
    training.envs.make_vec_env). ``total_steps`` overrides the config's (e.g. to extend a
    finished run with ``resume``). ``validator(agent, cfg) -> {set: success rate}`` replaces
    the greedy validation on training.evaluate's test sets (tests).
    """
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_yaml(config)
    if total_steps is not None:
        cfg.total_steps = int(total_steps)
    d = cfg.d3qn
    env_factory = env_factory or _default_env_factory
    run_dir = cfg.run_dir
    ckpt_root = os.path.join(run_dir, "checkpoints")
    csv_path = os.path.join(run_dir, "progress.csv")
    os.makedirs(ckpt_root, exist_ok=True)
    latest = _latest_checkpoint(run_dir)
    if latest is not None and not resume:
        raise TrainConfigError(
            f"{run_dir} already holds a run (checkpoint {os.path.basename(latest)}): pass "
            "--resume or choose another run_dir"
        )
    torch.set_num_threads(d.num_threads)

    torch.manual_seed(cfg.seed)
    agent = D3QNAgent(d, network_factory)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1]))
    env = env_factory(cfg.num_envs, cfg.seed, **cfg.env)
    replay = PrioritizedReplay(
        d.replay_capacity,
        num_envs=cfg.num_envs,
        alpha=d.per_alpha,
        eps=d.per_eps,
        seed=int(np.random.SeedSequence([cfg.seed, 2]).generate_state(1)[0]),
        **_replay_shape(env),
    )
    curriculum = Curriculum.from_config(cfg.curriculum)
    episodes: deque = deque(maxlen=cfg.stats_window)
    step = episodes_done = 0
    pending_updates = 0  # env transitions not yet turned into updates

    if latest is not None:
        state = torch.load(os.path.join(latest, "state.pt"), weights_only=False)
        saved = dict(state["config"])
        now = cfg.to_dict()
        # total_steps may grow and the thread count follow the machine; all else must match
        for cfg_dict in (saved, now):
            cfg_dict["d3qn"] = {k: v for k, v in cfg_dict["d3qn"].items() if k != "num_threads"}
        differ = sorted(k for k in now if k != "total_steps" and saved.get(k) != now[k])
        if differ:
            raise TrainConfigError(
                f"cannot resume {run_dir}: config differs from the checkpoint's in "
                f"{', '.join(differ)}"
            )
        agent.load_state_dict(state["agent"])
        replay.load(os.path.join(latest, "replay.npz"))
        curriculum.load_state_dict(state["curriculum"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        step, episodes_done = int(state["step"]), int(state["episodes"])
        pending_updates = int(state["pending_updates"])
        episodes.extend(state["episode_stats"])
        env.set_curriculum(curriculum.params)
        if state["env"] is not None and hasattr(env, "load_state_dict"):
            env.load_state_dict(state["env"])
            obs = state["obs"]
        else:  # the env cannot be restored: start fresh episodes, close the open ones
            reseed = int(np.random.SeedSequence([cfg.seed, step]).generate_state(1)[0] >> 1)
            obs, _ = env.reset(seed=reseed)
            replay.end_episodes()
        _cut_csv(csv_path, step)
        best_eval = float(state.get("best_eval", -math.inf))
    else:
        if cfg.init_from is not None:
            _warm_start(cfg, agent, replay)
        with open(os.path.join(run_dir, "config.yaml"), "w", encoding="utf-8") as f:
            yaml.safe_dump(cfg.to_dict(), f, sort_keys=False)
        env.set_curriculum(curriculum.params)
        obs, _ = env.reset(seed=cfg.seed)
        best_eval = -math.inf

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=step + 1 if latest else None)
    new_csv = not os.path.exists(csv_path)
    csv_file = open(csv_path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (closed below)
    csv_writer = csv.DictWriter(csv_file, LOG_COLUMNS)
    if new_csv:
        csv_writer.writeheader()

    rows: List[Dict[str, float]] = []
    losses: List[float] = []
    window_stats: Dict[str, List[float]] = {"loss": [], "mean_q": [], "td_abs_mean": []}
    last_log = (step, agent.updates, time.perf_counter())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_steps, initial=step, unit="step", dynamic_ncols=True)

    last_checkpoint = step if latest is not None else -1

    def run_meta(**extra: Any) -> Dict[str, Any]:
        """Metadata of an exported network: where in the run it was taken."""
        meta = {"step": step, "updates": agent.updates, "seed": cfg.seed, "stage": curriculum.stage}
        meta.update(extra)
        return meta

    def checkpoint() -> None:
        nonlocal last_checkpoint
        if last_checkpoint == step:
            return
        last_checkpoint = step
        name = f"step_{step:010d}"
        tmp = os.path.join(ckpt_root, "." + name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        _export_model(os.path.join(tmp, "model.pt"), agent, cfg, env, run_meta(), "float32")
        state = {
            "config": cfg.to_dict(),
            "agent": agent.state_dict(),
            "curriculum": curriculum.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "step": step,
            "episodes": episodes_done,
            "pending_updates": pending_updates,
            "episode_stats": list(episodes),
            "env": env.state_dict() if hasattr(env, "state_dict") else None,
            "obs": {k: np.array(v) for k, v in obs.items()},
            "best_eval": best_eval,
        }
        buffer = io.BytesIO()
        torch.save(state, buffer)
        _atomic_write_bytes(os.path.join(tmp, "state.pt"), buffer.getvalue())
        replay.save(os.path.join(tmp, "replay.npz"))
        final = os.path.join(ckpt_root, name)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        _atomic_write_bytes(os.path.join(ckpt_root, "latest"), name.encode("utf-8"))
        kept = sorted(n for n in os.listdir(ckpt_root) if n.startswith("step_"))
        for old in kept[: -cfg.keep_checkpoints]:
            shutil.rmtree(os.path.join(ckpt_root, old), ignore_errors=True)

    def log_row() -> None:
        nonlocal last_log
        now = time.perf_counter()
        dt = max(now - last_log[2], 1e-9)

        def rate(key: str) -> float:
            return float(np.mean([e[key] for e in episodes])) if episodes else math.nan

        def mean(key: str) -> float:
            return float(np.mean(window_stats[key])) if window_stats[key] else math.nan

        row = {
            "step": step,
            "episodes": episodes_done,
            "success_rate": rate("success"),
            "collision_rate": rate("collision"),
            "timeout_rate": rate("timeout"),
            "mean_return": rate("return"),
            "mean_length": rate("length"),
            "epsilon": epsilon_at(step, d),
            "beta": beta_at(step, d),
            "stage": curriculum.stage,
            "updates": agent.updates,
            "loss": mean("loss"),
            "mean_q": mean("mean_q"),
            "td_abs_mean": mean("td_abs_mean"),
            "updates_per_s": (agent.updates - last_log[1]) / dt,
            "env_steps_per_s": (step - last_log[0]) / dt,
        }
        csv_writer.writerow(row)
        csv_file.flush()
        for key, value in row.items():
            if key != "step" and not (isinstance(value, float) and math.isnan(value)):
                writer.add_scalar(f"train/{key}", value, step)
        rows.append(row)
        for values in window_stats.values():
            values.clear()
        last_log = (step, agent.updates, now)

    eval_path = os.path.join(run_dir, "eval.csv")
    if latest is not None:
        _cut_csv(eval_path, step)

    def validate() -> None:
        nonlocal best_eval
        rates = (validator or _validate)(agent, cfg)
        score = float(np.mean(list(rates.values())))
        improved = score > best_eval
        if improved:
            best_eval = score
            meta = run_meta(validation_success=rates)
            _export_model(
                os.path.join(run_dir, "model_best_fp16.pt"), agent, cfg, env, meta, "float16"
            )
        new_file = not os.path.exists(eval_path)
        with open(eval_path, "a", newline="", encoding="utf-8") as f:
            eval_writer = csv.writer(f)
            if new_file:
                eval_writer.writerow(["step", *[f"success_{k}" for k in rates], "mean", "best"])
            eval_writer.writerow([step, *rates.values(), score, int(improved)])
        for key, value in rates.items():
            writer.add_scalar(f"eval/success_{key}", value, step)
        if bar is not None:
            summary = ", ".join(f"{k} {v:.2f}" for k, v in rates.items())
            bar.write(f"validation at step {step}: {summary}" + (" (best)" if improved else ""))

    try:
        while step < cfg.total_steps:
            epsilon = epsilon_at(step, d)
            actions = agent.act(obs, epsilon, rng)
            next_obs, rewards, terminated, truncated, infos = env.step(actions)
            # the auto-reset env returns the new episode's first obs; the replay needs the last
            true_next = {k: np.array(v, copy=True) for k, v in next_obs.items()}
            for i, info in enumerate(infos):
                if terminated[i] or truncated[i]:
                    for k in true_next:
                        true_next[k][i] = info["final_obs"][k]
            replay.add_batch(obs, actions, rewards, true_next, terminated, truncated)
            obs = next_obs
            step += cfg.num_envs

            for info in infos:
                if "episode" not in info:
                    continue
                ep = info["episode"]
                episodes_done += 1
                episodes.append({k: float(ep[k]) for k in ("return", "length", "success",
                                                           "collision", "timeout")})  # fmt: skip
                if curriculum.record(bool(ep["success"])):
                    env.set_curriculum(curriculum.params)

            if step >= d.learning_starts:
                pending_updates += cfg.num_envs
                while pending_updates >= d.train_every:
                    pending_updates -= d.train_every
                    batch = replay.sample(d.batch_size, beta_at(step, d))
                    out = agent.update(batch)
                    replay.update_priorities(batch.indices, out["td_errors"])
                    agent.maybe_sync_target()
                    losses.append(out["loss"])
                    for key in window_stats:
                        window_stats[key].append(out[key])

            if step // cfg.log_every > (step - cfg.num_envs) // cfg.log_every:
                log_row()
            if cfg.eval_every and step // cfg.eval_every > (step - cfg.num_envs) // cfg.eval_every:
                validate()  # before the checkpoint, so a resumed run has its best score
            if step // cfg.checkpoint_every > (step - cfg.num_envs) // cfg.checkpoint_every:
                checkpoint()
            if bar is not None:
                bar.update(cfg.num_envs)
                if episodes:
                    success = np.mean([e["success"] for e in episodes])
                    bar.set_postfix(success=f"{success:.2f}", stage=curriculum.stage,
                                    eps=f"{epsilon:.2f}", refresh=False)  # fmt: skip
        if not rows or rows[-1]["step"] != step:
            log_row()
        checkpoint()
        _export_model(
            os.path.join(run_dir, "model_final_fp16.pt"), agent, cfg, env, run_meta(), "float16"
        )
    finally:
        if bar is not None:
            bar.close()
        csv_file.close()
        writer.close()
        if hasattr(env, "close"):
            env.close()
    return TrainResult(agent, step, agent.updates, episodes_done, curriculum.stage, rows, losses)


def _warm_start(cfg: TrainConfig, agent: D3QNAgent, replay: PrioritizedReplay) -> None:
    """Weights (and replay) of another run's checkpoint folder; see the module docstring."""
    folder = cfg.init_from
    state_path = os.path.join(folder, "state.pt")
    if not os.path.isfile(state_path):
        raise TrainConfigError(
            f"init_from: {folder!r} is not a checkpoint folder (no state.pt; give "
            "<run_dir>/checkpoints/step_N)"
        )
    state = torch.load(state_path, weights_only=False)
    try:
        agent.online.load_state_dict(state["agent"]["online"])
        agent.target.load_state_dict(state["agent"]["target"])
    except RuntimeError as exc:
        raise TrainConfigError(f"init_from {folder!r}: network does not match: {exc}") from None
    if cfg.init_replay:
        replay_path = os.path.join(folder, "replay.npz")
        if not os.path.isfile(replay_path):
            raise TrainConfigError(f"init_from {folder!r} has no replay.npz (init_replay: false?)")
        replay.load(replay_path)
        replay.end_episodes()


def _validate(agent: D3QNAgent, cfg: TrainConfig) -> Dict[str, float]:
    """Greedy success rate of the online network per validation set (fixed seeds)."""
    from training.evaluate import make_env, run_episodes

    def act(env: Any, obs: Mapping[str, np.ndarray]):
        q = agent.q_values(obs["maps"][None], obs["vector"][None])
        return "action", int(np.argmax(q[0]))

    seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    agent.online.eval()
    rates = {}
    for name in cfg.eval_sets:
        env = make_env(name, 0.0, cfg.env)
        try:
            records = run_episodes(env, act, seeds)
        finally:
            env.close()
        rates[name] = float(np.mean([r["success"] for r in records]))
    agent.online.train()
    return rates


def _replay_shape(env: Any) -> Dict[str, int]:
    """History, map size and vector length from the env's (single-env) observation space."""
    space = getattr(env, "observation_space", None)
    try:
        history, size, _ = space["maps"].shape
        (vector_dim,) = space["vector"].shape
    except (TypeError, KeyError, ValueError):
        return {}  # the paper's 3 x 60 x 60 + 4
    return {"history": int(history), "map_size": int(size), "vector_dim": int(vector_dim)}
