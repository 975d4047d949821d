"""The paper's dueling Q-network, its checkpoint file, and a numpy-only twin for robots.

Architecture (Chen et al., Fig. 2 and "Network Architecture"; DESIGN.md section 5)::

    maps (B, 3, 60, 60) -> conv 8x8/4, 32 -> ReLU             -> (B, 32, 15, 15)
                        -> conv 4x4/2, 64 -> ReLU             -> (B, 64, 8, 8)
                        -> conv 3x3/1, 64 -> ReLU             -> (B, 64, 8, 8)
    vector (B, 4)       -> FC 64 -> ReLU -> tiled over 8x8, added pointwise
                        -> 3 x (conv 3x3/1, 64 -> ReLU)       -> (B, 64, 8, 8)
                        -> flatten 4096 -> FC 512 -> ReLU -> FC 512 -> ReLU
                        -> value FC 1, advantage FC 28        (linear)
                        -> Q = V + A - mean(A)                 (B, 28)

Every convolution uses TensorFlow's 'same' padding (``out = ceil(in / stride)``, the odd
pixel padded after), which is what makes the flatten 8 x 8 x 64 = 4096 the paper states.

Reading of the dueling head: the text says "three fully connected layers with 512, 512
units" and the figure draws two FC 512 layers with ReLU followed by a block labelled
"dueling" whose outputs are 1 (value) and 28 (advantage), combined into 28. We read it as
two shared hidden layers of 512 and then two *linear* streams straight from the second
512 layer (no hidden layer per stream). This gives 2,562,237 parameters, the 2.56 M of
DESIGN.md section 7.

Backends: torch (training, and robots that have it) and :class:`NumpyQNetwork` (numpy only,
im2col convolutions). This module imports torch lazily: ``import drl_local_planner.qnetwork``
works on a robot without torch; :class:`DuelingQNetwork` (a ``torch.nn.Module``) is created
on first access.

Checkpoints: :func:`save_checkpoint` writes one ``torch.save`` file (a dict of plain types
plus the state dict); :func:`export_npz` turns it into an ``.npz`` that
:func:`load_checkpoint` reads without torch. Both are written atomically (a temp file in the
same folder, then ``os.replace``). :func:`load_checkpoint` tells the formats apart by content.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import warnings
import zipfile
from dataclasses import dataclass, fields
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np

from drl_local_planner.actions import ActionTable, ActionTableError
from drl_local_planner.observation import Observation, ObservationConfig, ObservationError

__all__ = [
    "ARCHITECTURE_NAME",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "ArchitectureConfig",
    "CheckpointError",
    "DuelingQNetwork",  # noqa: F822 (created lazily by the module __getattr__)
    "NumpyQNetwork",
    "QPolicy",
    "conv_output_size",
    "dueling_aggregate",
    "export_npz",
    "load_checkpoint",
    "parameter_count",
    "same_padding",
    "save_checkpoint",
    "set_blas_threads",
]

ARCHITECTURE_NAME = "chen2020_dueling_dqn"
CHECKPOINT_FORMAT = "drl_local_planner.checkpoint"
CHECKPOINT_VERSION = 1
_NPZ_HEADER = "__checkpoint__"
_NPZ_PARAM = "param/"


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, or does not fit this planner."""


# --------------------------------------------------------------------------- pure helpers


