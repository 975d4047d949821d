"""D3QN pieces against numbers computed by hand; config loading; the update step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from tests.training_fakes import TinyQ as FakeEnvQ
from tests.training_fakes import fake_factory, small_config
from training.d3qn import (
    D3QNAgent,
    D3QNConfig,
    D3QNConfigError,
    advantage_learning_target,
    beta_at,
    double_dqn_target,
    epsilon_at,
    lr_at,
    max_target,
)
from training.replay import Batch
from training.trainer import train

torch.set_num_threads(1)


def test_double_and_max_targets_differ_by_hand():
    rewards = torch.tensor([1.0, 0.0])
    terminated = torch.tensor([False, False])
    # online prefers action 0 in row 0 (target says it is worth 2), the target's max is 5
    next_online = torch.tensor([[3.0, 1.0, 0.0], [0.0, 0.0, 9.0]])
    next_target = torch.tensor([[2.0, 5.0, 1.0], [4.0, 1.0, -1.0]])
    double = double_dqn_target(rewards, terminated, next_online, next_target, 0.5)
    plain = max_target(rewards, terminated, next_target, 0.5)
    # double: 1 + 0.5 * 2 = 2; 0 + 0.5 * (-1) = -0.5. max: 1 + 0.5 * 5 = 3.5; 0 + 0.5 * 4 = 2
    torch.testing.assert_close(double, torch.tensor([2.0, -0.5]))
    torch.testing.assert_close(plain, torch.tensor([3.5, 2.0]))


def test_termination_masks_the_bootstrap_truncation_does_not():
    # a truncated transition is passed with terminated=False: it bootstraps
    rewards = torch.tensor([-5.0, -5.0])
    terminated = torch.tensor([True, False])  # row 1 is the truncated one
    q = torch.tensor([[10.0, 20.0], [10.0, 20.0]])
    torch.testing.assert_close(
        double_dqn_target(rewards, terminated, q, q, 0.99), torch.tensor([-5.0, -5.0 + 19.8])
    )
    torch.testing.assert_close(max_target(rewards, terminated, q, 0.99), torch.tensor([-5.0, 14.8]))


def test_epsilon_and_beta_schedules():
    cfg = D3QNConfig(epsilon_start=1.0, epsilon_end=0.1, epsilon_decay_steps=100)
    assert epsilon_at(0, cfg) == 1.0
    assert epsilon_at(50, cfg) == pytest.approx(0.55)
    assert epsilon_at(100, cfg) == pytest.approx(0.1)
    assert epsilon_at(10_000, cfg) == pytest.approx(0.1)
    cfg = D3QNConfig(per_beta_start=0.4, per_beta_steps=200)
    assert beta_at(0, cfg) == pytest.approx(0.4)
    assert beta_at(100, cfg) == pytest.approx(0.7)
    assert beta_at(200, cfg) == 1.0
    assert beta_at(500, cfg) == 1.0
    assert D3QNConfig().per_beta_steps == 1_000_000
    for bad in (None, 0, 1.5, True):
        with pytest.raises(D3QNConfigError, match="per_beta_steps"):
            D3QNConfig(per_beta_steps=bad)


def test_the_learning_rate_decays_linearly_after_its_start_and_is_constant_without_an_end():
    assert lr_at(250_000, D3QNConfig(lr=5e-4)) == 5e-4  # the paper's: constant
    cfg = D3QNConfig(lr=5e-4, lr_end=5e-5, lr_decay_start=100, lr_decay_steps=200)
    assert lr_at(0, cfg) == lr_at(100, cfg) == 5e-4
    assert lr_at(200, cfg) == pytest.approx(2.75e-4)
    assert lr_at(300, cfg) == lr_at(10_000, cfg) == pytest.approx(5e-5)
    for bad in (0.0, -1e-4, float("inf"), "5e-5", True):
        with pytest.raises(D3QNConfigError, match="lr_end"):
            D3QNConfig(lr_end=bad)
    for bad in (-1, 2.5, True):
        with pytest.raises(D3QNConfigError, match="lr_decay_start"):
            D3QNConfig(lr_decay_start=bad)
    with pytest.raises(D3QNConfigError, match="lr_decay_steps"):
        D3QNConfig(lr_decay_steps=0)
    with pytest.raises(D3QNConfigError, match=r"write 5\.0e-5"):
        D3QNConfig(lr_end="5e-5")


def test_the_trainer_sets_the_scheduled_learning_rate_before_each_update(tmp_path, monkeypatch):
    rates = []

    def update(self, batch):
        rates.append(self.optimizer.param_groups[0]["lr"])
        n = len(batch.actions)
        return {"loss": 0.0, "mean_q": 0.0, "td_abs_mean": 0.0, "td_errors": np.zeros(n)}

    monkeypatch.setattr(D3QNAgent, "update", update)
    decay = {"lr": 3e-3, "lr_end": 3e-4, "lr_decay_start": 200, "lr_decay_steps": 200}
    cfg = small_config(tmp_path / "run", d3qn=decay)
    train(cfg, env_factory=fake_factory(), network_factory=FakeEnvQ, progress=False)
    assert rates[0] == pytest.approx(3e-3) and rates[-1] == pytest.approx(3e-4)
    assert all(a >= b for a, b in zip(rates, rates[1:])), "the rate only falls"
    assert any(3e-4 < r < 3e-3 for r in rates), "and falls linearly in between"


def test_config_from_yaml_rejects_unknown_keys_and_bad_values(tmp_path):
    path = tmp_path / "d3qn.yaml"
    path.write_text(yaml.safe_dump({"lr": 1e-3, "batch_size": 32}))
    cfg = D3QNConfig.from_dict(yaml.safe_load(path.read_text()))
    assert cfg.lr == 1e-3 and cfg.batch_size == 32 and cfg.gamma == 0.99
    with pytest.raises(D3QNConfigError, match=r"unknown d3qn key.*batchsize"):
        D3QNConfig.from_dict({"batchsize": 3})
    with pytest.raises(D3QNConfigError, match="gamma"):
        D3QNConfig(gamma=1.5)
    with pytest.raises(D3QNConfigError, match="batch_size"):
        D3QNConfig(batch_size=0)
    with pytest.raises(D3QNConfigError, match="double"):
        D3QNConfig(double="yes")


class TinyQ(torch.nn.Module):
    """Stand-in for DuelingQNetwork with the same forward signature."""

    def __init__(self, n_actions: int = 3) -> None:
        super().__init__()
        self.fc = torch.nn.Linear(4, n_actions)

    def forward(self, maps: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        return self.fc(vector) + 0.0 * maps.mean()


def fake_batch(n: int = 4, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(
        maps=rng.random((n, 3, 6, 6), dtype=np.float32),
        vector=rng.random((n, 4), dtype=np.float32),
        actions=rng.integers(0, 3, n),
        rewards=rng.random(n, dtype=np.float32),
        next_maps=rng.random((n, 3, 6, 6), dtype=np.float32),
        next_vector=rng.random((n, 4), dtype=np.float32),
        terminated=np.array([True, False] * (n // 2)),
        truncated=np.zeros(n, bool),
        weights=np.ones(n, np.float32),
        indices=np.arange(n),
    )


def test_update_loss_is_the_weighted_huber_of_the_td_error():
    torch.manual_seed(0)
    cfg = D3QNConfig(lr=1e-3, gamma=0.9, grad_clip=0.0)
    agent = D3QNAgent(cfg, TinyQ)
    batch = fake_batch()._replace(weights=np.array([1.0, 0.5, 0.25, 0.0], np.float32))
    with torch.no_grad():
        q_all = agent.online(torch.as_tensor(batch.maps), torch.as_tensor(batch.vector)).numpy()
        nq_on = agent.online(torch.as_tensor(batch.next_maps), torch.as_tensor(batch.next_vector))
        nq_t = agent.target(torch.as_tensor(batch.next_maps), torch.as_tensor(batch.next_vector))
    q = q_all[np.arange(4), batch.actions]
    best = nq_on.numpy().argmax(1)
    target = batch.rewards + 0.9 * (~batch.terminated) * nq_t.numpy()[np.arange(4), best]
    td = target - q
    huber = np.where(np.abs(td) < 1, 0.5 * td**2, np.abs(td) - 0.5)
    out = agent.update(batch)
    assert out["loss"] == pytest.approx(float(np.mean(batch.weights * huber)), rel=1e-5)
    np.testing.assert_allclose(out["td_errors"], td, rtol=1e-5)
    assert out["mean_q"] == pytest.approx(float(q.mean()), rel=1e-5)
    assert out["td_abs_mean"] == pytest.approx(float(np.abs(td).mean()), rel=1e-5)


def test_n_step_discounts_replace_gamma_per_sample():
    torch.manual_seed(0)
    agent = D3QNAgent(D3QNConfig(gamma=0.9, grad_clip=0.0), TinyQ)
    batch = fake_batch()
    discounts = np.array([0.9, 0.81, 0.729, 0.9], np.float32)
    with torch.no_grad():
        nq_on = agent.online(torch.as_tensor(batch.next_maps), torch.as_tensor(batch.next_vector))
        nq_t = agent.target(torch.as_tensor(batch.next_maps), torch.as_tensor(batch.next_vector))
        q = agent.online(torch.as_tensor(batch.maps), torch.as_tensor(batch.vector)).numpy()
    next_value = nq_t.numpy()[np.arange(4), nq_on.numpy().argmax(1)]
    target = batch.rewards + discounts * (~batch.terminated) * next_value
    out = agent.update(batch._replace(discounts=discounts))
    np.testing.assert_allclose(out["td_errors"], target - q[np.arange(4), batch.actions], rtol=1e-5)


class MapsQ(torch.nn.Module):
    """Q values that depend on the maps' scale."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = torch.nn.Linear(3 + 4, 3)

    def forward(self, maps: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.cat([maps.mean(dim=(2, 3)) * 10.0, vector], dim=1))


