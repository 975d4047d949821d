"""Q-network: shapes, 'same' padding, dueling head, numpy twin, checkpoints, policy.

One file for the modules of the split network: architecture, qnetwork (torch), numpy_qnetwork,
checkpoint and q_policy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from drl_local_planner import q_policy, qnetwork
from drl_local_planner.actions import ActionTable
from drl_local_planner.architecture import (
    ArchitectureConfig,
    ArchitectureError,
    dueling_aggregate,
    parameter_count,
    same_padding,
)
from drl_local_planner.checkpoint import (
    CheckpointError,
    export_npz,
    load_checkpoint,
    save_checkpoint,
)
from drl_local_planner.numpy_qnetwork import NumpyQNetwork
from drl_local_planner.observation import Observation, ObservationConfig
from drl_local_planner.q_policy import QPolicy
from drl_local_planner.qnetwork import DuelingQNetwork

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED_MODELS = [
    os.path.join(REPO, "drl_local_planner", "models", name)
    for name in ("d3qn.pt", "d3qn_untrained.pt")
]


def scaled_model(seed: int = 0, arch=None) -> DuelingQNetwork:
    """Random weights large enough that Q values are O(1), so 1e-4 means something."""
    torch.manual_seed(seed)
    model = DuelingQNetwork(arch)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("weight"):
                fan_in = p[0].numel()
                p.normal_(0.0, (2.0 / fan_in) ** 0.5)
            else:
                p.normal_(0.0, 0.1)
    return model.eval()


def random_inputs(batch: int, seed: int = 1, size: int = 60):
    rng = np.random.default_rng(seed)
    maps = rng.random((batch, 3, size, size), dtype=np.float32)
    vector = rng.normal(size=(batch, 4)).astype(np.float32)
    return maps, vector


# --------------------------------------------------------------------------- architecture


def test_same_padding_hand_values():
    # conv1: ceil(60 / 4) = 15, (15 - 1) * 4 + 8 - 60 = 4 -> 2 + 2
    assert same_padding(60, 8, 4) == (2, 2)
    # conv2: ceil(15 / 2) = 8, (8 - 1) * 2 + 4 - 15 = 3 -> 1 before, 2 after (TF: odd one after)
    assert same_padding(15, 4, 2) == (1, 2)
    assert same_padding(8, 3, 1) == (1, 1)
    assert same_padding(5, 1, 2) == (0, 0)


def test_layer_sizes_60_15_8_and_flatten_4096():
    model = DuelingQNetwork()
    sizes = {}
    hooks = [
        getattr(model, name).register_forward_hook(
            lambda _m, _i, out, name=name: sizes.__setitem__(name, tuple(out.shape))
        )
        for name in ("conv1", "conv2", "conv3", "conv6", "fc1")
    ]
    with torch.no_grad():
        q = model(torch.zeros(2, 3, 60, 60), torch.zeros(2, 4))
    for h in hooks:
        h.remove()
    assert q.shape == (2, 28)
    assert sizes["conv1"] == (2, 32, 15, 15)
    assert sizes["conv2"] == (2, 64, 8, 8)
    assert sizes["conv3"] == (2, 64, 8, 8)
    assert sizes["conv6"] == (2, 64, 8, 8)
    assert model.fc1.in_features == 4096 == ArchitectureConfig().flat_size


def test_parameter_count():
    model = DuelingQNetwork()
    n = sum(p.numel() for p in model.parameters())
    print(f"\nDuelingQNetwork parameters: {n:,}")
    assert n == parameter_count() == 2_562_237


def test_dueling_aggregate_hand_example():
    # V = 1, A = [1, 2, 3]: mean(A) = 2 -> Q = 1 + A - 2 = [0, 1, 2]
    np.testing.assert_allclose(
        dueling_aggregate(np.array([[1.0]]), np.array([[1.0, 2, 3]])), [[0, 1, 2]]
    )
    # V = -2, A = [0, 0, 6]: mean 2 -> [-4, -4, 2]
    value = np.array([[1.0], [-2.0]])
    adv = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 6.0]])
    expected = np.array([[0.0, 1.0, 2.0], [-4.0, -4.0, 2.0]])
    np.testing.assert_allclose(dueling_aggregate(value, adv), expected)
    torch_q = dueling_aggregate(torch.tensor(value), torch.tensor(adv))
    np.testing.assert_allclose(torch_q.numpy(), expected)


def test_forward_is_the_aggregate_of_the_streams():
    model = scaled_model()
    maps, vector = random_inputs(3)
    with torch.no_grad():
        v, a = model.streams(torch.from_numpy(maps), torch.from_numpy(vector))
        q = model(torch.from_numpy(maps), torch.from_numpy(vector))
    assert v.shape == (3, 1) and a.shape == (3, 28)
    torch.testing.assert_close(q, v + a - a.mean(dim=1, keepdim=True))


def test_torch_and_numpy_agree():
    model = scaled_model()
    maps, vector = random_inputs(4)
    with torch.no_grad():
        q_torch = model(torch.from_numpy(maps), torch.from_numpy(vector)).numpy()
    q_numpy = NumpyQNetwork.from_state_dict(model.state_dict()).q_values(maps, vector)
    assert q_numpy.shape == (4, 28) and q_numpy.dtype == np.float32
    assert np.abs(q_torch).max() > 0.1  # not a vacuous comparison
    assert np.abs(q_torch - q_numpy).max() < 1e-4


# --------------------------------------------------------------------------- checkpoints


def _save(path, model=None, dtype="float32", obs_cfg=None, actions=None, metadata=None):
    save_checkpoint(
        path,
        model if model is not None else scaled_model(),
        obs_cfg or ObservationConfig(),
        actions or ActionTable(),
        metadata if metadata is not None else {"command": "train --seed 3", "steps": 1000},
        dtype=dtype,
    )


def test_checkpoint_round_trip_float32(tmp_path):
    path = tmp_path / "model.pt"
    model = scaled_model()
    obs_cfg = ObservationConfig(lookahead=2.5)
    _save(path, model, obs_cfg=obs_cfg)
    assert os.listdir(tmp_path) == ["model.pt"]  # no temp file left behind
    loaded, cfg, actions, meta = load_checkpoint(path)
    assert cfg == obs_cfg and actions == ActionTable()
    assert meta == {"command": "train --seed 3", "steps": 1000}
    assert not loaded.training
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)


def test_checkpoint_round_trip_float16(tmp_path):
    path32, path16 = tmp_path / "a.pt", tmp_path / "b.pt"
    model = scaled_model()
    _save(path32, model)
    _save(path16, model, dtype="float16")
    assert os.path.getsize(path16) < 0.6 * os.path.getsize(path32)
    loaded, *_ = load_checkpoint(path16)
    for k, v in model.state_dict().items():
        got = loaded.state_dict()[k]
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, v.half().float(), rtol=0, atol=0)
    maps, vector = random_inputs(2)
    with torch.no_grad():
        q32 = model(torch.from_numpy(maps), torch.from_numpy(vector))
        q16 = loaded(torch.from_numpy(maps), torch.from_numpy(vector))
    assert (q32 - q16).abs().max() < 1e-2 * max(1.0, q32.abs().max().item())


def test_checkpoint_with_27_actions_is_refused_by_a_28_action_planner(tmp_path):
    actions = ActionTable(v_values=[0.0, 0.3, 0.6], w_values=[-0.8 + 0.2 * i for i in range(9)])
    assert len(actions) == 27
    model = scaled_model(arch=ArchitectureConfig(n_actions=27))
    _save(tmp_path / "m.pt", model, actions=actions)
    with pytest.raises(
        CheckpointError, match="checkpoint action table has 27 actions, this planner expects 28"
    ):
        load_checkpoint(tmp_path / "m.pt", expect_actions=ActionTable())


def test_checkpoint_with_other_action_values_is_refused(tmp_path):
    actions = ActionTable(v_values=[0.0, 0.1, 0.2, 0.3])
    _save(tmp_path / "m.pt", actions=actions)
    with pytest.raises(CheckpointError, match=r"action table .* differs"):
        load_checkpoint(tmp_path / "m.pt", expect_actions=ActionTable())


def test_checkpoint_observation_size_mismatch(tmp_path):
    # 64 -> 16 -> 8: the same 4096 flatten, so only the config tells the difference
    model = scaled_model(arch=ArchitectureConfig(map_size=64))
    _save(tmp_path / "m.pt", model, obs_cfg=ObservationConfig(size=64))
    load_checkpoint(tmp_path / "m.pt")  # consistent in itself
    with pytest.raises(CheckpointError, match="observation size 64 != 60"):
        load_checkpoint(tmp_path / "m.pt", expect_observation=ObservationConfig())


def test_a_network_with_the_time_since_progress_input_round_trips_on_both_backends(tmp_path):
    obs_cfg = ObservationConfig(progress_horizon=30)
    model = scaled_model(arch=ArchitectureConfig.for_planner(obs_cfg, ActionTable()))
    assert model.arch.vector_dim == 5
    _save(tmp_path / "m.pt", model, obs_cfg=obs_cfg)
    maps, _ = random_inputs(1)
    obs = Observation(maps=maps[0], vector=np.array([1.0, 0.5, 0.2, -0.3, 0.4], np.float32))
    q = {}
    for backend in ("torch", "numpy"):
        policy, loaded_cfg, _, _ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend=backend)
        assert loaded_cfg.progress_horizon == 30
        q[backend] = policy.q_values(obs)
    assert np.abs(q["torch"] - q["numpy"]).max() < 1e-4
    # The input moves the output: the network reads it.
    other = Observation(maps=obs.maps, vector=np.array([1.0, 0.5, 0.2, -0.3, 1.0], np.float32))
    assert not np.allclose(policy.q_values(other), q["numpy"])
    # A 4-input network cannot be saved or loaded with a 5-value observation, nor back.
    with pytest.raises(CheckpointError, match=r"observation vector of 5 values \(progress_horizon"):
        _save(tmp_path / "bad.pt", obs_cfg=obs_cfg)
    with pytest.raises(CheckpointError, match="observation vector of 4 values"):
        _save(tmp_path / "bad.pt", model, obs_cfg=ObservationConfig())
    with pytest.raises(CheckpointError, match="progress_horizon"):
        load_checkpoint(tmp_path / "m.pt", expect_observation=ObservationConfig())


def test_save_refuses_an_inconsistent_config(tmp_path):
    with pytest.raises(CheckpointError, match="observation size 64 != network input size 60"):
        _save(tmp_path / "m.pt", obs_cfg=ObservationConfig(size=64))
    with pytest.raises(CheckpointError, match="metadata must be JSON"):
        _save(tmp_path / "m.pt", metadata={"when": object()})
    assert os.listdir(tmp_path) == []


def _rewrite(path, edit):
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda p: p["architecture"].__setitem__("name", "resnet18"),
            "unknown architecture 'resnet18'",
        ),
        (lambda p: p.__setitem__("format_version", 99), "format version 99 is not supported"),
        (lambda p: p.__setitem__("format", "something else"), "not a checkpoint"),
        (lambda p: p["state_dict"].pop("fc2.bias"), "weights lack fc2.bias"),
        (
            lambda p: p["state_dict"].__setitem__("fc2.bias", torch.zeros(7)),
            r"fc2.bias has shape \(7,\), expected \(512,\)",
        ),
        (
            lambda p: p["state_dict"].__setitem__("value.bias", torch.tensor([float("nan")])),
            "value.bias holds NaN",
        ),
        (lambda p: p["observation"].__setitem__("colour", 1), r"observation\.colour: unknown key"),
        (
            lambda p: p["architecture"]["hparams"].__setitem__("n_actions", 5),
            "has 28 actions, the network outputs 5",
        ),
        (lambda p: p.__setitem__("dtype", "int8"), "dtype 'int8'"),
    ],
)
def test_checkpoint_mismatches_are_named(tmp_path, edit, match):
    path = tmp_path / "m.pt"
    _save(path)
    _rewrite(path, edit)
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(path)


def test_corrupt_files(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(CheckpointError, match="not a checkpoint / is corrupt"):
        load_checkpoint(junk)
    good = tmp_path / "good.pt"
    _save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: os.path.getsize(good) // 2])
    with pytest.raises(CheckpointError, match="not a checkpoint / is corrupt"):
        load_checkpoint(truncated)
    other = tmp_path / "list.pt"
    torch.save([1, 2, 3], other)
    with pytest.raises(CheckpointError, match="not a checkpoint / is corrupt: holds a list"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_atomic_write_keeps_the_old_file_when_saving_fails(tmp_path, monkeypatch):
    path = tmp_path / "m.pt"
    _save(path, metadata={"steps": 1})

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        _save(path, metadata={"steps": 2})
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["m.pt"]
    assert load_checkpoint(path)[3] == {"steps": 1}


def test_npz_export_loads_without_torch(tmp_path):
    model = scaled_model()
    _save(tmp_path / "m.pt", model, dtype="float16")
    export_npz(tmp_path / "m.pt", tmp_path / "m.npz")
    assert sorted(os.listdir(tmp_path)) == ["m.npz", "m.pt"]
    maps, vector = random_inputs(2)
    np.save(tmp_path / "maps.npy", maps)
    np.save(tmp_path / "vector.npy", vector)
    loaded, *_ = load_checkpoint(tmp_path / "m.pt")
    with torch.no_grad():
        expected = loaded(torch.from_numpy(maps), torch.from_numpy(vector)).numpy()
    script = textwrap.dedent(
        f"""
        import sys, json
        sys.modules["torch"] = None  # any 'import torch' now fails
        import numpy as np
        from drl_local_planner.checkpoint import load_checkpoint, CheckpointError
        from drl_local_planner.q_policy import QPolicy
        net, cfg, actions, meta = load_checkpoint({str(tmp_path / "m.npz")!r}, backend="numpy")
        maps = np.load({str(tmp_path / "maps.npy")!r})
        q = net.q_values(maps, np.load({str(tmp_path / "vector.npy")!r}))
        np.save({str(tmp_path / "q.npy")!r}, q)
        try:
            load_checkpoint({str(tmp_path / "m.pt")!r}, backend="numpy")
        except CheckpointError as exc:
            print("PT-REFUSED", exc)
        print(json.dumps(meta), len(actions), cfg.size)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0, out.stderr
    assert "PT-REFUSED" in out.stdout and "torch is not installed" in out.stdout
    assert json.dumps({"command": "train --seed 3", "steps": 1000}) in out.stdout
    q = np.load(tmp_path / "q.npy")
    assert np.abs(q - expected).max() < 1e-4