def conv_output_size(in_size: int, stride: int) -> int:
    """Output side of a TF 'same' convolution: ``ceil(in / stride)``."""
    return -(-int(in_size) // int(stride))


def same_padding(in_size: int, kernel: int, stride: int) -> Tuple[int, int]:
    """(before, after) padding of TF 'same': the odd pixel goes after."""
    out = conv_output_size(in_size, stride)
    total = max((out - 1) * stride + kernel - in_size, 0)
    return total // 2, total - total // 2


def dueling_aggregate(value: Any, advantage: Any) -> Any:
    """Q = V + A - mean(A) over the last axis (Wang et al. 2016, eq. 9).

    ``value`` (..., 1), ``advantage`` (..., n); numpy arrays or torch tensors.
    """
    if isinstance(advantage, np.ndarray) or isinstance(value, np.ndarray):
        adv = np.asarray(advantage)
        return np.asarray(value) + adv - adv.mean(axis=-1, keepdims=True)
    return value + advantage - advantage.mean(dim=-1, keepdim=True)


@dataclass(frozen=True)
class ArchitectureConfig:
    """Hyper-parameters of :class:`DuelingQNetwork`; the defaults are the paper's."""

    in_channels: int = 3
    """Stacked maps (= ObservationConfig.history)."""
    map_size: int = 60
    """Side of the input maps (= ObservationConfig.size)."""
    vector_dim: int = 4
    """Goal x, goal y, v, w."""
    n_actions: int = 28
    hidden: int = 512

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise CheckpointError(
                    f"architecture {f.name} must be a positive integer, got {v!r}"
                )
            object.__setattr__(self, f.name, int(v))

    @property
    def conv_sizes(self) -> List[int]:
        """Spatial side after conv1, conv2 (and all later convs)."""
        s1 = conv_output_size(self.map_size, 4)
        return [s1, conv_output_size(s1, 2)]

    @property
    def flat_size(self) -> int:
        side = self.conv_sizes[-1]
        return 64 * side * side

    def to_dict(self) -> Dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ArchitectureConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise CheckpointError(f"unknown architecture hyper-parameter(s): {', '.join(unknown)}")
        return cls(**dict(data))

    @classmethod
    def for_planner(cls, obs_cfg: ObservationConfig, actions: ActionTable) -> ArchitectureConfig:
        return cls(in_channels=obs_cfg.history, map_size=obs_cfg.size, n_actions=len(actions))


# Layer names, kernel, stride: shared by the torch module and the numpy twin.
_CONVS: List[Tuple[str, int, int]] = [
    ("conv1", 8, 4),
    ("conv2", 4, 2),
    ("conv3", 3, 1),
    ("conv4", 3, 1),
    ("conv5", 3, 1),
    ("conv6", 3, 1),
]


def expected_shapes(arch: ArchitectureConfig) -> Dict[str, Tuple[int, ...]]:
    """Parameter name -> shape, in the torch state-dict layout."""
    shapes: Dict[str, Tuple[int, ...]] = {}
    in_ch = arch.in_channels
    for (name, k, _), out_ch in zip(_CONVS, [32, 64, 64, 64, 64, 64]):
        shapes[f"{name}.weight"] = (out_ch, in_ch, k, k)
        shapes[f"{name}.bias"] = (out_ch,)
        in_ch = out_ch
    for name, n_in, n_out in [
        ("vector_fc", arch.vector_dim, 64),
        ("fc1", arch.flat_size, arch.hidden),
        ("fc2", arch.hidden, arch.hidden),
        ("value", arch.hidden, 1),
        ("advantage", arch.hidden, arch.n_actions),
    ]:
        shapes[f"{name}.weight"] = (n_out, n_in)
        shapes[f"{name}.bias"] = (n_out,)
    return shapes


def parameter_count(arch: Optional[ArchitectureConfig] = None) -> int:
    """Number of trainable parameters (2,562,237 for the paper's network)."""
    return int(sum(math.prod(s) for s in expected_shapes(arch or ArchitectureConfig()).values()))


# --------------------------------------------------------------------------- torch backend

_TORCH_CLASSES: Dict[str, Any] = {}


def _torch() -> Any:
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - exercised on torch-less robots
        raise ImportError(
            "torch is not installed: use backend='numpy' with an .npz export "
            "(drl_local_planner.qnetwork.export_npz)"
        ) from exc
    return torch


def _define_torch_classes() -> Dict[str, Any]:
    if _TORCH_CLASSES:
        return _TORCH_CLASSES
    torch = _torch()
    nn = torch.nn
    functional = torch.nn.functional

    class Conv2dSame(nn.Conv2d):
        """nn.Conv2d with TensorFlow 'same' padding (asymmetric, computed per input)."""

        def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int) -> None:
            super().__init__(in_ch, out_ch, kernel, stride=stride, padding=0)

        def forward(self, x: Any) -> Any:
            k = self.kernel_size[0]
            s = self.stride[0]
            top, bottom = same_padding(x.shape[-2], k, s)
            left, right = same_padding(x.shape[-1], k, s)
            return super().forward(functional.pad(x, (left, right, top, bottom)))

    class DuelingQNetwork(nn.Module):
        """The paper's network; ``forward(maps (B, C, S, S), vector (B, 4)) -> Q (B, n)``."""

        def __init__(self, arch: Optional[ArchitectureConfig] = None) -> None:
            super().__init__()
            self.arch = arch or ArchitectureConfig()
            a = self.arch
            in_ch = a.in_channels
            for (name, k, s), out_ch in zip(_CONVS, [32, 64, 64, 64, 64, 64]):
                setattr(self, name, Conv2dSame(in_ch, out_ch, k, s))
                in_ch = out_ch
            self.vector_fc = nn.Linear(a.vector_dim, 64)
            self.fc1 = nn.Linear(a.flat_size, a.hidden)
            self.fc2 = nn.Linear(a.hidden, a.hidden)
            self.value = nn.Linear(a.hidden, 1)
            self.advantage = nn.Linear(a.hidden, a.n_actions)

        def streams(self, maps: Any, vector: Any) -> Tuple[Any, Any]:
            """(value (B, 1), advantage (B, n)) before aggregation."""
            relu = functional.relu
            x = relu(self.conv1(maps))
            x = relu(self.conv2(x))
            x = relu(self.conv3(x))
            g = relu(self.vector_fc(vector))
            x = x + g[:, :, None, None]  # tiled over the spatial dimensions
            x = relu(self.conv4(x))
            x = relu(self.conv5(x))
            x = relu(self.conv6(x))
            x = torch.flatten(x, 1)
            x = relu(self.fc1(x))
            x = relu(self.fc2(x))
            return self.value(x), self.advantage(x)

        def forward(self, maps: Any, vector: Any) -> Any:
            value, advantage = self.streams(maps, vector)
            return dueling_aggregate(value, advantage)

    _TORCH_CLASSES["Conv2dSame"] = Conv2dSame
    _TORCH_CLASSES["DuelingQNetwork"] = DuelingQNetwork
    return _TORCH_CLASSES


