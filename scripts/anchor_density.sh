#!/usr/bin/env bash
# Anchor density on the validation airways (docs/model.md, "Anchor density"): the same videos with priors
# of 128, 512 (as simulated) and 1024 anchors, and with at most 2 mm of centerline per anchor; the mean
# rows of gabl evaluate for each.   bash scripts/anchor_density.sh [DATA]   (default data/val_procedural_60s)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
data=${1:-data/val_procedural_60s}
declare -A opts=([k128]="--anchors 128" [k1024]="--anchors 1024" [s2]="--max-spacing-mm 2")
for v in k128 k1024 s2; do
  read -r -a o <<< "${opts[$v]}"
  bash scripts/rebuild_case_priors.sh "$data" "${data}_$v" "${o[@]}" > /dev/null
done
density() {
  echo "# bash scripts/anchor_density.sh $data   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  echo "# $data: 512 anchors, as simulated"
  gabl evaluate --data "$data" | grep -E "^mean +(fused|detect|detect-argmax) "
  for v in k128 k1024 s2; do
    echo "# ${data}_$v: gabl prior build ${opts[$v]}"
    gabl evaluate --data "${data}_$v" | grep -E "^mean +(fused|detect|detect-argmax) "
  done
}
results "docs/results/anchor_density_$(basename "$data").txt" density