def test_uint8_maps_are_scaled_where_the_learner_runs():
    torch.manual_seed(0)
    batch = fake_batch()
    raw = batch._replace(
        maps=np.rint(batch.maps * 255).astype(np.uint8),
        next_maps=np.rint(batch.next_maps * 255).astype(np.uint8),
    )
    scaled = raw._replace(
        maps=raw.maps / np.float32(255), next_maps=raw.next_maps / np.float32(255)
    )
    a, b = (D3QNAgent(D3QNConfig(grad_clip=0.0), MapsQ) for _ in range(2))
    b.online.load_state_dict(a.online.state_dict())
    b.target.load_state_dict(a.target.state_dict())
    td_raw, td_scaled = a.update(raw)["td_errors"], b.update(scaled)["td_errors"]
    np.testing.assert_allclose(td_raw, td_scaled, rtol=1e-5)
    wrong = b.update(raw._replace(maps=raw.maps.astype(np.float32)))["td_errors"]
    assert not np.allclose(wrong, td_scaled, rtol=1e-3)  # unscaled maps would show


def test_target_sync_schedule():
    torch.manual_seed(0)
    agent = D3QNAgent(D3QNConfig(target_sync_every=3, lr=0.1), TinyQ)
    synced = []
    for k in range(1, 8):
        agent.update(fake_batch(seed=k))
        synced.append(agent.maybe_sync_target())
        same = all(
            torch.equal(a, b)
            for a, b in zip(agent.online.state_dict().values(), agent.target.state_dict().values())
        )
        assert same == synced[-1]
    assert synced == [False, False, True, False, False, True, False]


