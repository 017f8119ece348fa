"""Probe: does smoothing the output position over time help? (docs/model_card.md, "What limits it", 6)

    python scripts/probes/smoothing.py DATA [--model DIR] [--cases N]

Runs the shipped runtime (anchor filter and fusion on) over the first N cases of DATA, then re-scores
offline a complementary filter of the detected position:
    p_t = alpha * p_detect,t + (1 - alpha) * (p_{t-1} + R_detect,t-1 @ t_track,t)
(`track`: the tracker's per-frame offset; `hold`: without it, a plain exponential smoothing), optionally
reset to the detection when the two differ by more than `reset` mm. Prints ATE_trans, SR-5, SR-10 (mean
over the cases) beside the fused and detected outputs, and how far the detection moves per frame
(median, mm) against the scope.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.runtime.metrics import summarize  # noqa: E402
from training.data import find_cases  # noqa: E402
from training.evaluate import run_case  # noqa: E402


def complementary(det: np.ndarray, trk: np.ndarray, alpha: float, use_track: bool, reset_mm: float | None):
    """det, trk: [N, 4, 4] detected and tracker-only poses -> [N, 3] filtered positions (mm)."""
    rel = np.linalg.solve(trk[:-1], trk[1:])      # the tracker's per-frame offsets
    p, out = det[0, :3, 3].copy(), [det[0, :3, 3].copy()]
    for i in range(1, len(det)):
        pred = p + (det[i - 1, :3, :3] @ rel[i - 1, :3, 3] if use_track else 0.0)
        jump = reset_mm is not None and np.linalg.norm(det[i, :3, 3] - pred) > reset_mm
        p = det[i, :3, 3].copy() if jump else alpha * det[i, :3, 3] + (1 - alpha) * pred
        out.append(p.copy())
    return np.array(out)


def score(P: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float]:
    """P: [N, 3] positions (mm) -> ATE_trans, SR-5, SR-10 as gabl evaluate computes them."""
    T = np.repeat(np.eye(4)[None], len(P), 0)
    T[:, :3, 3] = P
    m = summarize(T, T_gt)
    return m["ATE_trans"], m["SR-5"], m["SR-10"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    ap.add_argument("--cases", type=int, default=4)
    a = ap.parse_args()
    runs = [run_case(c, a.model, threads=1) for c in find_cases(a.data)[:a.cases]]
    for r in runs:
        step = lambda T: np.median(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))  # noqa: E731
        print(f"{r.name}: per-frame step (median) detection {step(r.T_detect):.3f} mm, scope {step(r.T_gt):.3f} mm")
    variants = {"fused (shipped)": lambda r: r.T_fused[:, :3, 3], "detect": lambda r: r.T_detect[:, :3, 3]}
    for alpha in (0.05, 0.1, 0.3):
        for use_track in (True, False):
            for reset in (None, 15.0):
                name = f"alpha {alpha} {'track' if use_track else 'hold'} reset {reset or '-'}"
                variants[name] = (lambda al, ut, rs: lambda r: complementary(r.T_detect, r.T_track_only, al, ut, rs))(
                    alpha, use_track, reset)
    print(f"{'estimate':32s} {'ATE_trans':>9s} {'SR-5':>6s} {'SR-10':>6s}   ({len(runs)} cases of {a.data})")
    for name, f in variants.items():
        s = np.array([score(f(r), r.T_gt) for r in runs]).mean(0)
        print(f"{name:32s} {s[0]:9.2f} {s[1]:6.1f} {s[2]:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