def test_npz_corrupt(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, something=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a checkpoint / is corrupt"):
        load_checkpoint(path, backend="numpy")


# --------------------------------------------------------------------------- policy


def test_policy_backends_agree_and_decide_argmax(tmp_path):
    model = scaled_model()
    _save(tmp_path / "m.pt", model)
    maps, vector = random_inputs(1)
    obs = Observation(maps=maps[0], vector=vector[0])
    torch_policy, *_ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend="torch", num_threads=2)
    numpy_policy, *_ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend="numpy")
    assert torch.get_num_threads() == 2
    q_t, q_n = torch_policy.q_values(obs), numpy_policy.q_values(obs)
    assert q_t.shape == (28,) and q_n.shape == (28,)
    assert np.abs(q_t - q_n).max() < 1e-4
    assert torch_policy.decide(obs) == numpy_policy.decide(obs) == int(np.argmax(q_t))
    assert isinstance(torch_policy.decide(obs), int)


def test_policy_decides_a_forced_action():
    model = DuelingQNetwork()
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.advantage.bias[17] = 5.0
    obs = Observation(maps=np.zeros((3, 60, 60), np.float32), vector=np.zeros(4, np.float32))
    for backend in ("torch", "numpy"):
        assert QPolicy(model, backend=backend).decide(obs) == 17


