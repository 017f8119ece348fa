#!/usr/bin/env bash
# View sets (docs/model.md, "View sets"): the same videos with priors of the paper's look-at anchors and
# with view sets (VIEWS, default 12x4,24x4: 9 sets), the mean rows of gabl evaluate --oracle for each, and
# the tilt probe (scripts/probes/tilt_bins.py) on the first set.
#   [MODEL_DIR=DIR] [PREFIX=name_] bash scripts/view_sets.sh SET...   (default: val_procedural_60s val_deep_60s)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
views=${VIEWS:-12x4,24x4}
# Each VIEWS gets its own folders (the rebuild keeps a case's prior once written): _v9 for the default.
suffix=_v9; [[ $views == 12x4,24x4 ]] || suffix=_views_${views//,/_}
sets=("$@"); (( ${#sets[@]} )) || sets=(val_procedural_60s val_deep_60s)
model=(); [[ -n "${MODEL_DIR:-}" ]] && model=(--model "$MODEL_DIR")
for set in "${sets[@]}"; do
  bash scripts/rebuild_case_priors.sh "data/$set" "data/${set}${suffix}" --views "$views" > /dev/null
done
report() {
  echo "# MODEL_DIR=${MODEL_DIR:-} bash scripts/view_sets.sh ${sets[*]}   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  for set in "${sets[@]}"; do
    echo "# data/$set: the paper's look-at anchors (as simulated)"
    gabl evaluate "${model[@]}" --data "data/$set" --oracle | grep -E "^mean +(fused|detect|detect-argmax|depth-oracle) "
    echo "# data/${set}${suffix}: gabl prior build --views $views"
    gabl evaluate "${model[@]}" --data "data/${set}${suffix}" --oracle | grep -E "^mean +(fused|detect|detect-argmax|depth-oracle) "
  done
  echo "# tilt probe: python scripts/probes/tilt_bins.py data/${sets[0]} (then $suffix)"
  python scripts/probes/tilt_bins.py "data/${sets[0]}" "${model[@]}"
  python scripts/probes/tilt_bins.py "data/${sets[0]}${suffix}" "${model[@]}"
}
results "docs/results/${PREFIX:-}view_sets_${sets[0]}.txt" report
