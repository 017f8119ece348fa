#!/usr/bin/env bash
# docs/results/demo_wall_align.txt: `gabl demo` (the node over DDS on the bundled demo) with the shipped prior,
# whose surface turns the wall alignment on, and with the same prior without its surface (the alignment off).
#   bash scripts/demo_wall_align.sh        (run it alone on the machine: the node's rate and latency are timed)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python -c "import sys; from dataclasses import replace; from gabl_core.prior.bundle import PriorBundle; \
replace(PriorBundle.load(sys.argv[1]), surface_points=None, surface_normals=None).save(sys.argv[2])" \
  bags/demo/prior.npz "$tmp/prior_nosurface.npz"
demo() {
  echo "# gabl demo $*   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores)"
  gabl demo "$@"
}
run() {
  demo
  echo "# the same prior without its surface: the wall alignment off"
  demo --prior "$tmp/prior_nosurface.npz"
}
results docs/results/demo_wall_align.txt run