def test_loaded_torch_policy_runs_a_frozen_trace_with_the_modules_q_values(tmp_path):
    _save(tmp_path / "m.pt", scaled_model(seed=4))
    policy, *_ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend="torch", num_threads=1)
    assert policy.optimized
    eager = QPolicy(policy.model, backend="torch")
    assert not eager.optimized
    maps, vector = random_inputs(20, seed=9)
    for k in range(20):
        obs = Observation(maps=maps[k], vector=vector[k])
        q_frozen, q_eager = policy.q_values(obs), eager.q_values(obs)
        assert q_frozen.dtype == np.float32 and q_frozen.shape == (28,)
        assert np.abs(q_frozen - q_eager).max() < 1e-5
        assert policy.decide(obs) == eager.decide(obs)


def test_frozen_trace_is_used_only_for_the_shape_it_was_traced_for():
    model = scaled_model()
    policy = QPolicy(model, backend="torch", optimize=True)
    frozen, calls = policy._frozen, []

    def spy(maps, vector):
        calls.append(tuple(maps.shape))
        return frozen(maps, vector)

    policy._frozen = spy
    # The module also takes 64 x 64 maps (the same 8 x 8 after conv2); the 60 x 60 trace
    # has the padding of 60 x 60 baked in, so such an input must go to the module.
    maps, vector = random_inputs(1, size=64)
    with torch.no_grad():
        expected = model(torch.from_numpy(maps), torch.from_numpy(vector))[0].numpy()
    got = policy.q_values(Observation(maps=maps[0], vector=vector[0]))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    assert calls == []
    maps, vector = random_inputs(1)
    policy.q_values(Observation(maps=maps[0], vector=vector[0]))
    assert calls == [(1, 3, 60, 60)]


