"""Ship a trained network as the planner's model: float16, with the trainer's own record.

    .venv/bin/python tools/ship_model.py RUN_DIR/model_best_fp16.pt \
        drl_local_planner/models/d3qn.pt [--note TEXT]

The metadata is the one the trainer wrote into the network (training.trainer's module
docstring: command, git commit, config, lineage, warm start), plus ``trained: true``, the
file it was shipped from and a free-text note (e.g. the evaluation it passed). Nothing of the
recipe is typed by hand: a network whose metadata has no trainer record (exported before
run records existed) is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from drl_local_planner.checkpoint import load_checkpoint, save_checkpoint

RECORD_KEYS = ("command", "git_commit", "config", "lineage")
"""Metadata the trainer writes into every exported network (training.trainer)."""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tools/ship_model.py", description=__doc__)
    parser.add_argument("checkpoint", help="model.pt, model_best_fp16.pt or model_final_fp16.pt")
    parser.add_argument("out")
    parser.add_argument("--note", default="", help="evaluation result or other facts")
    args = parser.parse_args(argv)
    model, obs_cfg, actions, metadata = load_checkpoint(args.checkpoint, backend="torch")
    missing = [key for key in RECORD_KEYS if key not in metadata]
    if missing:
        print(
            f"error: {args.checkpoint} has no trainer record in its metadata (missing "
            f"{', '.join(missing)}): it was exported before the trainer recorded its runs",
            file=sys.stderr,
        )
        return 2
    metadata = dict(
        metadata,
        trained=True,
        note=args.note,
        # relative to output/ when it is there, so the record does not name this machine
        source_checkpoint=os.fspath(args.checkpoint).split("output/")[-1],
    )
    save_checkpoint(args.out, model, obs_cfg, actions, metadata, dtype="float16")
    print(f"wrote {args.out}: {metadata['command']}")
    print(json.dumps({k: metadata[k] for k in ("step", "git_commit", "git_dirty", "note")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
