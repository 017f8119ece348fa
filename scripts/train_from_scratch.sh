#!/usr/bin/env bash
# A planned two-stage recipe that trains the realtime preset from random weights, sized for a 2-core CPU
# (docs/model_card.md, "Thirteenth session"): the shipped model's flags, found along its 8-run chain,
# used from the first step, without the chain's probes.
#   stage A: BatchNorm on batch statistics (running statistics do not exist yet), lr 1e-3;
#   stage B: from A's weights with --freeze-bn, so training computes what the exported graph computes.
# Usage: bash scripts/train_from_scratch.sh OUT DATA [DATA ...]
#   DATA: `gabl simulate` folders; keep clips from the start of the procedure among them (README,
#   "Training data of your own"). STEPS_A, STEPS_B, LR_B, SEED override the defaults below; PRESET and
#   TRAIN_ARGS (more `gabl train` options, split on spaces) are for quick checks (tests/test_train.py).
#   Run again with the same arguments after an interruption: a stage that has started resumes (from its
#   checkpoint, or from step 0 if it has none yet).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
if [[ $# -lt 2 ]]; then
  echo "usage: bash scripts/train_from_scratch.sh OUT DATA [DATA ...]" >&2
  exit 2
fi
out=$1; shift
data=()
for d in "$@"; do data+=(--data "$d"); done
steps_a=${STEPS_A:-500}
steps_b=${STEPS_B:-1500}
lr_b=${LR_B:-2e-4}
seed=${SEED:-41}
read -r -a extra <<< "${TRAIN_ARGS:-}"
# Without this, torch's OpenMP threads spin-wait beside any other process (10 s per step instead of 2).
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
flags=(--preset "${PRESET:-realtime}" "${extra[@]}" --skip-rgb --frame-coarse-weight 1 --pose-keep-prob 0 --no-progress)
resume() { [[ -f "$1/checkpoint.pt" || -f "$1/log.csv" ]] && echo --resume || true; }
gabl train "${flags[@]}" "${data[@]}" --out "$out/stage_a" $(resume "$out/stage_a") --steps "$steps_a" --warmup 50 \
  --seed "$seed"
gabl train "${flags[@]}" --freeze-bn "${data[@]}" --out "$out/stage_b" $(resume "$out/stage_b") \
  --init "$out/stage_a/checkpoint.pt" --steps "$steps_b" --lr "$lr_b" --warmup 20 --seed "$((seed + 1))"
gabl export "$out/stage_b/checkpoint.pt" --out "$out/model"
echo "trained: $out/model (stage logs: $out/stage_a/log.csv, $out/stage_b/log.csv)"
