"""Ape-X-style distributed training on Ray: actor processes collect, one learner learns.

Horgan et al. 2018 (Ape-X) split DQN into many actors, each stepping its own envs with a
copy of the network and its own epsilon, and one learner that holds the prioritized replay
and the optimizer and sends its weights back now and then. Here:

- :class:`ActorWorker` (a Ray actor, one process each): ``envs_per_actor`` envs behind the
  VecNavEnv contract, a copy of the network on the CPU (1 torch thread), and the same
  :class:`~training.collect.Collector` as the single-process trainer. Each task steps every
  env ``chunk_steps`` times and returns the transitions packed as the replay stores them
  (the newest map frame as uint8: about 7 kB a transition, not 86 kB of float stacks).
- :class:`ApexRun` (the driver process, which is the learner): a
  :class:`~training.trainer.TrainingRun` whose envs are the actors. Replay, updates,
  curriculum, logs, validation, checkpoints, ``--resume`` and run records are the
  reference trainer's own code; the learner's network lives on CUDA when there is one.
  The curriculum is decided here, from the episodes every actor reports, and sent to the
  actors with their next task; so are the weights, published every ``weight_sync_every``
  updates.
- Exploration: with one actor, the reference trainer's schedule (``d3qn.epsilon_*``); with
  N > 1, Ape-X's fixed ``eps_i = epsilon ** (1 + epsilon_alpha * i / (N - 1))``
  (0.4 ... 0.4 ** 8 by default).
- n-step targets: ``d3qn.n_step`` (both trainers), formed by the replay at sample time
  from the 1-step stream the actors send (training.replay).
- Update schedule: the learner makes the updates the reference makes, one per
  ``train_every`` transitions received after ``learning_starts``, so the replay ratio is the
  config's whatever the number of actors. Actors get a new task only while the learner owes
  at most ``max_update_lag`` updates: a slow learner holds the actors back instead of
  falling behind (null: never held, as in Ape-X, where the ratio then follows the speeds).
- Dead actors: Ray restarts an actor process that dies (``max_restarts``). Its task fails
  (ActorDiedError, or ActorUnavailableError while it restarts), so nothing of it reaches
  the learner; the transitions of its unfinished episodes already stored are dropped
  (``PrioritizedReplay.drop_open_episodes``), and the actor's next task, sent after a short
  wait, carries new seeds, the weights and the curriculum. Episodes are stored whole or not
  at all. A restart is seen as a new process id in a result (``actor_restarts`` in
  record.yaml); an actor whose tasks keep failing (Ray's restarts used up) fails the run.
  A resumed run drops the episodes open at its checkpoint the same way (actors cannot be
  checkpointed; the reference trainer closes them instead).

One actor, ``chunk_steps: 1``, ``weight_sync_every: 1``, ``max_update_lag: 0`` is the
reference trainer step for step (tests/test_training_apex.py checks transitions, losses
and weights); other settings trade that lock-step for overlap of acting and learning.

Why Ray core and not RLlib: the run must stay the project's own algorithm (network, loss,
replay with frames stored once, curriculum, checkpoint format, run records) so that the
single-process trainer is its reference and the equivalence can be tested; RLlib would
bring its own of each. RLlib's own Ape-X DQN was also moved out of RLlib into the
unmaintained rllib_contrib (ray-project/ray#36591). Ray core gives what is needed here and
nothing else: processes on one machine or a cluster, shared-memory transfer of numpy
arrays, and actor restarts.

Where it runs: ``address: null`` starts a local Ray for the run (``ray.init()``, actors
sharing the machine's cores, ``object_store_memory`` small); ``address: auto`` (or
``--ray-address auto``) joins a running cluster, whose nodes need this checkout and its
Python environment at the same path. The learner is this process: start it on the node
with the GPU.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch

from box2d_sim.config import check, load_dataclass
from training.collect import Collector, EnvSpec, Episode, env_spec
from training.d3qn import D3QNConfig, bf16_layout, epsilon_at, forward_q
from training.replay import Steps
from training.trainer import EnvFactory, TrainingRun

__all__ = ["ActorWorker", "ApexConfig", "ApexRun", "apex_epsilons"]

ACTOR_START_TIMEOUT = 120.0
"""[s] for the first actor to answer; Ray waits for ever for CPUs it cannot schedule."""
ACTOR_EXIT_TIMEOUT = 30.0
"""[s] to wait, at the end of a run, for the killed actors' CPUs to come back."""


