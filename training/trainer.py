"""The training loop: vectorised env -> epsilon-greedy -> replay -> D3QN updates.

:func:`train` builds a :class:`TrainingRun` and calls :meth:`TrainingRun.run`, whose loop
is ``collect`` (one epsilon-greedy step of all envs, training.collect), ``receive`` (fill the
replay, count finished episodes, advance the curriculum) and ``learn`` (the gradient updates
owed), then ``periodic``: ``log``, ``validate`` and ``checkpoint`` on their periods. A run is
started fresh (``_start``, or ``_warm_start`` from another run) or resumed (``_resume``); all
of its state is in the run's fields. With a ``ray:`` block the same run is distributed
(training.apex.ApexRun, a subclass: actors collect, this process learns); this class is the
single-process reference it is tested against.

Run folder (``run_dir``)::

    config.yaml            the resolved config the run started with
    record.yaml            what ran: one entry per call of train() (see "Run record")
    progress.csv           one row per ``log_every`` env steps (columns: LOG_COLUMNS)
    tb/                    TensorBoard scalars, same names as the CSV
    checkpoints/latest     name of the newest complete checkpoint folder (atomic rename)
    checkpoints/step_N/    model.pt (qnetwork.save_checkpoint, float32), state.pt
                           (optimizer, target net, counters, RNG states, curriculum, env,
                           current obs, lineage), replay.npz (the whole replay, ~0.73 GB
                           at 2e5)
    model_final_fp16.pt    float16 export at the end of the run
    eval.csv               greedy validation rows (with ``eval_every``)
    model_best_fp16.pt     float16 export of the best validated network so far

Run record (``record.yaml``, written by the trainer only, atomically): ``invocations`` holds
one entry per call of :func:`train` on the folder, appended on ``--resume``: ``command`` (the
command line; ``python -m training`` passes its own), ``git_commit`` and
``git_dirty`` (uncommitted changes to tracked or untracked, not ignored, files),
``versions`` (python, numpy, torch), ``started``/``ended`` (UTC, ISO 8601), ``outcome``
(``running``, ``finished``, ``time limit`` (the ``time_limit`` of :func:`train` ran out: the
run was checkpointed and can be resumed), ``interrupted``, or ``failed: <error>``),
``start_step`` (0, or
the checkpoint it resumed from), ``last_checkpoint``, ``end_step`` and ``config`` (the
resolved config of that call). The entry is rewritten at start, at each checkpoint and at the
end, so a call killed outright keeps ``outcome: running`` and ``ended: null``, with the
step of its last checkpoint.

Exported networks (checkpoints' ``model.pt``, ``model_final_fp16.pt``,
``model_best_fp16.pt``) carry in their metadata what produced them: ``step``, ``updates``,
``seed``, ``stage``; ``command`` (the commands of the lineage, joined by ``&&``),
``git_commit``, ``git_dirty`` (true if any call of the lineage ran on a dirty tree),
``config``, ``lineage`` (the calls whose steps make up this network: ``command``,
``git_commit``, ``git_dirty``, ``started``, ``steps`` [from, to]) and ``warm_start`` (for
``init_from``: that checkpoint's folder and its own metadata, lineage included). A call that
was killed and resumed contributed only up to the checkpoint it was resumed from; with
``--total-steps`` set to that step it reproduces its part exactly, since no schedule depends
on total_steps.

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
import datetime
import functools
import io
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from typing import (
    Any,
    Callable,
    Dict,
    List,
    Mapping,
    NamedTuple,
    Optional,
    Sequence,
    Tuple,
    Union,
)

import numpy as np
import torch
import yaml

from drl_local_planner.fileio import atomic_open, atomic_write_text
from training.collect import Collector, EnvSpec, Episode, env_spec
from training.curriculum import Curriculum, CurriculumConfig
from training.d3qn import (
    D3QNAgent,
    D3QNConfig,
    beta_at,
    default_network,
    epsilon_at,
    lr_at,
    network_of,
)
from training.replay import PrioritizedReplay, Steps

__all__ = ["LOG_COLUMNS", "TrainConfig", "TrainConfigError", "TrainResult", "TrainingRun", "train"]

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
    ray: Optional[Any] = None
    """Distributed training on Ray: training.apex.ApexConfig fields (null: one process)."""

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
        _refuse_held_out_families(self)
        if self.ray is not None:
            from training.apex import ApexConfig

            self.ray = ApexConfig.from_dict(self.ray)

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
Validator = Callable[[D3QNAgent, TrainConfig], Dict[str, float]]

EPISODE_KEYS = ("return", "length", "success", "collision", "timeout")
"""Per-episode facts kept for the logged rates and means (``infos[i]["episode"]``)."""

UPDATE_KEYS = ("loss", "mean_q", "td_abs_mean")
"""Per-update values averaged into each log row."""


def _network_for_config(cfg: TrainConfig) -> Callable[[], torch.nn.Module]:
    """The paper's network with the inputs the config's ``env.observation`` makes (history,
    map size, vector length); the plain default when that is the paper's own."""
    from drl_local_planner.actions import ActionTable
    from drl_local_planner.observation import ObservationConfig
    from drl_local_planner.qnetwork import ArchitectureConfig

    obs_cfg = ObservationConfig.from_dict((cfg.env or {}).get("observation") or {})
    arch = ArchitectureConfig.for_planner(obs_cfg, ActionTable())
    if arch == ArchitectureConfig():
        return default_network
    return functools.partial(network_of, arch)


