"""The checkpoint file of the Q-network: one format, written atomically, checked on load.

:func:`save_checkpoint` writes one ``torch.save`` file: a dict of plain types (format and
version, architecture, observation config, action table, metadata, dtype) plus the state
dict. :func:`export_npz` turns it into an ``.npz`` (header as JSON) that
:func:`load_checkpoint` reads without torch, for robots that run the numpy backend. Both
are written atomically (:mod:`drl_local_planner.fileio`). :func:`load_checkpoint` tells the
formats apart by content and refuses, naming the reason, a corrupt file or one that does not
fit the planner that loads it (:class:`CheckpointError`).

torch is imported only where a torch file is written or read, or a torch model is built.
"""

from __future__ import annotations

import json
import os
import zipfile
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np

from box2d_sim.config import ConfigError
from drl_local_planner.actions import ActionTable, ActionTableError
from drl_local_planner.architecture import (
    ARCHITECTURE_NAME,
    ArchitectureConfig,
    ArchitectureError,
    check_weight_shapes,
)
from drl_local_planner.fileio import atomic_open
from drl_local_planner.numpy_qnetwork import NumpyQNetwork
from drl_local_planner.observation import ObservationConfig, ObservationError

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "export_npz",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "drl_local_planner.checkpoint"
CHECKPOINT_VERSION = 1
_NPZ_HEADER = "__checkpoint__"
_NPZ_PARAM = "param/"


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, or does not fit this planner."""


def _check_weights(shapes: Mapping[str, Tuple[int, ...]], arch: ArchitectureConfig) -> None:
    try:
        check_weight_shapes(shapes, arch)
    except ArchitectureError as exc:
        raise CheckpointError(f"checkpoint {exc}") from None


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
    import torch  # saving is for training machines, which have it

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
    _check_weights({k: tuple(v.shape) for k, v in state.items()}, arch)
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
    with atomic_open(path) as f:
        torch.save(payload, f)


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
    if obs_cfg.vector_dim != arch.vector_dim:
        raise CheckpointError(
            f"observation vector of {obs_cfg.vector_dim} values (progress_horizon "
            f"{obs_cfg.progress_horizon}) != network vector input {arch.vector_dim}"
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
        import torch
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
    except (TypeError, ConfigError, ArchitectureError, ObservationError, ActionTableError) as exc:
        raise CheckpointError(f"checkpoint configuration is invalid: {exc}") from None
    _check_consistent(arch, obs_cfg, actions)
    dtype = header.get("dtype")
    if dtype not in ("float32", "float16"):
        raise CheckpointError(f"checkpoint dtype {dtype!r} is not float32 or float16")
    _check_weights({k: v.shape for k, v in weights.items()}, arch)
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
    :class:`~drl_local_planner.qnetwork.DuelingQNetwork` in eval mode (``backend="torch"``)
    or a :class:`NumpyQNetwork` (``backend="numpy"``, which needs torch only for a .pt
    file). Weights are float32 whatever the stored dtype. ``expect_*`` are what the caller's
    planner is configured with; a difference raises :class:`CheckpointError` naming it.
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
    # Imported here: the numpy backend above must work on a robot without torch.
    import torch

    from drl_local_planner.qnetwork import DuelingQNetwork

    model = DuelingQNetwork(arch)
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
    with atomic_open(npz_path) as f:
        np.savez(f, **arrays)
