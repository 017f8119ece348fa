#!/usr/bin/env bash
# The model card's accuracy tables: the shipped model on held-out simulated cases.
# Reproduce the data first (see docs/model_card.md):
#   gabl simulate --cases 4 --frames 300 --seed 5000 --size 128 --out data/eval_procedural
#   gabl simulate --airways data/real_airways.txt --frames 300 --seed 7000 --size 128 --out data/eval_real
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
mkdir -p docs/results
for set in eval_procedural eval_real; do
  out=docs/results/$set.txt
  { echo "# gabl evaluate --data data/$set --json   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
    gabl evaluate --data "data/$set" --plots "data/plots_$set" --json; } > "$out.partial"
  mv "$out.partial" "$out"
  cat "$out"
done
