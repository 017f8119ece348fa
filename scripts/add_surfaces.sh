#!/usr/bin/env bash
# Give every case's prior in the named sets its airway surface (for the wall alignment), without rendering again:
#   bash scripts/add_surfaces.sh SET [SET...]      (SET: a folder of `gabl simulate` cases under data/, or a path)
# A prior built from a file (the real CT airways) takes that file; a procedural one its case's airway.ply. A prior
# that has one already is left as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
for set in "$@"; do
  dir=$([ -d "$set" ] && echo "$set" || echo "data/$set")
  for case in "$dir"/case_* "$dir"/v[0-9]_case_*; do
    [ -f "$case/prior.npz" ] || continue
    if gabl prior info "$case/prior.npz" --json | python -c "import json, sys; sys.exit(0 if json.load(sys.stdin)['surface_points'] else 1)"; then
      echo "$case: has its surface"; continue
    fi
    if python -c "import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))['airway'].get('kind') == 'file' else 1)" "$case/meta.json"; then
      gabl prior add-surface "$case/prior.npz"
    else
      gabl prior add-surface "$case/prior.npz" "$case/airway.ply"
    fi
  done
done