def test_a_trace_that_disagrees_with_the_module_is_not_used(monkeypatch):
    real_freeze = torch.jit.freeze

    def skewed_freeze(module, *args, **kwargs):
        frozen = real_freeze(module, *args, **kwargs)
        return lambda maps, vector: frozen(maps, vector) + 1e-4  # > the 1e-5 tolerance

    monkeypatch.setattr(torch.jit, "freeze", skewed_freeze)
    policy = QPolicy(scaled_model(), backend="torch", optimize=True)
    assert not policy.optimized
    monkeypatch.setattr(torch.jit, "freeze", real_freeze)
    assert QPolicy(scaled_model(), backend="torch", optimize=True).optimized


def _openblas_thread_count():
    import ctypes

    with open("/proc/self/maps") as maps:
        paths = {line.split()[-1] for line in maps if "openblas" in line}
    for path in sorted(paths):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads"):
            getter = getattr(lib, name, None)
            if getter is not None:
                return getter()
    return None


def test_numpy_policy_sets_the_blas_thread_count():
    model = scaled_model()
    if _openblas_thread_count() is None:
        pytest.skip("numpy is not linked against OpenBLAS here")
    q_policy.set_blas_threads(2)
    QPolicy(model, backend="numpy")  # no num_threads: left as it is
    assert _openblas_thread_count() == min(2, os.cpu_count() or 1)
    QPolicy(model, backend="numpy", num_threads=1)
    assert _openblas_thread_count() == 1


