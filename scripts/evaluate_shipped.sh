#!/usr/bin/env bash
# The model card's accuracy tables: the shipped model (or MODEL_DIR=...) on held-out simulated cases.
# EVAL_ARGS="..." passes more options to every gabl evaluate (e.g. --no-anchor-filter, with PREFIX=nofilter_;
# split on spaces, no quoting). ORACLE=0 leaves out the depth-oracle reference (it adds time;
# for sweeps on validation sets, where only the runtime's rows are compared).
# Reproduce the data first (see docs/model_card.md):
#   gabl simulate --cases 4 --frames 1800 --seed 5000 --size 128 --out data/eval_procedural_60s
#   gabl simulate --airways config/real_airways.txt --frames 1800 --seed 7000 --size 128 --out data/eval_real_60s
#   gabl simulate --cases 4 --frames 300 --seed 5000 --size 128 --out data/eval_procedural    # the first, short sets
#   gabl simulate --airways config/real_airways.txt --frames 300 --seed 7000 --size 128 --out data/eval_real
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
# A failed command leaves no half-written results file behind.
trap 'rm -f "${out:-}.partial"' EXIT
mkdir -p docs/results
model=()
[[ -n "${MODEL_DIR:-}" ]] && model=(--model "$MODEL_DIR")
read -r -a extra <<< "${EVAL_ARGS:-}"
oracle=(--oracle)
[[ ${ORACLE:-1} == 0 ]] && oracle=()
for set in ${SETS:-eval_procedural_60s eval_real_60s eval_procedural eval_real}; do
  out=docs/results/${PREFIX:-}$set.txt
  { echo "# gabl evaluate ${model[*]} --data data/$set ${oracle[*]} --json ${extra[*]}   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
    gabl evaluate "${model[@]}" --data "data/$set" --plots "data/plots_${PREFIX:-}$set" "${oracle[@]}" --json "${extra[@]}"; } > "$out.partial"
  mv "$out.partial" "$out"
  grep -E "^(mean|case) " "$out"
done
