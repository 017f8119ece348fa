"""The paper's ablation study (Table 2) at one training budget: the full model and each switch off.

    python -m training.ablate --data data/train --eval data/eval_procedural --steps 300 --out data/ablations

Each variant is trained with the same data, seed and steps (`gabl train`), exported (`gabl export`)
and evaluated on the same held-out cases (`gabl evaluate --json`); the table of fused mean rows is
printed and written to OUT/ablations.md. Variants run one after another (each uses both cores).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from gabl_core.errors import GablError
from gabl_core.report import emit, table

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "w/o GCN (linear, no tree)": ["--no-gcn"],
    "w/o regressor": ["--no-regressor"],
    "w/o tracker": ["--no-tracker"],
    "w/o matcher": ["--no-matcher"],
}
METRICS = ("ATE_trans", "ATE_rot", "SR-5", "SR-10", "branch_acc")


def _gabl(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "gabl_core.cli", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise GablError(f"`gabl {' '.join(args)}` failed: {r.stderr.strip()[-500:]}", "see the message above")
    return r.stdout


def run_variant(name: str, flags: list[str], a: argparse.Namespace) -> dict:
    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")
    run, model = a.out / slug, a.out / f"{slug}_onnx"
    t0 = time.time()
    if not (model / "frame_step.onnx").is_file():
        if not (run / "checkpoint.pt").is_file() or a.retrain:
            _gabl("train", "--preset", a.preset, "--data", str(a.data), "--out", str(run), "--steps", str(a.steps),
                  "--seed", str(a.seed), "--no-progress", "--checkpoint-every", str(a.steps), *flags)
        _gabl("export", str(run / "checkpoint.pt"), "--out", str(model))
    out = _gabl("evaluate", "--model", str(model), "--data", str(a.eval), "--json")
    rows = json.loads(out.strip().splitlines()[-1])["rows"]
    fused = next(r for r in rows if r["case"] == "mean" and r["estimate"] == "fused")
    return {"variant": name, **{k: fused[k] for k in METRICS}, "minutes": (time.time() - t0) / 60}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.ablate", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="training dataset (gabl simulate)")
    p.add_argument("--eval", type=Path, required=True, help="held-out cases (gabl simulate)")
    p.add_argument("--out", type=Path, required=True, help="folder for runs, exports and ablations.md")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--preset", default="realtime")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None, help="comma-separated variant names (default: all)")
    p.add_argument("--retrain", action="store_true", help="train again even where a checkpoint exists")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    names = list(VARIANTS) if a.only is None else [n.strip() for n in a.only.split(",")]
    rows = [run_variant(n, VARIANTS[n], a) for n in names]
    text = table(rows, title=f"ablations: {a.preset}, {a.steps} steps each, seed {a.seed}, "
                             f"trained on {a.data}, evaluated on {a.eval} (fused; mm, deg, %)")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "ablations.md").write_text("```\n" + text + "\n```\n")
    emit({"rows": rows, "steps": a.steps, "preset": a.preset}, text, a.json)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except GablError as e:
        print(f"ablate: error: {e}", file=sys.stderr)
        sys.exit(2)
