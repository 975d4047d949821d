"""The trainer on the real in-process env: VecNavEnv's final_obs; the CLI's kill, resume and
run record on real worlds with the paper's network; a tiny run that must learn."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from drl_local_planner.qnetwork import load_checkpoint
from training.__main__ import main
from training.d3qn import D3QNAgent
from training.envs import InProcessNavEnv, NavEnvConfig, VecNavEnv, make_vec_env
from training.trainer import TrainConfig, train

torch.set_num_threads(1)

STAGE_ONE = {"num_static_obstacles": 2, "num_moving_obstacles": 0, "min_goal_distance": 1.0,
             "max_goal_distance": 2.0}  # fmt: skip
"""The first curriculum stage of training/configs/cpu.yaml."""


def test_vec_env_final_obs_is_the_finished_episodes_last_obs():
    env_kwargs = {"max_steps": 4}  # every episode ends within 4 steps: many ends in 12 steps
    vec = make_vec_env(2, 11, **env_kwargs)
    references = [InProcessNavEnv(NavEnvConfig.from_dict(env_kwargs)) for _ in range(2)]
    vec.set_curriculum(STAGE_ONE)
    obs, _ = vec.reset(seed=11)
    for i, ref in enumerate(references):
        ref.set_curriculum(STAGE_ONE)
        ref.reset(seed=11 + i)  # what VecNavEnv.reset does for env i
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(12):
        actions = rng.integers(0, 28, size=2)
        previous = obs
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        for i, ref in enumerate(references):
            last, reward, term, trunc, _ = ref.step(int(actions[i]))
            assert (rewards[i], terminated[i], truncated[i]) == (np.float32(reward), term, trunc)
            if not (term or trunc):
                assert "final_obs" not in infos[i]
                np.testing.assert_array_equal(obs["maps"][i], last["maps"])
                continue
            ends += 1
            final = infos[i]["final_obs"]
            np.testing.assert_array_equal(final["maps"], last["maps"])
            np.testing.assert_array_equal(final["vector"], last["vector"])
            # it continues the finished episode: the previous obs's frames shifted by one
            np.testing.assert_array_equal(final["maps"][:-1], previous["maps"][i][1:])
            # while the returned obs is the next episode's first: one frame, repeated
            first, _ = ref.reset()
            np.testing.assert_array_equal(obs["maps"][i], first["maps"])
            np.testing.assert_array_equal(obs["vector"][i], first["vector"])
            assert all(np.array_equal(f, first["maps"][0]) for f in first["maps"])
            assert not np.array_equal(final["vector"], obs["vector"][i])  # another goal
    assert ends >= 4


CONFIG = {
    "total_steps": 128,
    "num_envs": 2,
    "seed": 5,
    "checkpoint_every": 48,
    "log_every": 16,
    "d3qn": {"batch_size": 8, "replay_capacity": 1000, "learning_starts": 32, "train_every": 8,
             "target_sync_every": 4, "epsilon_decay_steps": 200, "per_beta_steps": 400},
    "curriculum": {"stages": [STAGE_ONE], "window": 5, "min_episodes": 5},
    "env": {"max_steps": 30},
}  # fmt: skip


def _progress(run_dir):
    with open(run_dir / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    timing = ("updates_per_s", "env_steps_per_s")
    return [{k: v for k, v in row.items() if k not in timing} for row in rows]


def test_cli_trains_checkpoints_and_resumes_on_the_real_env(tmp_path, monkeypatch):
    killed_cfg, recipe_cfg = tmp_path / "killed.yaml", tmp_path / "recipe.yaml"
    killed_cfg.write_text(yaml.safe_dump({**CONFIG, "run_dir": str(tmp_path / "killed")}))
    recipe_cfg.write_text(yaml.safe_dump({**CONFIG, "run_dir": str(tmp_path / "recipe")}))

    real_step = VecNavEnv.step
    calls = {"n": 0}

    def dies_at_step_80(self, actions):
        calls["n"] += 1
        if calls["n"] > 40:
            raise KeyboardInterrupt("killed")
        return real_step(self, actions)

    monkeypatch.setattr(VecNavEnv, "step", dies_at_step_80)
    with pytest.raises(KeyboardInterrupt):
        main(["train", str(killed_cfg), "--num-threads", "1"])
    monkeypatch.setattr(VecNavEnv, "step", real_step)
    run = tmp_path / "killed"
    assert (run / "checkpoints" / "latest").read_text() == "step_0000000048"
    assert main(["train", str(killed_cfg), "--resume", "--num-threads", "1"]) == 0

    first, second = yaml.safe_load((run / "record.yaml").read_text())["invocations"]
    assert first["command"] == f"python -m training train {killed_cfg} --num-threads 1"
    assert (first["outcome"], first["last_checkpoint"], first["end_step"]) == (
        "interrupted", 48, 80
    )  # fmt: skip
    assert (second["outcome"], second["start_step"], second["end_step"]) == ("finished", 48, 128)
    rows = _progress(run)
    assert [int(r["step"]) for r in rows] == list(range(16, 129, 16))  # 64 and 80 cut, rewritten
    # 49 vector steps from step 32 (learning_starts) to 128, 2 transitions each, 8 per update
    assert int(rows[-1]["updates"]) == 49 * 2 // 8

    # the record's recipe: each call with --total-steps at the step the next went on from
    _, _, actions, meta = load_checkpoint(run / "model_final_fp16.pt")
    assert len(actions) == 28 and meta["step"] == 128
    assert [c["steps"] for c in meta["lineage"]] == [[0, 48], [48, 128]]
    assert main(["train", str(recipe_cfg), "--total-steps", "48", "--num-threads", "1"]) == 0
    assert main(["train", str(recipe_cfg), "--resume", "--num-threads", "1"]) == 0
    assert _progress(tmp_path / "recipe") == rows
    name = "checkpoints/step_0000000128/state.pt"
    killed = torch.load(run / name, weights_only=False)["agent"]["online"]
    recipe = torch.load(tmp_path / "recipe" / name, weights_only=False)["agent"]["online"]
    for key, value in killed.items():
        assert torch.equal(value, recipe[key]), key


class PooledDuelingQ(nn.Module):
    """A dueling Q-network small enough to train in a test: the maps average-pooled to 6 x 6
    cells of 1 m, with the goal and velocity vector, through two layers of 64."""

    def __init__(self, map_size: int = 30, cells: int = 6, hidden: int = 64) -> None:
        super().__init__()
        self.pool = nn.AvgPool2d(map_size // cells)
        inputs = 3 * cells * cells + 4
        self.body = nn.Sequential(
            nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.value = nn.Linear(hidden, 1)
        self.advantage = nn.Linear(hidden, 28)

    def forward(self, maps: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        h = self.body(torch.cat([self.pool(maps).flatten(1), vector], dim=1))
        advantage = self.advantage(h)
        return self.value(h) + advantage - advantage.mean(dim=1, keepdim=True)


# The paper's reward times 0.01 (the same optimal policy, Q-values near 1 for the small
# network), a 30 x 30 map of the same 6 x 6 m (a quarter of the replay and pooling work).
LEARNING_ENV = {
    "max_steps": 60,
    "reward": {"arrival": 5.0, "collision": -5.0, "step": -0.05, "progress_per_metre": 1.0},
    "observation": {"size": 30, "resolution": 0.2},
}
LEARNING_RUN = {
    "total_steps": 24_000,
    "num_envs": 4,
    "seed": 0,
    "checkpoint_every": 10**7,  # the final one only
    "log_every": 2000,
    # gamma 0.9: goals 1-2 m are 10-20 steps away, and a short horizon learns them faster
    "d3qn": {"lr": 1e-3, "gamma": 0.9, "batch_size": 128, "replay_capacity": 20_000,
             "learning_starts": 500, "train_every": 2, "target_sync_every": 50,
             "epsilon_decay_steps": 12_000, "epsilon_end": 0.05, "per_beta_steps": 24_000,
             "num_threads": 1},
    "curriculum": {"stages": [{**STAGE_ONE, "num_static_obstacles": 1}], "window": 50,
                   "min_episodes": 50},
    "env": LEARNING_ENV,
}  # fmt: skip
EVAL_SEEDS = range(1000, 1020)
"""Fixed tasks, 20 per obstacle count; training draws its worlds from seed 0."""


def greedy_success(agent, obstacle_counts=(0, 2)) -> float:
    """Arrival rate of the greedy policy on stage-one tasks with 0 and 2 static obstacles."""
    env = InProcessNavEnv(NavEnvConfig.from_dict(LEARNING_ENV))
    arrived = []
    for count in obstacle_counts:
        env.set_curriculum({**STAGE_ONE, "num_static_obstacles": count})
        for seed in EVAL_SEEDS:
            obs, _ = env.reset(seed=seed)
            done = False
            while not done:
                q = agent.q_values(obs["maps"][None], obs["vector"][None])
                obs, _, terminated, truncated, info = env.step(int(np.argmax(q[0])))
                done = terminated or truncated
            arrived.append(info["arrived"])
    env.close()
    return float(np.mean(arrived))


@pytest.mark.timeout(900)  # ~80 s of one free core; the suite's 300 s is too tight on a busy one
def test_a_tiny_run_on_the_real_env_learns_to_reach_stage_one_goals(tmp_path):
    cfg = TrainConfig.from_dict({**LEARNING_RUN, "run_dir": str(tmp_path / "run")})
    torch.manual_seed(cfg.seed)  # as the trainer does: this is the run's initial network
    untrained = greedy_success(D3QNAgent(cfg.d3qn, PooledDuelingQ))
    result = train(cfg, network_factory=PooledDuelingQ, progress=False)
    trained = greedy_success(result.agent)
    print(f"greedy success on {2 * len(EVAL_SEEDS)} tasks: {untrained:.3f} -> {trained:.3f}")
    # measured: 0.025 -> 0.700 with seed 0; seeds 1-4 of the same run gave 0.475, 0.575, 0.700
    # and 0.775 (untrained 0.000-0.075), so 0.4 leaves room for another machine's float
    # rounding, which acts like another seed. The spread is wide: epsilon over 8k steps
    # instead of 12k gave 0.275-0.85 over three seeds.
    assert untrained <= 0.1
    assert trained >= 0.4


def test_warm_start_from_an_exported_network_file(tmp_path):
    """init_from may name a network file (the shipped model): its weights start the run."""
    from drl_local_planner.local_planner import default_model_file
    from training.trainer import TrainConfigError

    shipped = default_model_file("d3qn")
    no_updates = {**CONFIG["d3qn"], "learning_starts": 10**6}
    settings = {**CONFIG, "total_steps": 8, "checkpoint_every": 8, "init_from": shipped,
                "init_replay": False, "d3qn": no_updates}  # fmt: skip
    run = train(TrainConfig.from_dict({**settings, "run_dir": str(tmp_path / "run")}),
                progress=False)  # fmt: skip
    model, _, _, metadata = load_checkpoint(shipped)
    assert run.updates == 0
    for name, value in model.state_dict().items():
        assert torch.equal(run.agent.online.state_dict()[name], value), name
        assert torch.equal(run.agent.target.state_dict()[name], value), name
    # the exported network says what it started from, the shipped model's own record included
    _, _, _, exported = load_checkpoint(tmp_path / "run" / "model_final_fp16.pt")
    assert exported["warm_start"] == {"checkpoint": shipped, "metadata": metadata}
    with pytest.raises(TrainConfigError, match="holds no replay"):
        bad = {**settings, "init_replay": True, "run_dir": str(tmp_path / "bad")}
        train(TrainConfig.from_dict(bad), progress=False)


def test_a_run_with_the_time_since_progress_input_trains_and_deploys(tmp_path):
    """``env.observation.progress_horizon``: the envs give 5-value vectors, the trainer sizes
    the network for them (mirroring leaves the fifth value alone), and the exported network
    drives the deployed planner with the same input."""
    from drl_local_planner.d3qn_planner import D3QNPlanner
    from drl_local_planner.local_planner import PlannerInputs

    d3qn = {**CONFIG["d3qn"], "mirror": 0.5}
    env = {**CONFIG["env"], "observation": {"progress_horizon": 20}}
    settings = {**CONFIG, "total_steps": 64, "checkpoint_every": 64, "d3qn": d3qn, "env": env}
    result = train(TrainConfig.from_dict({**settings, "run_dir": str(tmp_path / "run")}),
                   progress=False)  # fmt: skip
    assert result.updates > 0
    assert result.agent.online.arch.vector_dim == 5
    planner = D3QNPlanner.from_checkpoint(str(tmp_path / "run" / "model_final_fp16.pt"))
    assert planner.builder.cfg.progress_horizon == 20
    grid = np.zeros((60, 60), np.int8)
    inputs = PlannerInputs(grid=grid, resolution=0.1, origin=(0.0, 0.0),
                           robot_pose=(3.0, 3.0, 0.0), plan=np.array([[3.0, 3.0], [5.0, 3.0]]),
                           velocity=(0.0, 0.0), now=0.0)  # fmt: skip
    planner.reset((5.0, 3.0), inputs.plan)
    for expected in (0.0, 0.05, 0.1):
        decision = planner.decide(inputs)
        assert decision.action is not None
        assert decision.observation.vector[4] == pytest.approx(expected)