def test_act_is_greedy_at_zero_epsilon_and_uniform_at_one():
    torch.manual_seed(0)
    agent = D3QNAgent(D3QNConfig(), TinyQ)
    obs = {"maps": np.zeros((200, 3, 6, 6), np.float32), "vector": np.ones((200, 4), np.float32)}
    greedy = agent.act(obs, 0.0, np.random.default_rng(0))
    assert np.all(greedy == agent.q_values(obs["maps"], obs["vector"]).argmax(1))
    counts = np.bincount(agent.act(obs, 1.0, np.random.default_rng(0)), minlength=3)
    assert np.all(counts > 40)


def test_real_network_update_runs():
    from drl_local_planner.qnetwork import ArchitectureConfig, DuelingQNetwork

    torch.manual_seed(0)
    agent = D3QNAgent(D3QNConfig(), lambda: DuelingQNetwork(ArchitectureConfig()))
    rng = np.random.default_rng(0)
    batch = fake_batch(2)._replace(
        maps=rng.random((2, 3, 60, 60), dtype=np.float32),
        next_maps=rng.random((2, 3, 60, 60), dtype=np.float32),
        actions=np.array([0, 27]),
    )
    out = agent.update(batch)
    assert np.isfinite(out["loss"]) and out["td_errors"].shape == (2,)


def test_multi_tensor_adam_updates_bit_for_bit_as_the_single_tensor_loop():
    """The agent's Adam (foreach) against torch's CPU default, on the paper's network; and
    a state loaded from a checkpoint that said foreach None keeps the multi-tensor step."""
    from drl_local_planner.qnetwork import ArchitectureConfig, DuelingQNetwork

    rng = np.random.default_rng(0)
    batches = [
        fake_batch(4, seed)._replace(
            maps=rng.random((4, 3, 60, 60), dtype=np.float32),
            next_maps=rng.random((4, 3, 60, 60), dtype=np.float32),
            actions=rng.integers(0, 28, 4),
        )
        for seed in range(3)
    ]
    agents = []
    for foreach in (True, False):
        torch.manual_seed(0)
        agent = D3QNAgent(D3QNConfig(), lambda: DuelingQNetwork(ArchitectureConfig()))
        if not foreach:
            agent.optimizer = torch.optim.Adam(agent.online.parameters(), lr=agent.cfg.lr)
        for batch in batches:
            agent.update(batch)
        agents.append(agent)
    for name, value in agents[0].online.state_dict().items():
        assert torch.equal(value, agents[1].online.state_dict()[name]), name
    assert agents[0].optimizer.param_groups[0]["foreach"] is True
    agents[0].load_state_dict(agents[1].state_dict())  # saved with foreach None
    assert agents[0].optimizer.param_groups[0]["foreach"] is True


