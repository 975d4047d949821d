"""The paper's dueling Q-network as a torch module (:class:`DuelingQNetwork`).

The architecture itself (layer table, 'same' padding, the reading of the dueling head,
shapes) is :mod:`drl_local_planner.architecture`; its numpy twin for robots without torch is
:mod:`drl_local_planner.numpy_qnetwork`; the checkpoint file :mod:`drl_local_planner.checkpoint`;
the policy that runs either :mod:`drl_local_planner.q_policy`. This module needs torch.

The names those modules hold are re-exported below for code written before the split; new
code imports them from their own modules (only those keep torch out of the numpy path).
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

try:
    import torch
    from torch import nn
    from torch.nn import functional
except ImportError as exc:  # pragma: no cover - exercised on torch-less robots
    raise ImportError(
        "drl_local_planner.qnetwork is the torch network and torch is not installed: run the "
        "planner with backend 'numpy' and an .npz export (drl_local_planner.checkpoint."
        "export_npz), through drl_local_planner.q_policy"
    ) from exc

from drl_local_planner.architecture import (
    ARCHITECTURE_NAME,
    CONV_CHANNELS,
    CONV_LAYERS,
    ArchitectureConfig,
    conv_output_size,
    dueling_aggregate,
    parameter_count,
    same_padding,
)
from drl_local_planner.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    export_npz,
    load_checkpoint,
    save_checkpoint,
)
from drl_local_planner.numpy_qnetwork import NumpyQNetwork
from drl_local_planner.q_policy import QPolicy, set_blas_threads

__all__ = [
    "ARCHITECTURE_NAME",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "ArchitectureConfig",
    "CheckpointError",
    "Conv2dSame",
    "DuelingQNetwork",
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
        for (name, k, s), out_ch in zip(CONV_LAYERS, CONV_CHANNELS):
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
