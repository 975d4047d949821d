"""Write the placeholder checkpoint `drl_local_planner/models/d3qn_untrained.pt`.

The paper's network with freshly initialised (seeded) weights, stored in float16. It exists
so that the planner and `make demo` run end to end before a trained model ships; its
metadata says `"trained": false` and the planner warns loudly when it loads it.

    .venv/bin/python tools/make_untrained_model.py
"""

from __future__ import annotations

from pathlib import Path

import torch

from drl_local_planner.actions import ActionTable
from drl_local_planner.architecture import ArchitectureConfig
from drl_local_planner.checkpoint import save_checkpoint
from drl_local_planner.observation import ObservationConfig
from drl_local_planner.qnetwork import DuelingQNetwork

OUT = Path(__file__).resolve().parents[1] / "drl_local_planner" / "models" / "d3qn_untrained.pt"

if __name__ == "__main__":
    torch.manual_seed(0)
    model = DuelingQNetwork(ArchitectureConfig())
    metadata = {
        "trained": False,
        "description": "untrained placeholder: random initial weights (seed 0)",
        "command": "python tools/make_untrained_model.py",
    }
    save_checkpoint(OUT, model, ObservationConfig(), ActionTable(), metadata, dtype="float16")
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.1f} MB)")
