#!/usr/bin/env bash
# Does bfloat16 autocast train like float32? The same run from scratch (seed, data, recipe) twice,
# `--precision fp32` and `--precision bf16`, on a small simulated set; both loss logs side by side,
# kept in docs/results/precision_check.txt (whole or not at all).   bash scripts/precision_check.sh [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
steps=${1:-200}
data=data/precision_check_train
# gabl simulate writes each case whole (a partial one starts with '.'); 24 complete ones or simulate again.
if [ "$(find "$data" -maxdepth 2 -name meta.json 2>/dev/null | wc -l)" -ne 24 ]; then
  gabl simulate --cases 24 --frames 240 --seed 7700 --size 128 --out "$data" --overwrite >&2
fi
check() {
  echo "# bash scripts/precision_check.sh $steps   ($(date -u '+%Y-%m-%d %H:%M') UTC, $(hostname), $(nproc) cores)"
  for p in fp32 bf16; do
    rm -rf "data/runs/precision_$p"
    gabl train --preset realtime --skip-rgb --frame-coarse-weight 1 --data "$data" --out "data/runs/precision_$p" \
      --steps "$steps" --warmup 50 --seed 21 --precision "$p" --no-progress >&2
  done
  python - <<'PY'
import csv
logs = {p: list(csv.DictReader(open(f"data/runs/precision_{p}/log.csv"))) for p in ("fp32", "bf16")}
assert len(logs["fp32"]) == len(logs["bf16"]) >= 2, "both runs must log the same steps, at least twice"
cols = ("total", "coarse", "fine", "track", "match", "anchor_acc")
print("step  " + "  ".join(f"{c + ' ' + p:>16}" for c in cols for p in ("fp32", "bf16")))
for a, b in zip(logs["fp32"], logs["bf16"]):
    print(f"{a['step']:>4}  " + "  ".join(f"{float(r[c]):16.4f}" for c in cols for r in (a, b)))
for c in cols[:5]:
    d = [abs(float(b[c]) - float(a[c])) / float(a[c]) for a, b in zip(logs["fp32"], logs["bf16"])]
    print(f"{c}: largest relative difference {100 * max(d):.2f}% (step {logs['fp32'][d.index(max(d))]['step']})")
fps = {p: sum(float(r["frames_per_s"]) for r in l[1:]) / (len(l) - 1) for p, l in logs.items()}
print(f"frames/s (mean of the logged windows after the first): fp32 {fps['fp32']:.1f}, bf16 {fps['bf16']:.1f}, "
      f"ratio {fps['bf16'] / fps['fp32']:.2f}")
last = {p: l[-1] for p, l in logs.items()}
print(f"wall time: fp32 {float(last['fp32']['elapsed_s']):.0f} s, bf16 {float(last['bf16']['elapsed_s']):.0f} s")
PY
}
results docs/results/precision_check.txt check
