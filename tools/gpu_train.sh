#!/usr/bin/env bash
# Ape-X training on one GPU machine (training/configs/apex_gpu.yaml: 14 actors of 8 envs, a CUDA
# learner at the paper's batch 1024) for at most --minutes (8), then the greedy success of the
# final network on the test sets. Everything goes to $OUT (default output/gpu_train):
#   $OUT/run/                      the run folder (config, record.yaml, progress.csv,
#                                  checkpoints/ with the replay: --resume works on it)
#   $OUT/progress.csv, $OUT/record.yaml, $OUT/model.pt (newest checkpoint's network, float32),
#   $OUT/model_final_fp16.pt, $OUT/eval.json, $OUT/summary.txt   (copies/results, small files)
#
#   tools/gpu_train.sh                      the GPU run (refuses to start without CUDA)
#   tools/gpu_train.sh --dry-run            ~30 s on the CPU: 2 actors of 4 envs, batch 64
#   tools/gpu_train.sh --minutes 5 --eval-episodes 20
#
# Python: the repo's .venv when there is one (`make setup`); else python3 from PATH (a GPU
# image's, with its CUDA torch), with whatever training needs and it lacks installed from the
# pins in requirements.txt into $OUT/site (torch only if it has none; offline from the wheels
# in .whl/ when that folder exists).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
OUT=${OUT:-output/gpu_train}
dry_run=0
minutes=8
eval_episodes=50
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) dry_run=1 ;;
    --minutes) minutes=$2; shift ;;
    --eval-episodes) eval_episodes=$2; shift ;;
    *) echo "usage: tools/gpu_train.sh [--dry-run] [--minutes M] [--eval-episodes N]" >&2; exit 2 ;;
  esac
  shift
done
mkdir -p "$OUT"

# ------------------------------------------------------------------ python
if [ -x .venv/bin/python ]; then
  PY=.venv/bin/python
else
  PY=$(command -v python3)
  export PYTHONPATH="$ROOT/$OUT/site:$ROOT:$ROOT/box2d_sim/src:$ROOT/drl_local_planner/src${PYTHONPATH:+:$PYTHONPATH}"
  missing=()
  for pair in numpy:numpy Box2D:Box2D opencv-python-headless:cv2 PyYAML:yaml gymnasium:gymnasium \
              tqdm:tqdm tensorboard:tensorboard ray:ray torch:torch; do
    "$PY" -c "import ${pair#*:}" 2>/dev/null || missing+=("$(grep -i "^${pair%%:*}==" requirements.txt)")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "gpu_train: installing ${missing[*]} into $OUT/site"
    pip_args=(-q --target "$OUT/site")
    if [ -d .whl ]; then pip_args+=(--no-index --find-links .whl); fi
    "$PY" -m pip install "${pip_args[@]}" "${missing[@]}"
  fi
fi
echo "gpu_train: python $PY, torch $("$PY" -c 'import torch; print(torch.__version__, "cuda" if torch.cuda.is_available() else "no cuda")')"

# ------------------------------------------------------------------ what to run
config=training/configs/apex_gpu.yaml
if [ "$dry_run" = 1 ]; then
  seconds=20
  eval_episodes=2
  sets=(--set ray.num_actors=2 --set ray.envs_per_actor=4 --set ray.learner_device=cpu
        --set d3qn.batch_size=64 --set d3qn.learning_starts=300 --set d3qn.replay_capacity=20000
        --set d3qn.num_threads=1 --set log_every=250 --set checkpoint_every=100000)
else
  if ! "$PY" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
    echo "gpu_train: torch sees no CUDA device; --dry-run runs the same on the CPU" >&2
    exit 1
  fi
  seconds=$(( minutes * 60 - 60 ))  # the loop; start-up and the last checkpoint fit in the rest
  sets=()
fi

rm -rf "$OUT/run"
start=$(date +%s)
"$PY" -m training train "$config" --run-dir "$OUT/run" --time-limit "$seconds" "${sets[@]}"
echo "gpu_train: training took $(( $(date +%s) - start )) s"

# ------------------------------------------------------------------ results
latest=$(cat "$OUT/run/checkpoints/latest")
cp "$OUT/run/progress.csv" "$OUT/run/record.yaml" "$OUT/run/model_final_fp16.pt" "$OUT/"
cp "$OUT/run/checkpoints/$latest/model.pt" "$OUT/model.pt"
"$PY" -m training.evaluate "$OUT/model_final_fp16.pt" --planners d3qn --sets static,moving \
  --episodes "$eval_episodes" --json "$OUT/eval.json"
"$PY" - "$OUT" <<'EOF' | tee "$OUT/summary.txt"
import csv, json, sys
out = sys.argv[1]
rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(f"{out}/progress.csv"))]
# over the log periods that start with updates running: steps and updates per second of wall time
pairs = [(a, b) for a, b in zip(rows, rows[1:]) if a["updates"] > 0] or list(zip(rows, rows[1:]))
seconds = sum((b["step"] - a["step"]) / b["env_steps_per_s"] for a, b in pairs)
steps = sum(b["step"] - a["step"] for a, b in pairs)
updates = sum(b["updates"] - a["updates"] for a, b in pairs)
last = rows[-1]
print(f"steps {last['step']:.0f}, updates {last['updates']:.0f}, episodes {last['episodes']:.0f}")
print(f"env steps/s {steps / seconds:.1f}, updates/s {updates / seconds:.2f} "
      f"(over {seconds:.0f} s of logged training once updates ran)")
for row in json.load(open(f"{out}/eval.json"))["rows"]:
    print(f"greedy {row['method']} on {row['test_set']}: success {row['success_rate']:.2f} "
          f"over {row['episodes']} tasks")
EOF
