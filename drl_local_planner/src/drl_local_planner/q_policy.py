"""The planner's Q-policy: ``decide(observation) -> action index`` on torch or numpy.

:class:`QPolicy` runs a loaded network greedily, on the torch module (a frozen TorchScript
trace where it gives the module's own Q values) or on the numpy twin, for robots without
torch. With ``backend="numpy"`` nothing here imports torch (an ``.npz`` export is read
without it). :func:`set_blas_threads` sets the numpy backend's OpenBLAS thread count, which
numpy has no API for.
"""

from __future__ import annotations

import copy
import ctypes
import os
import warnings
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from drl_local_planner.actions import ActionTable
from drl_local_planner.architecture import ArchitectureConfig
from drl_local_planner.checkpoint import load_checkpoint
from drl_local_planner.numpy_qnetwork import NumpyQNetwork
from drl_local_planner.observation import Observation, ObservationConfig

__all__ = ["QPolicy", "set_blas_threads"]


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

    ``bf16`` (torch, opt-in): run a bfloat16 copy of the network, in channels_last, on inputs
    rounded to bfloat16 (Q values come back as float32). It halves the bytes of weights each
    forward pass reads (the 8 MB of fc1 are cold in the cache at a 5 Hz control rate, which
    is where a planner_node cycle spends its time) and runs the bf16 matrix instructions of
    CPUs that have them (AVX512-BF16, AMX). The Q values move by about 1% of their range, so
    a near tie can pick another action: off by default. The copy, like the trace, does not
    follow later changes to ``model``'s weights.
    """

    OPTIMIZE_TOLERANCE = 1e-5
    BF16_TOLERANCE = 1e-2
    """Trace against module for ``bf16``: relative to the largest |Q| (bf16 keeps 8 bits)."""

    def __init__(
        self,
        model: Any,
        backend: str = "torch",
        num_threads: Optional[int] = None,
        optimize: bool = False,
        bf16: bool = False,
    ):
        if backend not in ("torch", "numpy"):
            raise ValueError(f"backend must be 'torch' or 'numpy', got {backend!r}")
        if bf16 and backend != "torch":
            raise ValueError("bf16 needs the torch backend")
        self.backend = backend
        self.bf16 = bool(bf16)
        self._frozen: Any = None
        self._input_shape: Tuple[Tuple[int, ...], ...] = ()
        if backend == "numpy":
            if not isinstance(model, NumpyQNetwork):
                model = NumpyQNetwork.from_state_dict(model.state_dict(), model.arch)
            self._torch = None
            if num_threads is not None:
                set_blas_threads(int(num_threads))
        else:
            # Imported here, not at the top: the numpy backend runs on robots without torch.
            import torch

            from drl_local_planner.qnetwork import DuelingQNetwork

            self._torch = torch
            if isinstance(model, NumpyQNetwork):
                net = DuelingQNetwork(model.arch)
                net.load_state_dict({k: self._torch.from_numpy(v) for k, v in model.params.items()})
                model = net
            model.eval()
            if num_threads is not None:
                self._torch.set_num_threads(int(num_threads))
        self.model = model
        self._net = model
        """What runs when no trace does: the model, or its bfloat16 channels_last copy."""
        if self.bf16:
            torch = self._torch
            self._net = copy.deepcopy(model).to(torch.bfloat16)
            self._net = self._net.to(memory_format=torch.channels_last).eval()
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
        probes = [self._tensors(m, v.astype(np.float32)) for m, v in probes]
        tolerance = self.OPTIMIZE_TOLERANCE
        try:
            with torch.no_grad(), warnings.catch_warnings():
                # The tracer warns that the 'same' padding becomes a constant: it is, for the
                # one input shape the trace is used for (checked in q_values).
                warnings.simplefilter("ignore")
                frozen = torch.jit.freeze(
                    torch.jit.trace(self._net, probes[0], check_trace=False).eval()
                )
            with torch.inference_mode():
                # The first calls of a TorchScript function profile and optimise its graph:
                # compare what it computes once that is done.
                for maps, vector in probes:
                    frozen(maps, vector)
                for maps, vector in probes:
                    expected = self._net(maps, vector).float()
                    got = frozen(maps, vector).float()
                    if self.bf16:
                        tolerance = self.BF16_TOLERANCE * max(1.0, float(expected.abs().max()))
                    far = float((got - expected).abs().max()) > tolerance
                    if far or int(got.argmax()) != int(expected.argmax()):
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
        bf16: bool = False,
    ) -> Tuple[QPolicy, ObservationConfig, ActionTable, Dict[str, Any]]:
        model, obs_cfg, actions, metadata = load_checkpoint(
            path, backend, expect_observation, expect_actions
        )
        policy = cls(model, backend, num_threads, optimize=True, bf16=bf16)
        return policy, obs_cfg, actions, metadata

    def _tensors(self, maps: np.ndarray, vector: np.ndarray) -> Tuple[Any, Any]:
        """float32 arrays as the network's input tensors (bf16, channels_last, with ``bf16``)."""
        torch = self._torch
        # from_numpy shares the arrays' memory: no input copy to save by preallocating.
        maps_t, vector_t = torch.from_numpy(maps), torch.from_numpy(vector)
        if self.bf16:
            maps_t = maps_t.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
            vector_t = vector_t.to(torch.bfloat16)
        return maps_t, vector_t

    def q_values(self, observation: Observation) -> np.ndarray:
        """float32 (n_actions,) for one observation. May hold NaN: the safety layer checks."""
        maps = np.asarray(observation.maps, dtype=np.float32)[None]
        vector = np.asarray(observation.vector, dtype=np.float32)[None]
        if self._torch is None:
            return self.model.q_values(maps, vector)[0]
        torch = self._torch
        maps_t, vector_t = self._tensors(maps, vector)
        with torch.inference_mode():
            if self._frozen is not None and (maps.shape, vector.shape) == self._input_shape:
                q = self._frozen(maps_t, vector_t)
            else:
                q = self._net(maps_t, vector_t)
            q = q[0].float()
        return q.numpy().astype(np.float32)

    def decide(self, observation: Observation) -> int:
        """Greedy action index (the first of equal maxima)."""
        return int(np.argmax(self.q_values(observation)))
