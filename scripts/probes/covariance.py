"""Probe: is the published translation covariance honest? (docs/model.md, "The published covariance")

    python scripts/probes/covariance.py DATA [DATA ...] [--model DIR] [--cases N] [--threads 2]

Runs the shipped runtime over the first N cases of each DATA with AnchorFilterConfig.spread_covariance on
(the anchor belief's spread about the detected position added to the fine head's variance), and rebuilds
the covariance it would publish without it from the same run (detect frames: minus the spread; track
frames: the previous one plus the same tracker variance). Scores each against the fused output's
translation error e (mm): the mean Gaussian negative log-likelihood (nats, lower is better; a proper score),
the share of frames inside the 95% ellipsoid (e^T C^-1 e <= 7.81, chi-square with 3 degrees of freedom),
and the Spearman correlation between sqrt(trace C) and |e|. Per set and pooled (the mean of the sets' means).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, Localizer, prepare_image  # noqa: E402
from training.data import find_cases, read_frames  # noqa: E402

CHI2_3_95 = 7.8147


def record(case: Path, model, threads: int) -> dict[str, np.ndarray]:
    """-> e [N, 3] mm, C_with [N, 3, 3] and C_without [N, 3, 3] mm^2 (the fused output's)."""
    rgb, T_gt = read_frames(case)
    b = PriorBundle.load(case / "prior.npz")
    loc = Localizer(model, b, threads=threads, anchor_filter=AnchorFilterConfig(spread_covariance=True))
    e, C_with, C_without = [], [], []
    for frame, T in zip(rgb, T_gt):
        r = loc.step(prepare_image(np.asarray(frame), loc.input_size))
        C = r.covariance[:3, :3]
        if r.mode == "detect" or not C_without:
            C_off = C - loc.anchor_filter.spread(b.anchor_positions, r.T_detect[:3, 3])
        else:   # tracking adds the tracker's variance to the previous output's
            C_off = C_without[-1] + (C - C_with[-1])
        e.append(r.T_ct_cam[:3, 3] - T[:3, 3]), C_with.append(C), C_without.append(C_off)
    return {"e": np.array(e), "with spread": np.array(C_with), "without (shipped)": np.array(C_without)}


def scores(e: np.ndarray, C: np.ndarray) -> dict[str, float]:
    m = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
    nll = 0.5 * (m + np.linalg.slogdet(C)[1] + 3 * np.log(2 * np.pi))
    return {"NLL": float(nll.mean()), "in 95% %": 100.0 * float((m <= CHI2_3_95).mean()),
            "spearman": float(spearmanr(np.sqrt(np.trace(C, axis1=1, axis2=2)), np.linalg.norm(e, axis=1))[0]),
            "median sigma mm": float(np.median(np.sqrt(np.trace(C, axis1=1, axis2=2) / 3)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    variants = ("without (shipped)", "with spread")
    table: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    for data in a.data:
        per: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
        for case in find_cases(data)[:a.cases]:
            rec = record(case, a.model, a.threads)
            for v in variants:
                per[v].append(scores(rec["e"], rec[v]))
            print(f"{data.name}/{case.name}: median |e| {np.median(np.linalg.norm(rec['e'], axis=1)):.1f} mm; "
                  + "; ".join(f"{v}: " + ", ".join(f"{k} {x:.2f}" for k, x in per[v][-1].items()) for v in variants),
                  flush=True)
        for v in variants:
            table[v].append({k: float(np.mean([s[k] for s in per[v]])) for k in per[v][0]})
    keys = list(table[variants[0]][0])
    print("\nfused translation covariance against the fused error; mean over cases, pooled = mean of the sets' means")
    print(f"{'covariance':<20}{'set':<24}" + "".join(f"{k:>18}" for k in keys))
    for v in variants:
        for data, row in zip(a.data, table[v]):
            print(f"{v:<20}{data.name:<24}" + "".join(f"{row[k]:>18.3f}" for k in keys))
        print(f"{v:<20}{'pooled':<24}" + "".join(f"{np.mean([r[k] for r in table[v]]):>18.3f}" for k in keys))


if __name__ == "__main__":
    main()