@dataclass
class ApexConfig:
    """The ``ray:`` block of a training config; see the module docstring."""

    num_actors: int = 1
    """Actor processes. 1: the reference trainer's epsilon schedule; more: Ape-X epsilons."""
    envs_per_actor: Optional[int] = None
    """Envs each actor steps (null: the run's num_envs). The replay keeps
    num_actors * envs_per_actor env streams, num_actors * envs_per_actor >= 1 of them."""
    address: Optional[str] = None
    """null: a local Ray started for the run; ``auto`` or ``ray://HOST:PORT``: a cluster."""
    chunk_steps: int = 16
    """Vector steps per actor task (chunk_steps * envs_per_actor transitions a result)."""
    weight_sync_every: int = 10
    """Learner updates between weight broadcasts; an actor takes the newest at its next task."""
    max_update_lag: Optional[int] = 32
    """Updates the learner may owe before the actors get no new task (null: no limit)."""
    epsilon: float = 0.4
    """Ape-X base epsilon (num_actors > 1)."""
    epsilon_alpha: float = 7.0
    """Ape-X epsilon exponent (num_actors > 1)."""
    max_restarts: int = 10
    """Restarts Ray makes of each actor that dies (-1: no limit); one more death fails the run."""
    learner_device: str = "auto"
    """``auto`` (CUDA when torch sees a GPU), ``cpu`` or ``cuda``."""
    actor_cpus: float = 1.0
    """CPUs Ray reserves for each actor."""
    num_cpus: Optional[int] = None
    """Local Ray only: CPUs it schedules on (null: the cores, at least num_actors * actor_cpus,
    so that on a laptop every actor starts and they share the cores)."""
    object_store_memory: int = 256 * 2**20
    """Local Ray only: bytes of shared memory for results and weights in flight."""

    DEPLOYMENT: ClassVar[Tuple[str, ...]] = (
        "address",
        "max_restarts",
        "learner_device",
        "actor_cpus",
        "num_cpus",
        "object_store_memory",
    )
    """Keys that say where the run goes, not what it computes: they may change on --resume."""

    def __post_init__(self) -> None:
        check(self.num_actors >= 1, "num_actors", f"must be >= 1, got {self.num_actors}")
        per_actor = self.envs_per_actor
        check(
            per_actor is None or per_actor >= 1, "envs_per_actor", f"must be >= 1, got {per_actor}"
        )
        check(self.chunk_steps >= 1, "chunk_steps", f"must be >= 1, got {self.chunk_steps}")
        check(
            self.weight_sync_every >= 1,
            "weight_sync_every",
            f"must be >= 1, got {self.weight_sync_every}",
        )
        lag = self.max_update_lag
        check(lag is None or lag >= 0, "max_update_lag", f"must be >= 0 or null, got {lag}")
        check(0.0 < self.epsilon <= 1.0, "epsilon", f"must be in (0, 1], got {self.epsilon}")
        check(self.epsilon_alpha >= 0.0, "epsilon_alpha", f"must be >= 0, got {self.epsilon_alpha}")
        check(self.max_restarts >= -1, "max_restarts", f"must be >= -1, got {self.max_restarts}")
        devices = ("auto", "cpu", "cuda")
        check(
            self.learner_device in devices,
            "learner_device",
            f"must be one of {', '.join(devices)}, got {self.learner_device!r}",
        )
        check(self.actor_cpus > 0.0, "actor_cpus", f"must be > 0, got {self.actor_cpus}")
        check(
            self.num_cpus is None or self.num_cpus >= 1,
            "num_cpus",
            f"must be >= 1, got {self.num_cpus}",
        )
        check(
            self.object_store_memory >= 80 * 2**20,
            "object_store_memory",
            f"must be >= 80 MiB (Ray's minimum), got {self.object_store_memory}",
        )

    @classmethod
    def from_dict(cls, data: Optional[Mapping[str, Any]], where: str = "ray") -> ApexConfig:
        """From the ``ray:`` mapping; ConfigError (a ValueError) names any bad key."""
        return load_dataclass(cls, data, where)