def test_bf16_is_an_opt_in_switch_that_updates_and_acts():
    from drl_local_planner.qnetwork import ArchitectureConfig, DuelingQNetwork

    assert D3QNConfig().bf16 is False
    assert D3QNConfig.from_dict({"bf16": True}).bf16 is True
    with pytest.raises(D3QNConfigError, match="bf16 must be true or false"):
        D3QNConfig.from_dict({"bf16": "yes"})
    agents = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        agents[bf16] = D3QNAgent(
            D3QNConfig(bf16=bf16), lambda: DuelingQNetwork(ArchitectureConfig())
        )
    assert agents[True].online.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    rng = np.random.default_rng(0)
    maps = rng.random((8, 3, 60, 60), dtype=np.float32)
    vector = rng.normal(size=(8, 4)).astype(np.float32)
    q32, q16 = agents[False].q_values(maps, vector), agents[True].q_values(maps, vector)
    assert q16.dtype == np.float32 and q16.shape == (8, 28)
    # the same weights: bf16 keeps 8 bits of mantissa, so within a few % of the Q range
    assert np.abs(q16 - q32).max() < 0.05 * np.abs(q32).max()
    batch = fake_batch(8)._replace(
        maps=maps, next_maps=maps[::-1].copy(), actions=rng.integers(0, 28, 8)
    )
    before = agents[True].online.fc1.weight.detach().clone()
    out = agents[True].update(batch)
    assert np.isfinite(out["loss"]) and out["td_errors"].dtype == np.float32
    assert agents[True].online.fc1.weight.dtype == torch.float32  # fp32 master weights
    assert not torch.equal(before, agents[True].online.fc1.weight)
    assert agents[True].optimizer.param_groups[0]["fused"] is True  # this torch has it
    agents[True].load_state_dict(agents[True].state_dict())
    assert agents[True].update(batch)["td_errors"].shape == (8,)


def test_advantage_learning_lowers_only_the_targets_of_actions_that_are_not_the_best():
    target = torch.tensor([10.0, 10.0, 10.0])
    q_target = torch.tensor([[5.0, 3.0, 1.0], [5.0, 3.0, 1.0], [0.0, 0.0, 2.0]])
    actions = torch.tensor([0, 2, 0])
    # gaps 0, 4, 2: the best action keeps its target, the others lose alpha times their gap
    out = advantage_learning_target(target, q_target, actions, 0.5)
    torch.testing.assert_close(out, torch.tensor([10.0, 8.0, 9.0]))
    torch.testing.assert_close(advantage_learning_target(target, q_target, actions, 0.0), target)
    assert D3QNConfig().advantage_learning == 0.0
    for bad in (1.0, -0.1, "0.5", True):
        with pytest.raises(D3QNConfigError, match="advantage_learning"):
            D3QNConfig(advantage_learning=bad)


def test_the_update_applies_advantage_learning_with_the_target_net_at_the_sampled_states():
    torch.manual_seed(0)
    plain = D3QNAgent(D3QNConfig(gamma=0.9, grad_clip=0.0), TinyQ)
    torch.manual_seed(0)
    gapped = D3QNAgent(D3QNConfig(gamma=0.9, grad_clip=0.0, advantage_learning=0.75), TinyQ)
    # the online net moves away from the target net so that the gap is the target net's
    with torch.no_grad():
        for agent in (plain, gapped):
            agent.online.fc.bias.add_(torch.tensor([3.0, -1.0, 0.5]))
    batch = fake_batch(8, seed=3)
    with torch.no_grad():
        q_t = gapped.target(torch.as_tensor(batch.maps), torch.as_tensor(batch.vector)).numpy()
    gap = q_t.max(1) - q_t[np.arange(8), batch.actions]
    assert (gap > 0).any() and (gap == 0).any()
    td_plain = plain.update(batch)["td_errors"]
    td_gapped = gapped.update(batch)["td_errors"]
    np.testing.assert_allclose(td_gapped, td_plain - 0.75 * gap, rtol=1e-5, atol=1e-6)