def __getattr__(name: str) -> Any:
    # PEP 562: the torch classes exist only once someone asks for them.
    if name in ("DuelingQNetwork", "Conv2dSame"):
        return _define_torch_classes()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _is_torch_model(model: Any) -> bool:
    return bool(_TORCH_CLASSES) and isinstance(model, _TORCH_CLASSES["DuelingQNetwork"])


# --------------------------------------------------------------------------- numpy backend


def _conv2d_same(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int) -> np.ndarray:
    """(B, C, H, W) * (O, C, k, k) -> (B, O, H', W') with TF 'same' padding (im2col + matmul)."""
    k = w.shape[-1]
    top, bottom = same_padding(x.shape[-2], k, stride)
    left, right = same_padding(x.shape[-1], k, stride)
    xp = np.pad(x, ((0, 0), (0, 0), (top, bottom), (left, right)))
    win = np.lib.stride_tricks.sliding_window_view(xp, (k, k), axis=(2, 3))
    win = win[:, :, ::stride, ::stride]  # (B, C, H', W', k, k)
    bsz, c, ho, wo = win.shape[:4]
    cols = win.transpose(0, 2, 3, 1, 4, 5).reshape(bsz * ho * wo, c * k * k)
    out = cols @ w.reshape(w.shape[0], -1).T + b
    return out.reshape(bsz, ho, wo, w.shape[0]).transpose(0, 3, 1, 2)


