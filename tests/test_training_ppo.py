"""The PPO scan baseline (training.ppo): preprocessing, GAE, loss, network, wrapper, a tiny run."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drl_local_planner.local_planner import SafeLocalPlanner
from drl_local_planner.ppo_policy import PPOPlanner, ScanHistory, ScanPolicyNet, preprocess_scan
from training.__main__ import main as training_main
from training.envs import InProcessNavEnv, NavEnvConfig
from training.evaluate import Task, run_task
from training.ppo import (
    PPO_LOG_COLUMNS,
    PPOConfig,
    PPOConfigError,
    ScanObsWrapper,
    clipped_surrogate,
    compute_gae,
    train_ppo,
)

torch.set_num_threads(1)

SMALL_SIM = {
    "generate": True,
    "num_static_obstacles": 3,
    "num_moving_obstacles": 0,
    "max_goal_distance": 3.0,
}
CONFIG_YAML = Path(__file__).resolve().parents[1] / "training" / "configs" / "ppo.yaml"


def test_preprocess_scan_min_pools_replaces_misses_and_normalises():
    inf = np.inf
    ranges = np.array([1.0, inf, 3.0, 4.0, inf, inf, inf, inf, 12.0, np.nan, 5.0, 2.5])
    out = preprocess_scan(ranges.astype(np.float32), range_max=10.0, beams=3)
    # groups of 4: min(1, 10, 3, 4) = 1; all misses -> 10; min(10 (12 clipped), 10, 5, 2.5)
    np.testing.assert_allclose(out, [0.1, 1.0, 0.25], rtol=1e-6)
    assert out.dtype == np.float32
    with pytest.raises(ValueError, match="min-pooled"):
        preprocess_scan(np.ones(10), 10.0, 3)


def test_scan_history_fills_then_shifts_and_resets():
    h = ScanHistory(history=3, beams=2)
    f0, f1, f2, f3 = (np.full(2, v, np.float32) for v in (0.0, 0.1, 0.2, 0.3))
    np.testing.assert_array_equal(h.push(f0), [f0, f0, f0])
    np.testing.assert_array_equal(h.push(f1), [f0, f0, f1])
    np.testing.assert_array_equal(h.push(f2), [f0, f1, f2])
    np.testing.assert_array_equal(h.push(None), [f1, f2, f2])  # no new scan: repeat newest
    h.reset()
    np.testing.assert_array_equal(h.push(f3), [f3, f3, f3])


def test_gae_by_hand_with_terminal_and_with_truncation():
    gamma, lam = 0.9, 0.5
    rewards = np.array([1.0, 2.0, 3.0])
    values = np.array([0.5, 1.0, 1.5])
    final_values = np.array([0.0, 4.0, 0.0])
    last = np.array(2.0)
    flags = np.array([False, True, False])
    none = np.zeros(3, bool)

    # Step 1 terminates: no bootstrap there and no carry across it.
    # d2 = 3 + .9*2 - 1.5 = 3.3; d1 = 2 - 1 = 1; d0 = 1 + .9*1 - .5 = 1.4; A0 = 1.4 + .45*1
    adv, ret = compute_gae(rewards, values, flags, none, final_values, last, gamma, lam)
    np.testing.assert_allclose(adv, [1.85, 1.0, 3.3])
    np.testing.assert_allclose(ret, [2.35, 2.0, 4.8])

    # Step 1 is cut by the step limit: bootstrap from V(final obs) = 4, still no carry.
    # d1 = 2 + .9*4 - 1 = 4.6; A0 = 1.4 + .45*4.6 = 3.47
    adv, ret = compute_gae(rewards, values, none, flags, final_values, last, gamma, lam)
    np.testing.assert_allclose(adv, [3.47, 4.6, 3.3])
    np.testing.assert_allclose(ret, [3.97, 5.6, 4.8])

    # Terminated wins over truncated; (T, N) arrays work column by column.
    adv, _ = compute_gae(rewards, values, flags, flags, final_values, last, gamma, lam)
    np.testing.assert_allclose(adv, [1.85, 1.0, 3.3])
    both, _ = compute_gae(
        np.stack([rewards] * 2, 1),
        np.stack([values] * 2, 1),
        np.stack([flags, none], 1),
        np.stack([none, flags], 1),
        np.stack([final_values] * 2, 1),
        np.array([2.0, 2.0]),
        gamma,
        lam,
    )
    np.testing.assert_allclose(both, [[1.85, 3.47], [1.0, 4.6], [3.3, 3.3]])


def test_clipped_surrogate_by_hand():
    old = torch.zeros(2)
    new = torch.log(torch.tensor([1.5, 0.9])).requires_grad_(True)
    adv = torch.tensor([1.0, -1.0])
    loss, ratio = clipped_surrogate(new, old, adv, clip=0.2)
    # sample 0: min(1.5 * 1, 1.2 * 1) = 1.2 (clipped); sample 1: min(-0.9, -0.9) = -0.9
    assert loss.item() == pytest.approx(-(1.2 - 0.9) / 2)
    np.testing.assert_allclose(ratio.detach().numpy(), [1.5, 0.9], rtol=1e-6)
    loss.backward()
    # the clipped sample gives no gradient; d(-(r * A) / 2)/d logp = -r * A / 2 = 0.45
    np.testing.assert_allclose(new.grad.numpy(), [0.0, 0.45], rtol=1e-6)


def test_network_output_shapes():
    net = ScanPolicyNet(beams=90, history=3, vector=4, n_actions=28)
    logits, value = net(torch.rand(5, 3, 90), torch.rand(5, 4))
    assert logits.shape == (5, 28) and value.shape == (5,)
    assert net.conv(torch.rand(1, 3, 90)).shape == (1, 32 * 21)  # 90 -> 43 -> 21


def test_wrapper_builds_scan_obs_and_resets_history_per_episode():
    env = ScanObsWrapper(InProcessNavEnv(NavEnvConfig(sim=SMALL_SIM)), lookahead=2.0)
    obs, _ = env.reset(seed=5)
    assert obs["scan"].shape == (3, 90) and obs["scan"].dtype == np.float32
    assert obs["scan"].min() >= 0.0 and obs["scan"].max() <= 1.0
    np.testing.assert_array_equal(obs["scan"][0], obs["scan"][2])
    f0 = obs["scan"][2].copy()
    # Goal in polar form matches the env's own local goal (also 2 m along the path).
    gx, gy = InProcessNavEnv(NavEnvConfig(sim=SMALL_SIM)).reset(seed=5)[0]["vector"][:2]
    assert obs["vector"][0] == pytest.approx(math.hypot(gx, gy), abs=1e-5)
    assert obs["vector"][1] == pytest.approx(math.atan2(gy, gx), abs=1e-5)
    assert obs["vector"][0] <= 2.0 + 1e-5

    obs1 = env.step(24)[0]  # 0.6 m/s straight on
    obs2 = env.step(24)[0]
    np.testing.assert_array_equal(obs1["scan"][:2], [f0, f0])
    np.testing.assert_array_equal(obs2["scan"][:2], [f0, obs1["scan"][2]])
    assert obs2["vector"][2] == pytest.approx(env.sim.robot_velocity()[0])
    assert not np.array_equal(obs2["scan"][2], f0)

    new, _ = env.reset(seed=6)
    np.testing.assert_array_equal(new["scan"][0], new["scan"][2])
    np.testing.assert_array_equal(new["scan"][1], new["scan"][2])
    assert not np.array_equal(new["scan"][2], obs2["scan"][2])


def test_the_deployed_planner_builds_the_same_observation_as_the_training_wrapper():
    planner = PPOPlanner(ScanPolicyNet())
    wrapped = ScanObsWrapper(InProcessNavEnv(NavEnvConfig(sim=SMALL_SIM)))
    plain = InProcessNavEnv(NavEnvConfig(sim=SMALL_SIM))
    for seed in (1, 2):  # two episodes: the planner's history restarts at each goal
        obs, _ = wrapped.reset(seed=seed)
        plain.reset(seed=seed)
        planner.reset(plain.task.goal, plain.path)
        for action in (24, 17, 10):
            seen = planner.observe(plain.planner_inputs())
            np.testing.assert_array_equal(seen["scan"], obs["scan"])
            np.testing.assert_allclose(seen["vector"], obs["vector"])
            obs = wrapped.step(action)[0]
            plain.step(action)


def test_config_rejects_unknown_keys_and_loads_the_shipped_yaml(tmp_path, capsys):
    with pytest.raises(PPOConfigError, match="bogus, zeta"):
        PPOConfig.from_dict({"zeta": 1, "bogus": 2, "lr": 1e-3})
    with pytest.raises(PPOConfigError, match="num_minibatches"):
        PPOConfig(num_envs=3, n_steps=5, num_minibatches=2)
    bad = tmp_path / "bad.yaml"
    bad.write_text("n_step: 4\n")
    with pytest.raises(PPOConfigError, match=r"bad\.yaml.*n_step"):
        PPOConfig.from_yaml(bad)
    assert training_main(["ppo", str(bad)]) == 2  # one line on stderr, no traceback
    assert "unknown PPO config key(s): n_step" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"bad\.yaml: not a readable PPO checkpoint"):
        PPOPlanner.from_checkpoint(bad)
    cfg = PPOConfig.from_yaml(CONFIG_YAML)
    assert cfg.gae_lambda == 0.95 and cfg.clip_coef == 0.2 and cfg.lr == 3e-4


def test_tiny_run_writes_csv_and_checkpoint_and_the_policy_drives(tmp_path):
    cfg = PPOConfig(
        run_dir=str(tmp_path / "run"),
        total_steps=200,
        num_envs=2,
        n_steps=50,
        num_minibatches=2,
        update_epochs=2,
        checkpoint_every=1,
        scenario={"num_static_obstacles": 2, "min_goal_distance": 1.0, "max_goal_distance": 2.0},
        env={"max_steps": 30},
    )
    result = train_ppo(cfg)
    assert result.step == 200 and result.updates == 2 and result.episodes >= 2
    with open(tmp_path / "run" / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and list(rows[0]) == PPO_LOG_COLUMNS
    assert int(rows[-1]["step"]) == 200
    assert all(math.isfinite(float(r["value_loss"])) for r in rows)
    assert (tmp_path / "run" / "model.pt").is_file()
    assert not (tmp_path / "run" / "model.pt.tmp").exists()

    planner = PPOPlanner.from_checkpoint(result.checkpoint)
    for name, param in planner.net.state_dict().items():
        torch.testing.assert_close(param, result.net.state_dict()[name])
    env = InProcessNavEnv(NavEnvConfig(sim=SMALL_SIM, max_steps=8))
    record = run_task(env, SafeLocalPlanner(planner), Task(seed=3))
    assert 1 <= record["steps"] <= 8 and record["outcome"] in ("arrived", "collision", "timeout")