def _default_env_factory(num_envs: int, seed: int, **env_kwargs: Any) -> Any:
    from training.envs import make_vec_env

    return make_vec_env(num_envs, seed, **env_kwargs)


def train(
    config: Union[TrainConfig, str, os.PathLike],
    resume: bool = False,
    env_factory: Optional[EnvFactory] = None,
    network_factory: Optional[Callable[[], torch.nn.Module]] = None,
    total_steps: Optional[int] = None,
    progress: bool = True,
    validator: Optional[Validator] = None,
    command: Optional[Sequence[str]] = None,
    time_limit: Optional[float] = None,
) -> TrainResult:
    """Train (or, with ``resume``, go on training) the run that ``config`` describes.

    ``env_factory(num_envs, seed, **cfg.env)`` returns a VecNavEnv-like object (default:
    training.envs.make_vec_env). ``network_factory()`` builds the network (default: the
    paper's, sized for the config's ``env.observation``). ``total_steps`` overrides the
    config's (e.g. to extend a finished run with ``resume``). ``validator(agent, cfg) ->
    {set: success rate}`` replaces the greedy validation on training.evaluate's test sets
    (tests). ``command`` is the command line recorded in record.yaml and the exported
    metadata (default: this process's).
    ``time_limit`` [s]: stop after that long in the loop, checkpointed (outcome ``time
    limit``). A config with a ``ray:`` block runs training.apex.ApexRun.
    """
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_yaml(config)
    if total_steps is not None:
        cfg.total_steps = int(total_steps)
    if command is None:
        command = [os.path.basename(sys.executable), *sys.argv]
    run_class = TrainingRun
    if cfg.ray is not None:
        from training.apex import ApexRun

        run_class = ApexRun
    run = run_class(
        cfg,
        resume=resume,
        env_factory=env_factory or _default_env_factory,
        network_factory=network_factory or _network_for_config(cfg),
        validator=validator,
        progress=progress,
        command=shlex.join(command),
        time_limit=time_limit,
    )
    return run.run()


# --------------------------------------------------------------------------- the run


class LogMark(NamedTuple):
    """Counters at the previous log row, for the per-second rates of the next one."""

    step: int
    updates: int
    time: float


