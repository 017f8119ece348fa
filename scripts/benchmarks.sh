#!/usr/bin/env bash
# Every figure in the README comes from this script: it runs each benchmark on this machine and
# keeps its full output (table + one JSON line) in docs/results/bench_NAME.txt with date and host.
# Run it on a quiet machine (nothing else using the cores):  bash scripts/benchmarks.sh [NAME...]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
# A failed command leaves no half-written results file behind.
trap 'rm -f "${out:-}.partial"' EXIT
mkdir -p docs/results
names=("$@"); [ ${#names[@]} -eq 0 ] && names=(model ros simulate priors airways train)
for name in "${names[@]}"; do
  out=docs/results/bench_$name.txt
  echo "== gabl bench $name"
  { echo "# gabl bench $name --json   ($(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), $(nproc) cores, $(uname -m))"
    gabl bench "$name" --json 2>/dev/null; } > "$out.partial"
  mv "$out.partial" "$out"
  cat "$out"
done