def apex_epsilons(num_actors: int, epsilon: float = 0.4, alpha: float = 7.0) -> List[float]:
    """Ape-X's per-actor exploration ``epsilon ** (1 + alpha * i / (N - 1))``, i = 0..N-1."""
    if num_actors == 1:
        return [epsilon]
    return [epsilon ** (1.0 + alpha * i / (num_actors - 1)) for i in range(num_actors)]


# --------------------------------------------------------------------------- actor


Reset = Tuple[int, int, Any]
"""(env seed, env steps so far, entropy of the exploration random stream's SeedSequence)
for new episodes."""


class ActorWorker:
    """One actor process (wrapped by ``ray.remote``): envs, a network copy, a Collector.

    ``epsilon`` is a constant, or None for the reference schedule of ``d3qn`` over the
    actor's own env steps (one actor: the run's steps). The network is built by
    ``network_factory`` and only acts with weights sent by the learner.
    """

    def __init__(
        self,
        num_envs: int,
        env_seed: int,
        env_factory: EnvFactory,
        env_kwargs: Mapping[str, Any],
        network_factory: Callable[[], torch.nn.Module],
        epsilon: Optional[float],
        d3qn: D3QNConfig,
    ) -> None:
        torch.set_num_threads(1)
        self.env = env_factory(num_envs, env_seed, **dict(env_kwargs))
        self.network = bf16_layout(network_factory(), d3qn.bf16)
        self.network.requires_grad_(False)
        self.collector = Collector(self.env, np.random.default_rng(0))
        self.epsilon = epsilon
        self.d3qn = d3qn

    def spec(self) -> EnvSpec:
        return env_spec(self.env)

    def pid(self) -> int:
        return os.getpid()

    def run(
        self,
        vector_steps: int,
        reset: Optional[Reset] = None,
        weights: Optional[Mapping[str, torch.Tensor]] = None,
        curriculum: Optional[Dict[str, Any]] = None,
    ) -> Optional[Tuple[int, Steps, List[Episode]]]:
        """Take the weights and curriculum sent (if any), start new episodes (``reset``),
        then step every env ``vector_steps`` times: (this process's id, the transitions, the
        episodes that ended). None, without a step, from a process that has no episodes to
        go on with: Ray restarted it before the learner saw the death."""
        if reset is None and not self.collector.obs:
            return None
        if weights is not None:
            self.network.load_state_dict(weights)
        if curriculum is not None:
            self.env.set_curriculum(curriculum)
        if reset is not None:
            env_seed, steps, rng_seed = reset
            self.collector.rng = np.random.default_rng(np.random.SeedSequence(rng_seed))
            self.collector.reset(seed=env_seed, steps=steps)
        steps, episodes = self.collector.collect(self._q_values, self._epsilon, vector_steps)
        return os.getpid(), steps, episodes

    @torch.no_grad()
    def _q_values(self, maps: np.ndarray, vector: np.ndarray) -> np.ndarray:
        q = forward_q(self.network, torch.as_tensor(maps), torch.as_tensor(vector), self.d3qn.bf16)
        return q.numpy()

    def _epsilon(self, steps: int) -> float:
        return epsilon_at(steps, self.d3qn) if self.epsilon is None else self.epsilon