class TrainingRun:
    """One call of :func:`train` on a run folder; see the module docstring.

    What a distributed run does differently is in the methods marked "envs" below
    (``_open_envs``, ``_begin_envs``, ``_restore_envs``, ``_envs_state``, ``_close_envs``),
    ``_set_curriculum``, ``_epsilon`` and ``_loop``; the replay, the updates, the logs,
    validation, checkpoints and run records are this class's for both.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        resume: bool,
        env_factory: EnvFactory,
        network_factory: Callable[[], torch.nn.Module],
        validator: Optional[Validator],
        progress: bool,
        command: str,
        time_limit: Optional[float] = None,
    ) -> None:
        self.cfg = cfg
        self.time_limit = time_limit
        self.checkpoint_root = os.path.join(cfg.run_dir, "checkpoints")
        os.makedirs(self.checkpoint_root, exist_ok=True)
        latest = _latest_checkpoint(cfg.run_dir)
        if latest is not None and not resume:
            raise TrainConfigError(
                f"{cfg.run_dir} already holds a run (checkpoint {os.path.basename(latest)}): "
                "pass --resume or choose another run_dir"
            )
        torch.set_num_threads(cfg.d3qn.num_threads)
        torch.manual_seed(cfg.seed)  # before the agent: it seeds the network init
        self.agent = D3QNAgent(cfg.d3qn, network_factory, device=self._learner_device())
        self.spec, replay_envs = self._open_envs(env_factory, network_factory)
        self.replay = PrioritizedReplay(
            cfg.d3qn.replay_capacity,
            num_envs=replay_envs,
            alpha=cfg.d3qn.per_alpha,
            eps=cfg.d3qn.per_eps,
            seed=int(np.random.SeedSequence([cfg.seed, 2]).generate_state(1)[0]),
            **_replay_shape(self.spec.observation_space),
        )
        self.mirror = _mirror(cfg, self.spec)
        self.curriculum = Curriculum.from_config(cfg.curriculum)
        self.validator = validator or _validate
        self.episode_stats: deque = deque(maxlen=cfg.stats_window)
        self.step = 0
        self.periodic_step = 0  # self.step at the last periodic(): what the periods count from
        self.episodes_done = 0
        self.pending_updates = 0  # env transitions not yet turned into updates
        self.best_eval = -math.inf
        self.epsilon = epsilon_at(0, cfg.d3qn)
        self.call = _describe_call(command, cfg)
        self.lineage: List[Dict[str, Any]] = []  # the calls whose steps make up the network
        self.warm_start: Optional[Dict[str, Any]] = None
        if latest is None:
            self._start()
        else:
            self._resume(latest)
        self.periodic_step = self.step
        self.last_checkpoint = self.step if latest is not None else -1
        self.record = RunRecord(os.path.join(cfg.run_dir, "record.yaml"), self.call, self.step)
        self.log_file = ProgressLog(cfg.run_dir, self.step, resumed=latest is not None)
        self.update_window: Dict[str, List[float]] = {key: [] for key in UPDATE_KEYS}
        self.last_log = LogMark(self.step, self.agent.updates, time.perf_counter())
        self.rows: List[Dict[str, float]] = []
        self.losses: List[float] = []
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.total_steps, initial=self.step, unit="step",
                            dynamic_ncols=True)  # fmt: skip
        self.deadline = None if time_limit is None else time.perf_counter() + float(time_limit)

    # ------------------------------------------------------------------ envs

    def _learner_device(self) -> str:
        return "cpu"

    def _open_envs(
        self, env_factory: EnvFactory, network_factory: Callable[[], torch.nn.Module]
    ) -> Tuple[EnvSpec, int]:
        """Build the envs; (their spec, the number of env streams the replay keeps)."""
        cfg = self.cfg
        self.env = env_factory(cfg.num_envs, cfg.seed, **cfg.env)
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1]))
        self.collector = Collector(self.env, self.rng)
        return env_spec(self.env), cfg.num_envs

    def _begin_envs(self) -> None:
        """First episodes of a fresh run, at the current curriculum stage."""
        self.env.set_curriculum(self.curriculum.params)
        self.collector.reset(seed=self.cfg.seed)

    def _restore_envs(self, state: Mapping[str, Any]) -> None:
        """The envs as the checkpoint ``state`` left them, or fresh episodes (see the module
        docstring, "Resume")."""
        self.rng.bit_generator.state = state["rng"]
        self.env.set_curriculum(self.curriculum.params)
        if state["env"] is not None and hasattr(self.env, "load_state_dict"):
            self.env.load_state_dict(state["env"])
            self.collector.obs = state["obs"]
            self.collector.starts = self.replay.open_slot < 0
            self.collector.steps = self.step
        else:  # the env cannot be restored: start fresh episodes, close the open ones
            seed = int(np.random.SeedSequence([self.cfg.seed, self.step]).generate_state(1)[0] >> 1)
            self.collector.reset(seed=seed, steps=self.step)
            self.replay.end_episodes()

    def _envs_state(self) -> Dict[str, Any]:
        """The envs' part of state.pt."""
        return {
            "rng": self.rng.bit_generator.state,
            "env": self.env.state_dict() if hasattr(self.env, "state_dict") else None,
            "obs": {k: np.array(v) for k, v in self.collector.obs.items()},
        }

    def _close_envs(self) -> None:
        if hasattr(self.env, "close"):
            self.env.close()

    def _set_curriculum(self, params: Dict[str, Any]) -> None:
        """The curriculum moved on: the envs' next resets use ``params``."""
        self.env.set_curriculum(params)

    def _epsilon(self, step: int) -> float:
        """Exploration at env step ``step`` (the schedule of training.d3qn.epsilon_at)."""
        return epsilon_at(step, self.cfg.d3qn)

    # ------------------------------------------------------------------ the loop

    def run(self) -> TrainResult:
        """Act, store and learn until ``total_steps``; log, validate, checkpoint on period."""
        cfg = self.cfg
        outcome = "failed"
        try:
            self._loop()
            if not self.rows or self.rows[-1]["step"] != self.step:
                self.log()
            self.checkpoint()
            self._export(os.path.join(cfg.run_dir, "model_final_fp16.pt"), "float16")
            outcome = "finished" if self.step >= cfg.total_steps else "time limit"
        except KeyboardInterrupt:
            outcome = "interrupted"
            raise
        except Exception as exc:
            outcome = f"failed: {type(exc).__name__}: {exc}"
            raise
        finally:
            self._close(outcome)
        return TrainResult(self.agent, self.step, self.agent.updates, self.episodes_done,
                           self.curriculum.stage, self.rows, self.losses)  # fmt: skip

    def _loop(self) -> None:
        """Collect one step of every env, receive it, learn, periodic; until the end."""
        while self.step < self.cfg.total_steps and not self.out_of_time():
            self.epsilon = self._epsilon(self.step)
            steps, episodes = self.collector.collect(self.agent.q_values, self._epsilon, 1)
            self.receive(steps, episodes)
            self.learn()
            self.periodic()

    def out_of_time(self) -> bool:
        return self.deadline is not None and time.perf_counter() >= self.deadline

    def receive(self, steps: Steps, episodes: Sequence[Episode], first_env: int = 0) -> None:
        """Store transitions of envs ``first_env...`` (Steps with axes (vector steps, envs)),
        count the finished episodes (curriculum) and owe the updates for them."""
        vector_steps, num_envs = steps.actions.shape
        for j in range(num_envs):
            self.replay.extend(first_env + j, steps.of_env(j))
        # each vector step that ends at learning_starts or later owes its transitions
        ends = self.step + num_envs * np.arange(1, vector_steps + 1)
        learning = int(np.count_nonzero(ends >= self.cfg.d3qn.learning_starts))
        self.pending_updates += num_envs * learning
        self.step += steps.num_transitions
        for _, episode in episodes:
            self.episodes_done += 1
            self.episode_stats.append({k: float(episode[k]) for k in EPISODE_KEYS})
            if self.curriculum.record(bool(episode["success"])):
                self._set_curriculum(self.curriculum.params)

    @property
    def updates_owed(self) -> int:
        return self.pending_updates // self.cfg.d3qn.train_every

    def learn(self) -> None:
        """The gradient updates owed: one per ``train_every`` transitions after learning_starts."""
        while self.updates_owed > 0:
            self.update()

    def update(self) -> None:
        """One gradient update (one of those owed), priorities and target sync included."""
        d = self.cfg.d3qn
        self.pending_updates -= d.train_every
        batch = self.replay.sample(d.batch_size, beta_at(self.step, d), d.n_step, d.gamma,
                                   uint8_maps=self.agent.device.type != "cpu")  # fmt: skip
        if self.mirror is not None:
            # Drawn from the update count, so a resumed run mirrors the rows it would have.
            rng = np.random.default_rng([self.cfg.seed, 3, self.agent.updates])
            batch = self.mirror.augment(batch, d.mirror, rng)
        if d.lr_end is not None:
            # From the env step, so that a resumed run's rate is the one it would have had.
            for group in self.agent.optimizer.param_groups:
                group["lr"] = lr_at(self.step, d)
        out = self.agent.update(batch)
        self.replay.update_priorities(batch.indices, out["td_errors"])
        self.agent.maybe_sync_target()
        self.losses.append(out["loss"])
        for key in UPDATE_KEYS:
            self.update_window[key].append(out[key])

    def periodic(self) -> None:
        """log, validate and checkpoint where the steps since the last call crossed their
        periods; the progress bar."""
        cfg = self.cfg
        if self._crossed(cfg.log_every):
            self.log()
        if cfg.eval_every and self._crossed(cfg.eval_every):
            self.validate()  # before the checkpoint, so a resumed run has its best score
        if self._crossed(cfg.checkpoint_every):
            self.checkpoint()
        self.periodic_step = self.step
        self._show_progress()

    def _crossed(self, every: int) -> bool:
        """Whether the steps since the last ``periodic`` crossed a multiple of ``every``."""
        return self.step // every > self.periodic_step // every

    # ------------------------------------------------------------------ log, validate

    def log(self) -> None:
        """One row of LOG_COLUMNS: episode rates over the stats window, update means since
        the last row, schedules and speeds."""
        now = time.perf_counter()
        dt = max(now - self.last_log.time, 1e-9)

        def episode_mean(key: str) -> float:
            values = [e[key] for e in self.episode_stats]
            return float(np.mean(values)) if values else math.nan

        def update_mean(key: str) -> float:
            values = self.update_window[key]
            return float(np.mean(values)) if values else math.nan

        d = self.cfg.d3qn
        row = {
            "step": self.step,
            "episodes": self.episodes_done,
            "success_rate": episode_mean("success"),
            "collision_rate": episode_mean("collision"),
            "timeout_rate": episode_mean("timeout"),
            "mean_return": episode_mean("return"),
            "mean_length": episode_mean("length"),
            "epsilon": self._epsilon(self.step),
            "beta": beta_at(self.step, d),
            "stage": self.curriculum.stage,
            "updates": self.agent.updates,
            "loss": update_mean("loss"),
            "mean_q": update_mean("mean_q"),
            "td_abs_mean": update_mean("td_abs_mean"),
            "updates_per_s": (self.agent.updates - self.last_log.updates) / dt,
            "env_steps_per_s": (self.step - self.last_log.step) / dt,
        }
        self.log_file.write(row)
        self.rows.append(row)
        for values in self.update_window.values():
            values.clear()
        self.last_log = LogMark(self.step, self.agent.updates, now)

    def validate(self) -> None:
        """Greedy success per validation set; export the network when the mean is the best."""
        rates = self.validator(self.agent, self.cfg)
        score = float(np.mean(list(rates.values())))
        improved = score > self.best_eval
        if improved:
            self.best_eval = score
            path = os.path.join(self.cfg.run_dir, "model_best_fp16.pt")
            self._export(path, "float16", validation_success=rates)
        eval_path = os.path.join(self.cfg.run_dir, "eval.csv")
        new_file = not os.path.exists(eval_path)
        with open(eval_path, "a", newline="", encoding="utf-8") as f:
            eval_writer = csv.writer(f)
            if new_file:
                eval_writer.writerow(["step", *[f"success_{k}" for k in rates], "mean", "best"])
            eval_writer.writerow([self.step, *rates.values(), score, int(improved)])
        for key, value in rates.items():
            self.log_file.scalar(f"eval/success_{key}", value, self.step)
        if self.bar is not None:
            summary = ", ".join(f"{k} {v:.2f}" for k, v in rates.items())
            self.bar.write(
                f"validation at step {self.step}: {summary}" + (" (best)" if improved else "")
            )

    def _show_progress(self) -> None:
        if self.bar is None:
            return
        self.bar.update(self.step - self.bar.n)
        if self.episode_stats:
            success = np.mean([e["success"] for e in self.episode_stats])
            self.bar.set_postfix(success=f"{success:.2f}", stage=self.curriculum.stage,
                                 eps=f"{self.epsilon:.2f}", refresh=False)  # fmt: skip

    # ------------------------------------------------------------------ checkpoint, export

    def checkpoint(self) -> None:
        """Write checkpoints/step_N atomically, point ``latest`` at it, drop the oldest."""
        if self.last_checkpoint == self.step:
            return
        self.last_checkpoint = self.step
        root = self.checkpoint_root
        name = f"step_{self.step:010d}"
        tmp = os.path.join(root, "." + name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        self._export(os.path.join(tmp, "model.pt"), "float32")
        with atomic_open(os.path.join(tmp, "state.pt")) as f:
            torch.save(self._state(), f)
        self.replay.save(os.path.join(tmp, "replay.npz"))
        final = os.path.join(root, name)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        atomic_write_text(os.path.join(root, "latest"), name)
        kept = sorted(n for n in os.listdir(root) if n.startswith("step_"))
        for old in kept[: -self.cfg.keep_checkpoints]:
            shutil.rmtree(os.path.join(root, old), ignore_errors=True)
        self.record.update(last_checkpoint=self.step)

    def _state(self) -> Dict[str, Any]:
        """Everything but the replay and the weights' export that a resume needs (state.pt)."""
        return {
            "config": self.cfg.to_dict(),
            "agent": self.agent.state_dict(),
            "curriculum": self.curriculum.state_dict(),
            **self._envs_state(),
            "torch_rng": torch.get_rng_state(),
            "step": self.step,
            "episodes": self.episodes_done,
            "pending_updates": self.pending_updates,
            "episode_stats": list(self.episode_stats),
            "best_eval": self.best_eval,
            "lineage": [dict(c) for c in self.lineage],
            "warm_start": self.warm_start,
            "metadata": self.metadata(),  # for a run that warm-starts from this checkpoint
        }

    def metadata(self, **extra: Any) -> Dict[str, Any]:
        """What produced the network as it is now; see the module docstring."""
        lineage = []
        for i, call in enumerate(self.lineage):
            end = self.lineage[i + 1]["start_step"] if i + 1 < len(self.lineage) else self.step
            entry = {k: v for k, v in call.items() if k != "start_step"}
            lineage.append({**entry, "steps": [call["start_step"], end]})
        commands = [c["command"] for c in lineage if c.get("command")]
        dirty = any(c.get("git_dirty") for c in lineage)
        if self.warm_start is not None:
            parent = self.warm_start.get("metadata") or {}
            commands = ([parent["command"]] if parent.get("command") else []) + commands
            dirty = dirty or bool(parent.get("git_dirty"))
        meta = {
            "step": self.step,
            "updates": self.agent.updates,
            "seed": self.cfg.seed,
            "stage": self.curriculum.stage,
            "command": " && ".join(commands),
            "git_commit": self.call["git_commit"],
            "git_dirty": dirty,
            "config": self.cfg.to_dict(),
            "lineage": lineage,
            "warm_start": self.warm_start,
        }
        meta.update(extra)
        return meta

    def _export(self, path: str, dtype: str, **extra: Any) -> None:
        _export_model(path, self.agent, self.cfg, self.spec, self.metadata(**extra), dtype)

    def _close(self, outcome: str) -> None:
        if self.bar is not None:
            self.bar.close()
        self.log_file.close()
        self._close_envs()
        self.record.update(outcome=outcome, ended=_utc_now(), end_step=self.step)

    # ------------------------------------------------------------------ start, resume

    def _start(self) -> None:
        """A fresh run (optionally warm-started): config.yaml, curriculum, first reset."""
        cfg = self.cfg
        if cfg.init_from is not None:
            self._warm_start(cfg.init_from)
        with open(os.path.join(cfg.run_dir, "config.yaml"), "w", encoding="utf-8") as f:
            yaml.safe_dump(cfg.to_dict(), f, sort_keys=False)
        self._begin_envs()
        self.lineage = [_lineage_entry(self.call, 0)]

    def _warm_start(self, folder: str) -> None:
        """Weights (and replay) of another run's checkpoint folder, or the weights of an
        exported network (a model file such as the shipped ``d3qn.pt``); see the module
        docstring."""
        if os.path.isfile(folder):
            self._warm_start_from_network(folder)
            return
        state_path = os.path.join(folder, "state.pt")
        if not os.path.isfile(state_path):
            raise TrainConfigError(
                f"init_from: {folder!r} is not a checkpoint folder (no state.pt; give "
                "<run_dir>/checkpoints/step_N)"
            )
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        try:
            self.agent.online.load_state_dict(state["agent"]["online"])
            self.agent.target.load_state_dict(state["agent"]["target"])
        except RuntimeError as exc:
            raise TrainConfigError(f"init_from {folder!r}: network does not match: {exc}") from None
        if self.cfg.init_replay:
            replay_path = os.path.join(folder, "replay.npz")
            if not os.path.isfile(replay_path):
                raise TrainConfigError(
                    f"init_from {folder!r} has no replay.npz (init_replay: false?)"
                )
            self.replay.load(replay_path)
            self.replay.end_episodes()
        # that run's own lineage, so this network's metadata says how to make its start
        metadata = state.get("metadata") or _model_metadata(folder)
        self.warm_start = {"checkpoint": folder, "metadata": metadata}

    def _warm_start_from_network(self, path: str) -> None:
        """Online and target weights from an exported network (float16 exports are widened
        to float32); it carries no replay, so ``init_replay`` must be false."""
        from drl_local_planner.actions import ActionTable
        from drl_local_planner.checkpoint import CheckpointError, load_checkpoint
        from drl_local_planner.observation import ObservationConfig

        if self.cfg.init_replay:
            raise TrainConfigError(
                f"init_from {path!r} is a network file, which holds no replay: set "
                "init_replay: false"
            )
        try:
            model, _, _, metadata = load_checkpoint(
                path,
                expect_observation=ObservationConfig.from_dict(
                    (self.cfg.env or {}).get("observation") or {}
                ),
                expect_actions=self.spec.actions or ActionTable(),
            )
        except CheckpointError as exc:
            raise TrainConfigError(f"init_from {path!r}: {exc}") from None
        try:
            self.agent.online.load_state_dict(model.state_dict())
            self.agent.target.load_state_dict(model.state_dict())
        except RuntimeError as exc:
            raise TrainConfigError(f"init_from {path!r}: network does not match: {exc}") from None
        self.warm_start = {"checkpoint": path, "metadata": metadata}

    def _resume(self, folder: str) -> None:
        """Restore the checkpoint ``folder`` of this run; refuse a changed config."""
        cfg = self.cfg
        state = torch.load(os.path.join(folder, "state.pt"), map_location="cpu", weights_only=False)
        _check_resumable(cfg, dict(state["config"]))
        self.agent.load_state_dict(state["agent"])
        self.replay.load(os.path.join(folder, "replay.npz"))
        self.curriculum.load_state_dict(state["curriculum"])
        torch.set_rng_state(state["torch_rng"])
        self.step, self.episodes_done = int(state["step"]), int(state["episodes"])
        self.pending_updates = int(state["pending_updates"])
        self.episode_stats.extend(state["episode_stats"])
        self.best_eval = float(state.get("best_eval", -math.inf))
        self._restore_envs(state)
        # checkpoints from before run records: the steps up to here are of an unknown call
        earlier = state.get("lineage") or [_lineage_entry(None, 0)]
        self.lineage = [*earlier, _lineage_entry(self.call, self.step)]
        self.warm_start = state.get("warm_start")
        _cut_csv(os.path.join(cfg.run_dir, "progress.csv"), self.step)
        _cut_csv(os.path.join(cfg.run_dir, "eval.csv"), self.step)


def _check_resumable(cfg: TrainConfig, saved: Dict[str, Any]) -> None:
    """total_steps may grow, and the thread count and the ray block's deployment keys follow
    the machine; all else must match."""
    now = cfg.to_dict()
    saved["d3qn"] = dict(saved["d3qn"])
    if saved["d3qn"].get("per_beta_steps") is None:
        # written before per_beta_steps was its own key: beta followed that total_steps
        saved["d3qn"]["per_beta_steps"] = saved["total_steps"]
    saved["d3qn"].setdefault("n_step", 1)  # written before n-step targets
    saved["d3qn"].setdefault("bf16", False)  # written before the bf16 switch
    saved["d3qn"].setdefault("mirror", 0.0)  # written before mirror augmentation
    saved.setdefault("ray", None)
    for cfg_dict in (saved, now):
        cfg_dict["d3qn"] = {k: v for k, v in cfg_dict["d3qn"].items() if k != "num_threads"}
        if cfg_dict["ray"] is not None:  # where it runs may change, not what it computes
            from training.apex import ApexConfig

            ray = {k: v for k, v in cfg_dict["ray"].items() if k not in ApexConfig.DEPLOYMENT}
            cfg_dict["ray"] = ray
    differ = sorted(k for k in now if k != "total_steps" and saved.get(k) != now[k])
    if differ:
        raise TrainConfigError(
            f"cannot resume {cfg.run_dir}: config differs from the checkpoint's in "
            f"{', '.join(differ)}"
        )


# --------------------------------------------------------------------------- logs


class ProgressLog:
    """progress.csv (appended, LOG_COLUMNS) and TensorBoard scalars under ``train/``."""

    def __init__(self, run_dir: str, step: int, resumed: bool) -> None:
        from torch.utils.tensorboard import SummaryWriter

        # purge_step drops the events a killed call wrote after the checkpoint resumed from
        self.tensorboard = SummaryWriter(
            os.path.join(run_dir, "tb"), purge_step=step + 1 if resumed else None
        )
        path = os.path.join(run_dir, "progress.csv")
        new_file = not os.path.exists(path)
        self._file = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (close())
        self._csv = csv.DictWriter(self._file, LOG_COLUMNS)
        if new_file:
            self._csv.writeheader()

    def write(self, row: Mapping[str, float]) -> None:
        self._csv.writerow(row)
        self._file.flush()
        for key, value in row.items():
            if key != "step" and not (isinstance(value, float) and math.isnan(value)):
                self.tensorboard.add_scalar(f"train/{key}", value, row["step"])

    def scalar(self, tag: str, value: float, step: int) -> None:
        self.tensorboard.add_scalar(tag, value, step)

    def close(self) -> None:
        self._file.close()
        self.tensorboard.close()


class RunRecord:
    """record.yaml: one entry per call of :func:`train` (module docstring, "Run record").

    Reads the entries of earlier calls, appends this call's and rewrites the whole file
    atomically on every :meth:`update`, so a reader never sees half a file.
    """

    def __init__(self, path: str, call: Mapping[str, Any], start_step: int) -> None:
        self.path = path
        self.data: Dict[str, Any] = {"invocations": []}
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                self.data = yaml.safe_load(f) or self.data
        elif start_step > 0:  # a run resumed from a checkpoint older than run records
            self.data["unrecorded_steps"] = start_step
        self.entry = {
            **{k: v for k, v in call.items() if k != "config"},
            "ended": None,
            "outcome": "running",
            "start_step": start_step,
            "last_checkpoint": None,
            "end_step": None,
            "config": call["config"],
        }
        self.data["invocations"].append(self.entry)
        self._write()

    def update(self, **values: Any) -> None:
        self.entry.update(values)
        self._write()

    def _write(self) -> None:
        text = "# written by training.trainer at each start, checkpoint and end; do not edit\n"
        text += yaml.safe_dump(self.data, sort_keys=False)
        atomic_write_text(self.path, text)


def _describe_call(command: str, cfg: TrainConfig) -> Dict[str, Any]:
    """What this call is: the command, code version and the resolved config."""
    commit, dirty = _git_state()
    return {
        "command": command,
        "started": _utc_now(),
        "git_commit": commit,
        "git_dirty": dirty,
        "versions": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "torch": str(torch.__version__),  # a str subclass yaml cannot write
        },
        "config": cfg.to_dict(),
    }


