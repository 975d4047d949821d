"""Ship a training checkpoint as the planner's model: float16, with its metadata.

    .venv/bin/python tools/ship_model.py RUN_DIR/checkpoints/step_N/model.pt \
        drl_local_planner/models/d3qn_cpu.pt --command "make train" [--note TEXT]

The metadata records that the model is trained, the exact training command, the run's
step/update/stage counters and a free-text note (e.g. the evaluation it passed).
"""

from __future__ import annotations

import argparse
import json
import sys

from drl_local_planner.qnetwork import load_checkpoint, save_checkpoint


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tools/ship_model.py", description=__doc__)
    parser.add_argument("checkpoint")
    parser.add_argument("out")
    parser.add_argument("--command", required=True, help="the exact command that trained it")
    parser.add_argument("--note", default="", help="evaluation result or other facts")
    args = parser.parse_args(argv)
    model, obs_cfg, actions, metadata = load_checkpoint(args.checkpoint, backend="torch")
    metadata = dict(
        metadata,
        trained=True,
        command=args.command,
        note=args.note,
        source_checkpoint=args.checkpoint.split("output/")[-1],
    )
    save_checkpoint(args.out, model, obs_cfg, actions, metadata, dtype="float16")
    print(f"wrote {args.out}: {json.dumps(metadata)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
