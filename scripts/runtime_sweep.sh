#!/usr/bin/env bash
# One runtime setting changed at a time, on a validation set, each against the shipped settings, case by case:
#   bash scripts/runtime_sweep.sh SET PREFIX "NAME FLAG VALUE" ...
# Each setting is `gabl evaluate --data data/SET --json FLAG VALUE` (scripts/evaluate_shipped.sh, no depth-oracle)
# kept in docs/results/PREFIX_NAME_SET.txt, the shipped settings' in PREFIX_base_SET.txt; then `gabl compare`
# of each against the base, kept in docs/results/PREFIX_compare_NAME_SET.txt. Files already made are kept, so
# a second call goes on where the first stopped. Never a test set: these choose (docs/results/selection_val2.md).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
set_=$1 prefix=$2; shift 2
[[ $set_ == eval_* ]] && { echo "runtime_sweep: $set_ is a test set; sweep a validation set" >&2; exit 2; }
run() {   # run NAME FLAGS...
  local name=$1; shift
  [[ -f docs/results/${prefix}_${name}_$set_.txt ]] && return 0
  ORACLE=0 PREFIX=${prefix}_${name}_ EVAL_ARGS="$*" SETS=$set_ bash scripts/evaluate_shipped.sh | grep -E "^mean +fused"
}
run base
for s in "$@"; do
  read -r name flags <<< "$s"
  run "$name" $flags
  base=docs/results/${prefix}_base_$set_.txt cand=docs/results/${prefix}_${name}_$set_.txt
  results "docs/results/${prefix}_compare_${name}_$set_.txt" bash -c \
    "echo \"# gabl compare $base $cand --json   (\$(date -u '+%Y-%m-%d %H:%M UTC'), \$(hostname))\"; gabl compare $base $cand --json" \
    | grep "^mean difference"
done
