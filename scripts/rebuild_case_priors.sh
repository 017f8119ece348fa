#!/usr/bin/env bash
# A copy of a `gabl simulate` dataset whose prior bundles are rebuilt by `gabl prior build` with this
# version's defaults (or the options given): the video, poses and depth are linked, not copied.
# Each prior comes from the case's own airway (meta.json: the real airway's file, or the procedural
# seed regenerated with `gabl airway generate`), so only the anchors change.
#   bash scripts/rebuild_case_priors.sh SRC DST [gabl prior build options...]
# e.g. bash scripts/rebuild_case_priors.sh data/eval_real_60s data/eval_real_60s_k512 --max-spacing-mm 0
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
src=$1 dst=$2; shift 2
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
for case in "$src"/case_*; do
  name=$(basename "$case"); out=$dst/$name
  [[ -f $out/prior.npz ]] && continue      # done before: an interrupted run goes on where it stopped
  # (not `read < <(...)`: a failure there would go unnoticed)
  # A procedural airway from a `gabl airway generate --out DIR` folder (e.g. deeper trees) is read back from
  # it; one simulated from a seed alone is generated again from that seed.
  src_airway=$(python -c "import json,os,sys; a=json.load(open(sys.argv[1]))['airway']; \
p = a.get('path'); gen = a['kind'] == 'procedural' and not p; \
sys.exit(f'its airway {p} is missing') if p and not os.path.exists(p) else None; \
print('seed' if gen else 'path', a['seed'] if gen else p, a.get('surface', 'union'), a['sha256'])" "$case/meta.json") \
    || { echo "$case/meta.json names no airway to rebuild from (see above); put the airway back or regenerate the case with gabl simulate" >&2; exit 2; }
  read -r kind ref surface sha <<< "$src_airway"
  if [[ $kind == seed ]]; then
    gabl airway generate --seed "$ref" --surface "$surface" --out "$tmp/$name" --overwrite > /dev/null
    # the same airway, or the prior would describe another patient than the video
    python -c "import json,sys; sys.exit(json.load(open(sys.argv[1]))['sha256'] != sys.argv[2])" \
      "$tmp/$name/meta.json" "$sha" || { echo "$case: seed $ref no longer generates the airway its video shows (sha256 differs); regenerate the case with gabl simulate" >&2; exit 2; }
    ref=$tmp/$name
  fi
  mkdir -p "$out"
  for f in "$case"/*; do [[ $(basename "$f") == prior.npz ]] || ln -sfn "$(realpath "$f")" "$out/"; done
  gabl prior build "$ref" --out "$out/prior.npz" --quiet "$@"     # written atomically: never half a bundle
done
