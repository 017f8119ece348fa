#!/usr/bin/env bash
# The anchor filter's numbers on the validation airways (never a test set): the mean rows of gabl evaluate
# for the filter off and a few (sigma mm, jump probability) settings. docs/model.md, "The anchor filter".
#   bash scripts/anchor_filter_sweep.sh [DATA]   (default data/val_procedural_60s)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
data=${1:-data/val_procedural_60s}
sweep() {
  echo "# bash scripts/anchor_filter_sweep.sh $data   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  echo "# filter off"
  gabl evaluate --data "$data" --no-anchor-filter | grep -E "^mean +(fused|detect) "
  for setting in "1 0.01" "2 0.01" "3 0.01" "2 0.001" "2 0.1"; do
    read -r sigma jump <<< "$setting"
    echo "# --filter-sigma-mm $sigma --filter-jump $jump"
    gabl evaluate --data "$data" --filter-sigma-mm "$sigma" --filter-jump "$jump" | grep -E "^mean +(fused|detect) "
  done
}
results "docs/results/anchor_filter_sweep_$(basename "$data").txt" sweep