def test_the_numpy_path_imports_without_torch():
    # What a robot without torch runs: planner_node's imports and the numpy backend.
    script = textwrap.dedent(
        """
        import sys
        sys.modules["torch"] = None  # any 'import torch' now fails
        import drl_local_planner.architecture as a
        import drl_local_planner.checkpoint
        import drl_local_planner.numpy_qnetwork
        import drl_local_planner.q_policy
        import drl_local_planner.planner_node  # the node a robot runs, all its imports
        assert a.parameter_count() == 2562237
        try:
            import drl_local_planner.qnetwork
        except ImportError as exc:
            print("TORCH-ONLY", exc)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0, out.stderr
    assert "TORCH-ONLY drl_local_planner.qnetwork is the torch network" in out.stdout
    assert "backend 'numpy'" in out.stdout


def test_older_imports_from_qnetwork_still_work():
    # Code written before the split (trainer, tools) imports these from qnetwork.
    assert qnetwork.QPolicy is QPolicy and qnetwork.save_checkpoint is save_checkpoint
    assert qnetwork.CheckpointError is CheckpointError
    assert qnetwork.ArchitectureConfig is ArchitectureConfig
    assert qnetwork.NumpyQNetwork is NumpyQNetwork


def test_direct_architecture_with_a_bad_size_is_refused():
    with pytest.raises(ArchitectureError, match="architecture hidden must be a positive integer"):
        ArchitectureConfig(hidden=0)


@pytest.mark.parametrize("path", SHIPPED_MODELS, ids=os.path.basename)
def test_shipped_checkpoints_load_on_both_backends(path):
    model, obs_cfg, actions, metadata = load_checkpoint(
        path, expect_observation=ObservationConfig(), expect_actions=ActionTable()
    )
    assert isinstance(model, DuelingQNetwork) and len(actions) == 28
    assert obs_cfg == ObservationConfig()
    assert isinstance(metadata.get("trained"), bool)
    numpy_model, *_ = load_checkpoint(path, backend="numpy")
    maps, vector = random_inputs(2)
    with torch.no_grad():
        expected = model(torch.from_numpy(maps), torch.from_numpy(vector)).numpy()
    assert np.abs(numpy_model.q_values(maps, vector) - expected).max() < 1e-3


def test_bf16_policy_runs_a_bfloat16_copy_and_leaves_the_model_alone(tmp_path):
    _save(tmp_path / "m.pt", scaled_model(seed=4))
    fp32, *_ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend="torch", num_threads=1)
    bf16, *_ = QPolicy.from_checkpoint(tmp_path / "m.pt", backend="torch", num_threads=1, bf16=True)
    assert bf16.optimized and bf16.bf16 and not fp32.bf16
    assert bf16.model.fc1.weight.dtype == torch.float32  # the copy is bf16, not the model
    maps, vector = random_inputs(20, seed=9)
    same = 0
    for k in range(20):
        obs = Observation(maps=maps[k], vector=vector[k])
        q16, q32 = bf16.q_values(obs), fp32.q_values(obs)
        assert q16.dtype == np.float32 and q16.shape == (28,)
        assert np.abs(q16 - q32).max() < 0.05 * np.abs(q32).max()
        same += bf16.decide(obs) == fp32.decide(obs)
    assert same >= 10  # near ties may go the other way; that is why it is opt-in
    with pytest.raises(ValueError, match="bf16 needs the torch backend"):
        QPolicy(scaled_model(), backend="numpy", bf16=True)
