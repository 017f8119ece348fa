#!/usr/bin/env bash
# The model card's collapse table: `gabl diagnose` for each training run on held-out airways,
# and the per-block split for a few of them.
# RUNS: run folders under data/runs (their checkpoint.pt); DATA: the held-out cases
# (gabl simulate --cases 4 --frames 900 --seed 6000 --size 128 --out data/val_procedural_60s).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
# A failed command leaves no half-written results file behind.
trap 'rm -f "${out:-}.partial"' EXIT
data=${DATA:-data/val_procedural_60s}
out=docs/results/diagnose_$(basename "$data").txt
mkdir -p docs/results
{ echo "# gabl diagnose --checkpoint data/runs/RUN/checkpoint.pt --data $data   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  for run in ${RUNS:-rt_main rt_v2 rt_v3 rt_v4 probeA probeE probeF probeG probeH probeH2 probeI probeJ probeL probeM probeN probeO rt_skip2 rt_inf rt_inf2 rt_inf3}; do
    echo "## $run"
    gabl diagnose --checkpoint "data/runs/$run/checkpoint.pt" --data "$data"
  done; } > "$out.partial"
mv "$out.partial" "$out"
cat "$out"
# Where the common part comes from: what each Transformer block adds (LAYER_RUNS).
out=docs/results/diagnose_layers_$(basename "$data").txt
{ echo "# gabl diagnose --checkpoint data/runs/RUN/checkpoint.pt --data $data --layers   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  for run in ${LAYER_RUNS:-rt_main rt_v3 probeN}; do
    echo "## $run"
    gabl diagnose --checkpoint "data/runs/$run/checkpoint.pt" --data "$data" --layers | grep -E "step|layer"
  done; } > "$out.partial"
mv "$out.partial" "$out"
cat "$out"
