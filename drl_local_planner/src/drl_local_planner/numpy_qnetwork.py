"""The Q-network's forward pass in numpy alone (float32, im2col convolutions), for robots
without torch. Same layers and weights as the torch module
(:class:`drl_local_planner.qnetwork.DuelingQNetwork`); see :mod:`drl_local_planner.architecture`.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from drl_local_planner.architecture import (
    CONV_LAYERS,
    ArchitectureConfig,
    check_weight_shapes,
    dueling_aggregate,
    same_padding,
)

__all__ = ["NumpyQNetwork"]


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


class NumpyQNetwork:
    """Same forward pass as :class:`drl_local_planner.qnetwork.DuelingQNetwork`, numpy only."""

    def __init__(self, params: Mapping[str, np.ndarray], arch: ArchitectureConfig) -> None:
        self.arch = arch
        check_weight_shapes({k: np.shape(v) for k, v in params.items()}, arch)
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
        for name, _, stride in CONV_LAYERS[:3]:
            x = np.maximum(_conv2d_same(x, p[f"{name}.weight"], p[f"{name}.bias"], stride), 0.0)
        g = np.maximum(v @ p["vector_fc.weight"].T + p["vector_fc.bias"], 0.0)
        x = x + g[:, :, None, None]
        for name, _, stride in CONV_LAYERS[3:]:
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