@dataclass
class ActorSlot:
    """The learner's view of one actor: its handle, task in flight and what it was sent."""

    index: int
    handle: Any
    task: Any = None
    """ObjectRef of the task in flight (None: idle)."""
    task_steps: int = 0
    """Vector steps of the task in flight."""
    reset: Optional[Reset] = None
    """New episodes to begin with the next task (first task, after a restart)."""
    weights_version: int = -1
    curriculum_version: int = -1
    pid: Optional[int] = None
    """Process id of the last result (a new one: Ray restarted the actor)."""
    restarts: int = 0
    failures: int = 0
    """Tasks lost in a row (reset by a result)."""
    not_before: float = 0.0
    """time.monotonic() before which it gets no task (a wait after a lost one)."""


# --------------------------------------------------------------------------- learner


class ApexRun(TrainingRun):
    """:class:`~training.trainer.TrainingRun` with Ray actors as its envs (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.slots: List[ActorSlot] = []
        self.owns_ray = False
        try:
            super().__init__(*args, **kwargs)
        except BaseException:
            self._close_envs()
            raise

    @property
    def ray_cfg(self) -> ApexConfig:
        return self.cfg.ray

    # ------------------------------------------------------------------ envs

    def _learner_device(self) -> str:
        device = self.ray_cfg.learner_device
        if device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        return device

    def _open_envs(
        self, env_factory: EnvFactory, network_factory: Callable[[], torch.nn.Module]
    ) -> Tuple[EnvSpec, int]:
        import ray

        cfg, rc = self.cfg, self.ray_cfg
        self.owns_ray = _connect(rc)
        self.envs_per_actor = rc.envs_per_actor or cfg.num_envs
        self.epsilons = apex_epsilons(rc.num_actors, rc.epsilon, rc.epsilon_alpha)
        remote = ray.remote(ActorWorker).options(
            num_cpus=rc.actor_cpus, max_restarts=rc.max_restarts, max_task_retries=0
        )
        for i in range(rc.num_actors):
            epsilon = None if rc.num_actors == 1 else self.epsilons[i]
            handle = remote.remote(
                self.envs_per_actor,
                cfg.seed + i * self.envs_per_actor,
                env_factory,
                cfg.env,
                network_factory,
                epsilon,
                cfg.d3qn,
            )
            self.slots.append(ActorSlot(i, handle))
        self.weights_ref: Any = None
        self.weights_version = -1
        self.curriculum_params: Dict[str, Any] = {}
        self.curriculum_version = 0
        self.dropped_transitions = 0
        self.lost_tasks = 0
        try:
            spec = ray.get(self.slots[0].handle.spec.remote(), timeout=ACTOR_START_TIMEOUT)
        except ray.exceptions.GetTimeoutError:
            free = ray.available_resources().get("CPU", 0.0)
            self._close_envs()
            raise RuntimeError(
                f"ray: no actor answered within {ACTOR_START_TIMEOUT:g} s; {rc.num_actors} "
                f"actors need {rc.num_actors * rc.actor_cpus:g} CPUs (ray.actor_cpus), the "
                f"cluster has {free:g} free"
            ) from None
        return spec, rc.num_actors * self.envs_per_actor

    def _begin_envs(self) -> None:
        self.curriculum_params = self.curriculum.params
        for slot in self.slots:
            # actor i's envs are envs i*M..(i+1)*M-1 of a one-process run with all N*M envs;
            # actor 0 explores with the reference trainer's random stream
            stream = [self.cfg.seed, 1] if slot.index == 0 else [self.cfg.seed, 1, slot.index]
            slot.reset = (self.cfg.seed + slot.index * self.envs_per_actor, 0, stream)
        self._publish_weights()

    def _restore_envs(self, state: Mapping[str, Any]) -> None:
        self.curriculum_params = self.curriculum.params
        for slot in self.slots:
            slot.reset = self._fresh_reset(slot.index)
        self.dropped_transitions += self.replay.drop_open_episodes(range(self.replay.num_envs))
        self._publish_weights()

    def _fresh_reset(self, index: int) -> Reset:
        """Seeds for new episodes of actor ``index`` after a resume or a lost task."""
        seeds = np.random.SeedSequence([self.cfg.seed, self.step, index, self.lost_tasks])
        env_seed, rng_seed = (int(x >> 1) for x in seeds.generate_state(2))
        return env_seed, self.step, rng_seed

    def _envs_state(self) -> Dict[str, Any]:
        return {"actor_restarts": [slot.restarts for slot in self.slots]}

    def _close_envs(self) -> None:
        if not self.slots and not self.owns_ray:
            return
        import ray

        held = len(self.slots) * self.ray_cfg.actor_cpus
        before = ray.available_resources().get("CPU", 0.0)
        for slot in self.slots:
            ray.kill(slot.handle, no_restart=True)
        self.slots = []
        # ray.kill returns before the actors are gone. Wait for their CPUs, so that a next
        # run on the same Ray (tests, a notebook, a cluster) can schedule its own actors.
        deadline = time.monotonic() + ACTOR_EXIT_TIMEOUT
        while held and time.monotonic() < deadline:
            if ray.available_resources().get("CPU", 0.0) >= before + held - 1e-6:
                break
            time.sleep(0.05)
        if self.owns_ray:
            ray.shutdown()
            self.owns_ray = False

    def _set_curriculum(self, params: Dict[str, Any]) -> None:
        self.curriculum_params = dict(params)
        self.curriculum_version += 1

    def _epsilon(self, step: int) -> float:
        """The schedule with one actor; the mean of the actors' epsilons with more (logged)."""
        if len(self.epsilons) == 1:
            return super()._epsilon(step)
        return float(np.mean(self.epsilons))

    # ------------------------------------------------------------------ the loop

    def _loop(self) -> None:
        """Hand out tasks, take results, learn; see the module docstring (update schedule)."""
        lag = self.ray_cfg.max_update_lag
        lag = math.inf if lag is None else lag
        while self.step < self.cfg.total_steps and not self.out_of_time():
            self._dispatch(lag)
            for slot in self._finished(block=self.updates_owed == 0):
                self._take(slot)
            if self.updates_owed > lag:
                while self.updates_owed > lag:  # the actors wait for these
                    self.update()
            elif self.updates_owed > 0:
                self.update()  # one, then look for results again
            self.epsilon = self._epsilon(self.step)
            self.periodic()
        if self.step >= self.cfg.total_steps and lag < math.inf:
            self.learn()  # the updates still owed, as the reference makes them

    def update(self) -> None:
        super().update()
        if self.agent.updates % self.ray_cfg.weight_sync_every == 0:
            self._publish_weights()

    def _publish_weights(self) -> None:
        """Put the online weights (CPU copies) in Ray's object store for the actors."""
        import ray

        weights = {
            k: v.detach().to("cpu", copy=True) for k, v in self.agent.online.state_dict().items()
        }
        self.weights_ref = ray.put(weights)
        self.weights_version += 1

    def _dispatch(self, lag: float) -> None:
        """A task for every idle actor, unless the learner owes more than ``lag`` updates or
        the tasks in flight already reach total_steps."""
        if self.updates_owed > lag:
            return
        m = self.envs_per_actor
        in_flight = sum(slot.task_steps * m for slot in self.slots if slot.task is not None)
        now = time.monotonic()
        for slot in self.slots:
            remaining = self.cfg.total_steps - self.step - in_flight
            if slot.task is not None or slot.not_before > now:
                continue
            if remaining <= 0:
                break
            steps = min(self.ray_cfg.chunk_steps, -(-remaining // m))
            weights = self.weights_ref if slot.weights_version != self.weights_version else None
            curriculum = None
            if slot.curriculum_version != self.curriculum_version:
                curriculum = self.curriculum_params
            slot.task = slot.handle.run.remote(steps, slot.reset, weights, curriculum)
            slot.task_steps = steps
            slot.reset = None
            slot.weights_version = self.weights_version
            slot.curriculum_version = self.curriculum_version
            in_flight += steps * m

    def _finished(self, block: bool) -> List[ActorSlot]:
        """The actors whose task is done (or failed), by index; waits for one if ``block``."""
        import ray

        tasks = [slot.task for slot in self.slots if slot.task is not None]
        if not tasks:
            if block:  # every actor waits after a lost task
                time.sleep(0.05)
            return []
        if block:
            ray.wait(tasks, num_returns=1)
        done, _ = ray.wait(tasks, num_returns=len(tasks), timeout=0)
        done = set(done)
        return [slot for slot in self.slots if slot.task is not None and slot.task in done]

    def _take(self, slot: ActorSlot) -> None:
        """Receive an actor's result, or handle a lost task."""
        import ray
        from ray.exceptions import RayActorError

        task, slot.task = slot.task, None
        try:
            result = ray.get(task)
        except RayActorError as exc:  # died, or unavailable while Ray restarts it
            self._lost_task(slot, f"{type(exc).__name__}: {exc}")
            return
        if result is None:
            self._lost_task(slot, "restarted by Ray between two tasks")
            return
        pid, steps, episodes = result
        if slot.pid is not None and pid != slot.pid:
            slot.restarts += 1
            self.record.update(actor_restarts=[s.restarts for s in self.slots])
        slot.pid, slot.failures = pid, 0
        self.receive(steps, episodes, first_env=slot.index * self.envs_per_actor)

    MAX_FAILURES = 30
    """Tasks of one actor lost in a row (about a minute of waits) that fail the run."""

    def _lost_task(self, slot: ActorSlot, reason: str) -> None:
        """Drop the actor's unfinished episodes; its next task, after a wait, begins new
        ones with the weights and the curriculum (module docstring, "Dead actors")."""
        slot.failures += 1
        self.lost_tasks += 1
        if slot.failures > self.MAX_FAILURES:
            raise RuntimeError(f"actor {slot.index}: {slot.failures} tasks lost in a row: {reason}")
        first = slot.index * self.envs_per_actor
        dropped = self.replay.drop_open_episodes(range(first, first + self.envs_per_actor))
        self.dropped_transitions += dropped
        slot.reset = self._fresh_reset(slot.index)
        slot.weights_version = slot.curriculum_version = -1  # a new process: send both again
        slot.not_before = time.monotonic() + min(0.1 * 2 ** (slot.failures - 1), 3.0)
        self.record.update(lost_tasks=self.lost_tasks, dropped_transitions=self.dropped_transitions)
        if dropped or slot.failures == 1:
            self._say(
                f"actor {slot.index} lost a task at step {self.step} ({reason}); {dropped} "
                "transitions of its unfinished episodes dropped"
            )

    def _say(self, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message)
        else:
            print(message, file=sys.stderr)


def _connect(cfg: ApexConfig) -> bool:
    """Ray for the run: the connection this process has, the cluster at ``cfg.address``, or
    a local one. True when this call started it (the run then shuts it down)."""
    import logging

    import ray

    if ray.is_initialized():
        return False
    if cfg.address is not None:
        ray.init(address=cfg.address, logging_level=logging.WARNING)
        return True
    cores = os.cpu_count() or 1
    num_cpus = cfg.num_cpus or max(cores, math.ceil(cfg.num_actors * cfg.actor_cpus))
    ray.init(
        address="local",  # a new instance, also when a cluster runs on this machine
        num_cpus=num_cpus,
        object_store_memory=cfg.object_store_memory,
        include_dashboard=False,
        logging_level=logging.WARNING,
    )
    return True
