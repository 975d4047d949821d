"""The paper's dueling Q-network on paper: hyper-parameters, layer table, shapes. numpy only.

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

Both implementations follow this file: the torch module (:mod:`drl_local_planner.qnetwork`)
and the numpy twin for robots without torch (:mod:`drl_local_planner.numpy_qnetwork`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from box2d_sim.config import load_dataclass
from drl_local_planner.actions import ActionTable
from drl_local_planner.observation import ObservationConfig

__all__ = [
    "ARCHITECTURE_NAME",
    "CONV_CHANNELS",
    "CONV_LAYERS",
    "ArchitectureConfig",
    "ArchitectureError",
    "check_weight_shapes",
    "conv_output_size",
    "dueling_aggregate",
    "expected_shapes",
    "parameter_count",
    "same_padding",
]

ARCHITECTURE_NAME = "chen2020_dueling_dqn"


class ArchitectureError(ValueError):
    """Hyper-parameters or weights that do not make this network."""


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
    """Hyper-parameters of the network; the defaults are the paper's."""

    in_channels: int = 3
    """Stacked maps (= ObservationConfig.history)."""
    map_size: int = 60
    """Side of the input maps (= ObservationConfig.size)."""
    vector_dim: int = 4
    """Goal x, goal y, v, w (= ObservationConfig.vector_dim: 5 with the time since progress)."""
    n_actions: int = 28
    hidden: int = 512

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ArchitectureError(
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
    def from_dict(
        cls, data: Mapping[str, Any], where: str = "architecture.hparams"
    ) -> ArchitectureConfig:
        """From a checkpoint's ``hparams``; ConfigError names an unknown or bad key."""
        return load_dataclass(cls, data, where)

    @classmethod
    def for_planner(cls, obs_cfg: ObservationConfig, actions: ActionTable) -> ArchitectureConfig:
        return cls(
            in_channels=obs_cfg.history,
            map_size=obs_cfg.size,
            vector_dim=obs_cfg.vector_dim,
            n_actions=len(actions),
        )


#: (layer name, kernel, stride) of the six convolutions, in order; both networks use it.
CONV_LAYERS: List[Tuple[str, int, int]] = [
    ("conv1", 8, 4),
    ("conv2", 4, 2),
    ("conv3", 3, 1),
    ("conv4", 3, 1),
    ("conv5", 3, 1),
    ("conv6", 3, 1),
]
CONV_CHANNELS: List[int] = [32, 64, 64, 64, 64, 64]


def expected_shapes(arch: ArchitectureConfig) -> Dict[str, Tuple[int, ...]]:
    """Parameter name -> shape, in the torch state-dict layout."""
    shapes: Dict[str, Tuple[int, ...]] = {}
    in_ch = arch.in_channels
    for (name, k, _), out_ch in zip(CONV_LAYERS, CONV_CHANNELS):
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


def check_weight_shapes(shapes: Mapping[str, Tuple[int, ...]], arch: ArchitectureConfig) -> None:
    """ArchitectureError naming the first missing, extra or mis-shaped weight."""
    expected = expected_shapes(arch)
    missing = sorted(set(expected) - set(shapes))
    if missing:
        raise ArchitectureError(f"weights lack {', '.join(missing)}")
    extra = sorted(set(shapes) - set(expected))
    if extra:
        raise ArchitectureError(f"weights have unexpected {', '.join(extra)}")
    for name, shape in expected.items():
        got = tuple(int(s) for s in shapes[name])
        if got != shape:
            raise ArchitectureError(f"weight {name} has shape {got}, expected {shape}")


def parameter_count(arch: Optional[ArchitectureConfig] = None) -> int:
    """Number of trainable parameters (2,562,237 for the paper's network)."""
    return int(sum(math.prod(s) for s in expected_shapes(arch or ArchitectureConfig()).values()))