# Thread-count setters of the OpenBLAS builds numpy links: the scipy-openblas of the numpy
# wheels (64-bit integer interface or not) and a system libopenblas (Debian's python3-numpy).
_BLAS_THREAD_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


def set_blas_threads(num_threads: int) -> int:
    """Set the thread count of every OpenBLAS loaded in this process; how many were set.

    numpy has no API for it, and the OPENBLAS_NUM_THREADS variable only counts before numpy is
    imported. Finds the libraries in /proc/self/maps (Linux); elsewhere, or with another BLAS,
    nothing is changed and 0 is returned.
    """
    import ctypes

    try:
        with open("/proc/self/maps") as maps:
            paths = sorted(
                {
                    line.split(None, 5)[5].strip()
                    for line in maps
                    if "openblas" in line.lower() and len(line.split(None, 5)) == 6
                }
            )
    except OSError:
        return 0
    count = 0
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_THREAD_SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter.argtypes = [ctypes.c_int]
                setter.restype = None
                setter(int(num_threads))
                count += 1
                break
    return count


class NumpyQNetwork:
    """Same forward pass as :class:`DuelingQNetwork`, numpy only (float32)."""

    def __init__(self, params: Mapping[str, np.ndarray], arch: ArchitectureConfig) -> None:
        self.arch = arch
        _check_params({k: np.shape(v) for k, v in params.items()}, arch)
        self.params: Dict[str, np.ndarray] = {
            k: np.ascontiguousarray(np.asarray(v, dtype=np.float32)) for k, v in params.items()
        }

    @classmethod
    def from_state_dict(
        cls, state_dict: Mapping[str, Any], arch: Optional[ArchitectureConfig] = None
    ) -> NumpyQNetwork:
        """From a torch state dict (tensors) or a dict of numpy arrays."""
        params = {}
        for k, v in state_dict.items():
            if hasattr(v, "detach"):
                v = v.detach().cpu().float().numpy()
            params[k] = np.asarray(v, dtype=np.float32)
        return cls(params, arch or ArchitectureConfig())

    def streams(self, maps: np.ndarray, vector: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        p = self.params
        x = np.asarray(maps, dtype=np.float32)
        v = np.asarray(vector, dtype=np.float32)
        if x.ndim == 3:
            x = x[None]
        if v.ndim == 1:
            v = v[None]
        for name, _, stride in _CONVS[:3]:
            x = np.maximum(_conv2d_same(x, p[f"{name}.weight"], p[f"{name}.bias"], stride), 0.0)
        g = np.maximum(v @ p["vector_fc.weight"].T + p["vector_fc.bias"], 0.0)
        x = x + g[:, :, None, None]
        for name, _, stride in _CONVS[3:]:
            x = np.maximum(_conv2d_same(x, p[f"{name}.weight"], p[f"{name}.bias"], stride), 0.0)
        x = x.reshape(x.shape[0], -1)
        x = np.maximum(x @ p["fc1.weight"].T + p["fc1.bias"], 0.0)
        x = np.maximum(x @ p["fc2.weight"].T + p["fc2.bias"], 0.0)
        value = x @ p["value.weight"].T + p["value.bias"]
        advantage = x @ p["advantage.weight"].T + p["advantage.bias"]
        return value, advantage

    def q_values(self, maps: np.ndarray, vector: np.ndarray) -> np.ndarray:
        """(B, n_actions) float32; unbatched (C, S, S) + (4,) inputs give (1, n_actions)."""
        value, advantage = self.streams(maps, vector)
        return dueling_aggregate(value, advantage).astype(np.float32)

    __call__ = q_values

    def state_dict(self) -> Dict[str, np.ndarray]:
        return dict(self.params)


# --------------------------------------------------------------------------- checkpoints


def _check_params(shapes: Mapping[str, Tuple[int, ...]], arch: ArchitectureConfig) -> None:
    expected = expected_shapes(arch)
    missing = sorted(set(expected) - set(shapes))
    if missing:
        raise CheckpointError(f"checkpoint weights lack {', '.join(missing)}")
    extra = sorted(set(shapes) - set(expected))
    if extra:
        raise CheckpointError(f"checkpoint weights have unexpected {', '.join(extra)}")
    for name, shape in expected.items():
        got = tuple(int(s) for s in shapes[name])
        if got != shape:
            raise CheckpointError(f"checkpoint weight {name} has shape {got}, expected {shape}")


def _atomic_write(path: Union[str, os.PathLike], write: Callable[[Any], None]) -> None:
    """Write through ``write(fileobj)`` to a temp file next to ``path``, then rename it."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _plain_metadata(metadata: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    data = dict(metadata or {})
    try:
        # JSON-able keeps the file loadable with weights_only=True and exportable to npz
        return json.loads(json.dumps(data, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"metadata must be JSON-serialisable: {exc}") from None


def save_checkpoint(
    path: Union[str, os.PathLike],
    model: Any,
    obs_cfg: ObservationConfig,
    action_table: ActionTable,
    metadata: Optional[Mapping[str, Any]] = None,
    dtype: str = "float32",
) -> None:
    """Write ``model`` (torch or numpy backend) and everything needed to use it, atomically.

    ``metadata``: JSON-able facts worth keeping (training command, steps, seed, ...).
    ``dtype``: "float32", or "float16" to halve the file (weights come back as float32).
    """
    torch = _torch()
    if dtype not in ("float32", "float16"):
        raise CheckpointError(f"dtype must be 'float32' or 'float16', got {dtype!r}")
    arch = getattr(model, "arch", None)
    if not isinstance(arch, ArchitectureConfig):
        raise CheckpointError("model has no ArchitectureConfig (.arch); is it a DuelingQNetwork?")
    _check_consistent(arch, obs_cfg, action_table)
    tdtype = torch.float16 if dtype == "float16" else torch.float32
    state = {}
    for k, v in model.state_dict().items():
        t = v.detach() if hasattr(v, "detach") else torch.from_numpy(np.asarray(v))
        state[k] = t.to(device="cpu", dtype=tdtype).clone()
    _check_params({k: tuple(v.shape) for k, v in state.items()}, arch)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "architecture": {"name": ARCHITECTURE_NAME, "hparams": arch.to_dict()},
        "observation": obs_cfg.to_dict(),
        "action_table": action_table.to_dict(),
        "metadata": _plain_metadata(metadata),
        "dtype": dtype,
        "state_dict": state,
    }
    _atomic_write(path, lambda f: torch.save(payload, f))


def _check_consistent(
    arch: ArchitectureConfig, obs_cfg: ObservationConfig, actions: ActionTable
) -> None:
    if len(actions) != arch.n_actions:
        raise CheckpointError(
            f"action table has {len(actions)} actions, the network outputs {arch.n_actions}"
        )
    if obs_cfg.size != arch.map_size:
        raise CheckpointError(
            f"observation size {obs_cfg.size} != network input size {arch.map_size}"
        )
    if obs_cfg.history != arch.in_channels:
        raise CheckpointError(
            f"observation history {obs_cfg.history} != network input channels {arch.in_channels}"
        )


def _read_payload(path: str) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """(header dict, weights as float32 numpy) from a .pt or .npz checkpoint."""
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    names: List[str] = []
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError) as exc:
            raise CheckpointError(f"file is not a checkpoint / is corrupt: {exc}") from None
    if names and all(n.endswith(".npy") for n in names):
        return _read_npz(path)
    return _read_torch(path)


def _read_npz(path: str) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if _NPZ_HEADER not in z.files:
                raise CheckpointError(f"file is not a checkpoint / is corrupt: no {_NPZ_HEADER}")
            header = json.loads(str(z[_NPZ_HEADER][()]))
            weights = {
                k[len(_NPZ_PARAM) :]: np.asarray(z[k]) for k in z.files if k.startswith(_NPZ_PARAM)
            }
    except CheckpointError:
        raise
    except Exception as exc:  # zip, npy and json errors all mean a broken file
        raise CheckpointError(f"file is not a checkpoint / is corrupt: {exc}") from None
    if not isinstance(header, dict):
        raise CheckpointError("file is not a checkpoint / is corrupt: header is not a mapping")
    return header, weights


def _read_torch(path: str) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    try:
        torch = _torch()
    except ImportError as exc:
        raise CheckpointError(
            f"{path} is a torch checkpoint and torch is not installed: export it with "
            "export_npz on a machine that has torch"
        ) from exc
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a broken file
        raise CheckpointError(f"file is not a checkpoint / is corrupt: {exc}") from None
    if not isinstance(payload, dict):
        raise CheckpointError(
            f"file is not a checkpoint / is corrupt: holds a {type(payload).__name__}"
        )
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(hasattr(v, "numpy") for v in state.values()):
        raise CheckpointError("file is not a checkpoint / is corrupt: no state_dict of tensors")
    header = {k: v for k, v in payload.items() if k != "state_dict"}
    weights = {k: v.detach().cpu().numpy() for k, v in state.items()}
    return header, weights


def _parse_header(
    header: Dict[str, Any], weights: Dict[str, np.ndarray]
) -> Tuple[ArchitectureConfig, ObservationConfig, ActionTable, Dict[str, Any]]:
    if header.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"file is not a checkpoint / is corrupt: format {header.get('format')!r}"
        )
    version = header.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint format version {version!r} is not supported (this code reads "
            f"{CHECKPOINT_VERSION})"
        )
    arch_entry = header.get("architecture")
    if not isinstance(arch_entry, dict):
        raise CheckpointError("checkpoint has no architecture entry")
    name = arch_entry.get("name")
    if name != ARCHITECTURE_NAME:
        raise CheckpointError(
            f"unknown architecture {name!r} (this planner runs {ARCHITECTURE_NAME})"
        )
    try:
        arch = ArchitectureConfig.from_dict(arch_entry.get("hparams") or {})
        obs_cfg = ObservationConfig.from_dict(header.get("observation") or {})
        actions = ActionTable.from_dict(header.get("action_table") or {})
    except (TypeError, ObservationError, ActionTableError) as exc:
        raise CheckpointError(f"checkpoint configuration is invalid: {exc}") from None
    _check_consistent(arch, obs_cfg, actions)
    dtype = header.get("dtype")
    if dtype not in ("float32", "float16"):
        raise CheckpointError(f"checkpoint dtype {dtype!r} is not float32 or float16")
    _check_params({k: v.shape for k, v in weights.items()}, arch)
    for k, v in weights.items():
        if v.dtype != np.dtype(dtype):
            raise CheckpointError(f"checkpoint weight {k} is {v.dtype}, header says {dtype}")
        if not np.all(np.isfinite(v)):
            raise CheckpointError(f"checkpoint weight {k} holds NaN or Inf")
    metadata = header.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise CheckpointError("checkpoint metadata is not a mapping")
    return arch, obs_cfg, actions, metadata


def load_checkpoint(
    path: Union[str, os.PathLike],
    backend: str = "torch",
    expect_observation: Optional[ObservationConfig] = None,
    expect_actions: Optional[ActionTable] = None,
) -> Tuple[Any, ObservationConfig, ActionTable, Dict[str, Any]]:
    """Read and check a checkpoint (.pt from :func:`save_checkpoint` or .npz export).

    Returns ``(model, obs_cfg, action_table, metadata)``; ``model`` is a
    :class:`DuelingQNetwork` in eval mode (``backend="torch"``) or a :class:`NumpyQNetwork`
    (``backend="numpy"``, which needs torch only for a .pt file). Weights are float32 whatever
    the stored dtype. ``expect_*`` are what the caller's planner is configured with; a
    difference raises :class:`CheckpointError` naming it.
    """
    if backend not in ("torch", "numpy"):
        raise CheckpointError(f"backend must be 'torch' or 'numpy', got {backend!r}")
    header, weights = _read_payload(os.fspath(path))
    arch, obs_cfg, actions, metadata = _parse_header(header, weights)
    if expect_actions is not None:
        if len(expect_actions) != len(actions):
            raise CheckpointError(
                f"checkpoint action table has {len(actions)} actions, this planner expects "
                f"{len(expect_actions)}"
            )
        if not np.allclose(expect_actions.as_array(), actions.as_array()):
            raise CheckpointError(
                f"checkpoint action table {actions.to_dict()} differs from this planner's "
                f"{expect_actions.to_dict()}"
            )
    if expect_observation is not None:
        mine = expect_observation.to_dict()
        theirs = obs_cfg.to_dict()
        for key in mine:
            if mine[key] != theirs[key]:
                raise CheckpointError(
                    f"observation {key} {theirs[key]} != {mine[key]} (checkpoint vs this planner)"
                )
    weights32 = {k: v.astype(np.float32) for k, v in weights.items()}
    if backend == "numpy":
        return NumpyQNetwork(weights32, arch), obs_cfg, actions, metadata
    torch = _torch()
    model = _define_torch_classes()["DuelingQNetwork"](arch)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights32.items()}, strict=True)
    model.eval()
    return model, obs_cfg, actions, metadata


def export_npz(checkpoint_path: Union[str, os.PathLike], npz_path: Union[str, os.PathLike]) -> None:
    """Convert a checkpoint to an ``.npz`` that :func:`load_checkpoint` reads without torch.

    Same content (header as JSON, weights in the stored dtype), written atomically.
    """
    header, weights = _read_payload(os.fspath(checkpoint_path))
    _parse_header(header, weights)
    arrays: Dict[str, np.ndarray] = {_NPZ_HEADER: np.array(json.dumps(header, allow_nan=False))}
    for k, v in weights.items():
        arrays[_NPZ_PARAM + k] = v
    _atomic_write(npz_path, lambda f: np.savez(f, **arrays))


# --------------------------------------------------------------------------- policy


class QPolicy:
    """``decide(observation) -> action index`` over either backend (greedy, no exploration).

    ``num_threads`` sets the threads of the backend's math library, process-wide:
    ``torch.set_num_threads`` for torch, the OpenBLAS thread count for numpy (on a busy CPU a
    second BLAS thread makes a forward pass several times slower, not faster).

    ``optimize`` (torch): run a frozen TorchScript trace of the network for one observation,
    kept only if it gives the module's own Q values (within ``OPTIMIZE_TOLERANCE``, same
    greedy action) on probe inputs; otherwise the module runs. The trace is a copy: it does not
    follow later changes to ``model``'s weights, which is why it is off for a model passed in
    and on in :meth:`from_checkpoint`, where the policy owns the weights it loaded.
    """

    OPTIMIZE_TOLERANCE = 1e-5

    def __init__(
        self,
        model: Any,
        backend: str = "torch",
        num_threads: Optional[int] = None,
        optimize: bool = False,
    ):
        if backend not in ("torch", "numpy"):
            raise ValueError(f"backend must be 'torch' or 'numpy', got {backend!r}")
        self.backend = backend
        self._frozen: Any = None
        self._input_shape: Tuple[Tuple[int, ...], ...] = ()
        if backend == "numpy":
            if not isinstance(model, NumpyQNetwork):
                model = NumpyQNetwork.from_state_dict(model.state_dict(), model.arch)
            self._torch = None
            if num_threads is not None:
                set_blas_threads(int(num_threads))
        else:
            self._torch = _torch()
            if isinstance(model, NumpyQNetwork):
                net = _define_torch_classes()["DuelingQNetwork"](model.arch)
                net.load_state_dict({k: self._torch.from_numpy(v) for k, v in model.params.items()})
                model = net
            model.eval()
            if num_threads is not None:
                self._torch.set_num_threads(int(num_threads))
        self.model = model
        self.arch: ArchitectureConfig = model.arch
        if optimize and self._torch is not None:
            self._frozen = self._freeze()

    @property
    def optimized(self) -> bool:
        """True when the frozen TorchScript trace runs the network."""
        return self._frozen is not None

    def _freeze(self) -> Any:
        """The frozen trace for (1, C, S, S) + (1, 4) inputs, or None if it differs."""
        torch = self._torch
        a = self.arch
        shape = (1, a.in_channels, a.map_size, a.map_size)
        rng = np.random.default_rng(0)
        probes = [
            (np.zeros(shape, np.float32), np.zeros((1, a.vector_dim), np.float32)),
            (rng.random(shape, dtype=np.float32), rng.normal(size=(1, a.vector_dim))),
            (rng.random(shape, dtype=np.float32), rng.normal(size=(1, a.vector_dim))),
        ]
        probes = [(torch.from_numpy(m), torch.from_numpy(v.astype(np.float32))) for m, v in probes]
        try:
            with torch.no_grad(), warnings.catch_warnings():
                # The tracer warns that the 'same' padding becomes a constant: it is, for the
                # one input shape the trace is used for (checked in q_values).
                warnings.simplefilter("ignore")
                frozen = torch.jit.freeze(
                    torch.jit.trace(self.model, probes[0], check_trace=False).eval()
                )
            with torch.inference_mode():
                # The first calls of a TorchScript function profile and optimise its graph:
                # compare what it computes once that is done.
                for maps, vector in probes:
                    frozen(maps, vector)
                for maps, vector in probes:
                    expected = self.model(maps, vector)
                    got = frozen(maps, vector)
                    if float((got - expected).abs().max()) > self.OPTIMIZE_TOLERANCE or int(
                        got.argmax()
                    ) != int(expected.argmax()):
                        return None
        except Exception:  # any tracing failure just means: run the module itself
            return None
        self._input_shape = (shape, (1, a.vector_dim))
        return frozen

    @classmethod
    def from_checkpoint(
        cls,
        path: Union[str, os.PathLike],
        backend: str = "torch",
        num_threads: Optional[int] = None,
        expect_observation: Optional[ObservationConfig] = None,
        expect_actions: Optional[ActionTable] = None,
    ) -> Tuple[QPolicy, ObservationConfig, ActionTable, Dict[str, Any]]:
        model, obs_cfg, actions, metadata = load_checkpoint(
            path, backend, expect_observation, expect_actions
        )
        return cls(model, backend, num_threads, optimize=True), obs_cfg, actions, metadata

    def q_values(self, observation: Observation) -> np.ndarray:
        """float32 (n_actions,) for one observation. May hold NaN: the safety layer checks."""
        maps = np.asarray(observation.maps, dtype=np.float32)[None]
        vector = np.asarray(observation.vector, dtype=np.float32)[None]
        if self._torch is None:
            return self.model.q_values(maps, vector)[0]
        torch = self._torch
        # from_numpy shares the arrays' memory: no input copy to save by preallocating.
        maps_t, vector_t = torch.from_numpy(maps), torch.from_numpy(vector)
        with torch.inference_mode():
            if self._frozen is not None and (maps.shape, vector.shape) == self._input_shape:
                q = self._frozen(maps_t, vector_t)
            else:
                q = self.model(maps_t, vector_t)
        return q[0].numpy().astype(np.float32)

    def decide(self, observation: Observation) -> int:
        """Greedy action index (the first of equal maxima)."""
        return int(np.argmax(self.q_values(observation)))