def _lineage_entry(call: Optional[Mapping[str, Any]], start_step: int) -> Dict[str, Any]:
    if call is None:
        return {"command": None, "git_commit": None, "git_dirty": None, "started": None,
                "start_step": start_step}  # fmt: skip
    keys = ("command", "git_commit", "git_dirty", "started")
    return {**{k: call[k] for k in keys}, "start_step": start_step}


def _git_state() -> Tuple[Optional[str], Optional[bool]]:
    """(commit, dirty) of the checkout this package is in; (None, None) outside git."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*args: str) -> Optional[str]:
        try:
            out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                                 timeout=30, check=True)  # fmt: skip
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return None, None
    status = git("status", "--porcelain")
    return commit.strip(), None if status is None else bool(status.strip())


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _model_metadata(folder: str) -> Optional[Dict[str, Any]]:
    """The metadata of a checkpoint's model.pt, for checkpoints whose state.pt has none
    (written before run records); None for stand-in networks."""
    path = os.path.join(folder, "model.pt")
    if not os.path.isfile(path):
        return None
    payload = torch.load(path, map_location="cpu", weights_only=False)
    metadata = payload.get("metadata") if isinstance(payload, dict) else None
    return dict(metadata) if isinstance(metadata, dict) else None


# --------------------------------------------------------------------------- files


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


def _export_model(
    path: str, agent: D3QNAgent, cfg: TrainConfig, spec: EnvSpec, meta: Dict, dtype: str
) -> None:
    net = agent.online
    if not hasattr(net, "arch"):  # a stand-in network (tests): plain state dict
        with atomic_open(path) as f:
            state = {k: v.to("cpu", getattr(torch, dtype)) for k, v in net.state_dict().items()}
            torch.save(state, f)
        return
    from drl_local_planner.qnetwork import save_checkpoint

    obs_cfg, actions = _observation_and_actions(cfg, spec)
    save_checkpoint(path, net, obs_cfg, actions, meta, dtype)


def _observation_and_actions(cfg: TrainConfig, spec: EnvSpec) -> Tuple[Any, Any]:
    """The envs' ObservationConfig and ActionTable (the config's where the envs name none)."""
    from drl_local_planner.actions import ActionTable
    from drl_local_planner.observation import ObservationConfig

    actions = spec.actions or ActionTable()
    obs_cfg = spec.obs_cfg
    if not isinstance(obs_cfg, ObservationConfig):
        obs_cfg = ObservationConfig.from_dict((cfg.env or {}).get("observation") or {})
    return obs_cfg, actions


def _mirror(cfg: TrainConfig, spec: EnvSpec) -> Any:
    """The minibatch mirror (training.mirror.LeftRightMirror) of ``d3qn.mirror``, or None
    when it is 0."""
    if cfg.d3qn.mirror <= 0.0:
        return None
    from training.mirror import LeftRightMirror, MirrorError

    obs_cfg, actions = _observation_and_actions(cfg, spec)
    maps_shape = tuple(spec.observation_space["maps"].shape[-2:])
    vector_size = spec.observation_space["vector"].shape[-1]
    if maps_shape != (obs_cfg.size, obs_cfg.size) or vector_size != obs_cfg.vector_dim:
        raise TrainConfigError(
            f"d3qn mirror: the envs' maps are {maps_shape} and vectors {vector_size} long, not "
            f"the observation's {obs_cfg.size} x {obs_cfg.size} and {obs_cfg.vector_dim} "
            "(goal x, goal y, v, w[, time since progress]): the mirror would flip the wrong "
            "values"
        )
    try:
        return LeftRightMirror(actions, obs_cfg)
    except MirrorError as err:
        raise TrainConfigError(f"d3qn mirror: {err}") from None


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
    atomic_write_text(path, out.getvalue())


def _refuse_held_out_families(cfg: TrainConfig) -> None:
    """The held-out world families (training.evaluate.HELD_OUT_FAMILIES) are test families:
    no curriculum stage, env block or validation set of a training run may use them."""
    from training.evaluate import HELD_OUT_FAMILIES, TEST_SETS

    used = {
        "env.sim": (cfg.env.get("sim") or {}).get("family"),
        **{f"curriculum.stages[{i}]": s.get("family") for i, s in enumerate(cfg.curriculum.stages)},
        **{f"eval_sets ({name})": TEST_SETS[name].get("family") for name in cfg.eval_sets},
    }
    for where, family in used.items():
        for one in family if isinstance(family, (list, tuple)) else [family]:
            if one not in HELD_OUT_FAMILIES:
                continue
            raise TrainConfigError(
                f"{where}: family {one!r} is held out of training and validation "
                f"(held out: {', '.join(HELD_OUT_FAMILIES)}); it is for testing only"
            )


def _validate(agent: D3QNAgent, cfg: TrainConfig) -> Dict[str, float]:
    """Success rate per validation set (fixed seeds from ``eval_seed``) of the online network
    as the robot runs it: planner + safety layer + goal monitor + replanning, through the
    same ``training.evaluate.run_task`` as the published test tables."""
    from drl_local_planner.observation import ObservationConfig
    from training.evaluate import evaluate, generated_set, network_planner

    obs_cfg = ObservationConfig.from_dict((cfg.env or {}).get("observation") or {})
    planner = network_planner(agent.q_values, obs_cfg)
    task_sets = [generated_set(name, cfg.eval_seed, cfg.eval_episodes) for name in cfg.eval_sets]
    # The validation worlds are the test sets' own: training's sim settings (e.g. laser
    # noise of a noise-trained run) stay out of them, as in the test tables.
    env = {k: v for k, v in (cfg.env or {}).items() if k != "sim"}
    agent.online.eval()
    try:
        rows = evaluate({"d3qn": planner}, task_sets, progress=False, env_overrides=env)
    finally:
        agent.online.train()
    return {row.test_set: row.success_rate for row in rows}


def _replay_shape(space: Any) -> Dict[str, int]:
    """History, map size and vector length from the (single-env) observation space."""
    try:
        history, size, _ = space["maps"].shape
        (vector_dim,) = space["vector"].shape
    except (TypeError, KeyError, ValueError):
        return {}  # the paper's 3 x 60 x 60 + 4
    return {"history": int(history), "map_size": int(size), "vector_dim": int(vector_dim)}
