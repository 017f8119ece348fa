#!/usr/bin/env bash
# What training's conditions are worth to the loss: `gabl diagnose` as exported (no pose tokens, BatchNorm on
# running statistics), then with each of training's conditions, then with both, on training airways
# (docs/model.md, "Train as it runs"). Writes docs/results/diagnose_conditions_train_bronchi.txt.
#   RUNS="rt_skip2 rt_inf" bash scripts/diagnose_conditions.sh   (the runs of the results file)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
out=docs/results/diagnose_conditions_train_bronchi.txt
trap 'rm -f "$out.partial"' EXIT
{ echo "# gabl diagnose --checkpoint data/runs/RUN/checkpoint.pt --data data/train_bronchi --max-cases 8 [CONDITIONS]   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  for run in ${RUNS:-rt_skip2 rt_inf}; do
    for cond in "" "--pose-keep-prob 0.25" "--batch-stats" "--batch-stats --pose-keep-prob 0.25"; do
      echo "## $run ${cond:-(as exported)}"
      # shellcheck disable=SC2086
      gabl diagnose --checkpoint "data/runs/$run/checkpoint.pt" --data data/train_bronchi --max-cases 8 $cond \
        | grep -E "^data/|coarse_ce |image_gain_nats|anchor_error_mm "
    done
  done; } > "$out.partial"
mv "$out.partial" "$out"
cat "$out"
