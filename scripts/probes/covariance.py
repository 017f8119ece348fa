"""Probe: is the published translation covariance honest? (docs/model.md, "The published covariance")

    python scripts/probes/covariance.py DATA [DATA ...] [--model DIR] [--cases N] [--threads 2] [--scale C]
        [--rotation] [--rotation-scale C]

Runs the shipped runtime over the first N cases of each DATA with the belief's spread off (the heads'
variances alone; tracking adds the tracker's variance to the previous output's), records the anchor
belief and the detected position per frame, and builds from the same run the covariance with each form
of the spread added on detected frames (tracked frames: the previous one plus the same tracker variance):
- "A: anchor centres": sum_j b_j (p_j - t)(p_j - t)^T, p_j the anchors' positions, t the detection;
- "B: own detections": the same with p_j replaced by anchor j's own detection t_j = T_frame[j] @ fine
  (the fine offset the model gave, on anchor j's frame): 0 for a belief sure of one anchor.
Scores each against the fused output's translation error e (mm): the mean Gaussian negative
log-likelihood (nats, lower is better; a proper score), the share of frames inside the 95% ellipsoid
(e^T C^-1 e <= 7.81, chi-square with 3 degrees of freedom), the Spearman correlation between
sqrt(trace C) and |e|, and the pooled NLL at the best single scale c (C -> c C, c from 0.25 to 1024 by
factors of sqrt 2, chosen on that pooled NLL: a reference for "would a scale do as well"). Per set and
pooled (the mean of the sets' means). --scale C: every row also at the scale C (CovarianceConfig's
translation_scale: the shipped covariance is "A" at C = 8). --rotation: also the rotation error, the
rotation vector log(R_est R_gt^T) (rad, CT frame), against the published rotation block (the heads'),
with the same scores and best scale; --rotation-scale C: also at the scale C (CovarianceConfig's
rotation_scale).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import CovarianceConfig, Localizer, prepare_image  # noqa: E402
from training.data import find_cases, read_frames  # noqa: E402

CHI2_3_95 = 7.8147
FORMS = ("heads alone", "A: anchor centres", "B: own detections")
SCALES = 2.0 ** np.arange(-2, 10.5, 0.5)


def record(case: Path, model, threads: int) -> dict[str, np.ndarray]:
    """-> e [N, 3] mm, the fused output's translation covariance [N, 3, 3] mm^2 per form, and its rotation
    error "e_rot" [N, 3] rad with the rotation block "rotation" [N, 3, 3] rad^2."""
    rgb, T_gt = read_frames(case)
    b = PriorBundle.load(case / "prior.npz")
    loc = Localizer(model, b, threads=threads,
                    covariance=CovarianceConfig(spread=False, translation_scale=1.0, rotation_scale=1.0))
    F = loc.fine_frames                                                         # [K, 4, 4]
    e, C0, S = [], [], {form: [] for form in FORMS[1:]}
    tracked, e_rot, C_rot = [], [], []
    for frame, T in zip(rgb, T_gt):
        r = loc.step(prepare_image(np.asarray(frame), loc.input_size))
        t = r.T_detect[:3, 3]
        fine_t = F[r.anchor, :3, :3].T @ (t - F[r.anchor, :3, 3])               # the fine offset's translation
        own = F[:, :3, :3] @ fine_t + F[:, :3, 3]                               # [K, 3] each anchor's detection
        S[FORMS[1]].append(loc.anchor_filter.spread(b.anchor_positions, t))
        S[FORMS[2]].append(loc.anchor_filter.spread(own, t))
        e.append(r.T_ct_cam[:3, 3] - T[:3, 3]), C0.append(r.covariance[:3, :3]), tracked.append(r.mode == "track")
        e_rot.append(Rotation.from_matrix(r.T_ct_cam[:3, :3] @ T[:3, :3].T).as_rotvec())
        C_rot.append(r.covariance[3:, 3:])
    out = {"e": np.array(e), FORMS[0]: np.array(C0), "e_rot": np.array(e_rot), "rotation": np.array(C_rot)}
    for form, spread in S.items():
        C = []
        for i, (c0, s_i, trk) in enumerate(zip(C0, spread, tracked)):
            # detect: the heads' plus the spread; track: the previous output's plus the same tracker variance
            C.append(C[-1] + (c0 - C0[i - 1]) if trk and i > 0 else c0 + s_i)
        out[form] = np.array(C)
    return out


def nll(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    """e: [N, 3], C: [N, 3, 3] -> [N] Gaussian negative log-likelihood (nats)."""
    return 0.5 * (mahalanobis2(e, C) + np.linalg.slogdet(C)[1] + 3 * np.log(2 * np.pi))


def mahalanobis2(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    """e: [N, 3], C: [N, 3, 3] -> [N] e^T C^-1 e."""
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)


def scores(e: np.ndarray, C: np.ndarray) -> dict[str, float]:
    m = mahalanobis2(e, C)
    return {"NLL": float(nll(e, C).mean()), "in 95% %": 100.0 * float((m <= CHI2_3_95).mean()),
            "spearman": float(spearmanr(np.sqrt(np.trace(C, axis1=1, axis2=2)), np.linalg.norm(e, axis=1))[0]),
            "median sigma mm": float(np.median(np.sqrt(np.trace(C, axis1=1, axis2=2) / 3)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scale", type=float, default=None)
    ap.add_argument("--rotation", action="store_true")
    ap.add_argument("--rotation-scale", type=float, default=None)
    a = ap.parse_args()
    rot_forms = ("rotation",) + ((f"rotation x {a.rotation_scale:g}",) if a.rotation_scale else ())
    rot_table: dict[str, list[dict[str, float]]] = {f: [] for f in rot_forms}
    rot_scaled: list[list[np.ndarray]] = []
    forms = FORMS + tuple(f"{f} x {a.scale:g}" for f in FORMS) if a.scale else FORMS
    table: dict[str, list[dict[str, float]]] = {f: [] for f in forms}
    scaled: dict[str, list[list[np.ndarray]]] = {f: [] for f in FORMS}   # per set, per case: NLL at each scale
    for data in a.data:
        per: dict[str, list[dict[str, float]]] = {f: [] for f in forms}
        for f in FORMS:
            scaled[f].append([])
        rot_per: dict[str, list[dict[str, float]]] = {f: [] for f in rot_forms}
        rot_scaled.append([])
        for case in find_cases(data)[:a.cases]:
            rec = record(case, a.model, a.threads)
            if a.rotation:
                if a.rotation_scale:
                    rec[rot_forms[1]] = a.rotation_scale * rec["rotation"]
                for f in rot_forms:
                    rot_per[f].append(scores(rec["e_rot"], rec[f]))
                rot_scaled[-1].append(np.array([nll(rec["e_rot"], c * rec["rotation"]).mean() for c in SCALES]))
                print(f"{data.name}/{case.name} rotation: " + "; ".join(
                    f"{f}: " + ", ".join(f"{k} {x:.2f}" for k, x in rot_per[f][-1].items()) for f in rot_forms))
            if a.scale:
                rec.update({f"{f} x {a.scale:g}": a.scale * rec[f] for f in FORMS})
            for f in forms:
                per[f].append(scores(rec["e"], rec[f]))
                if f in scaled:
                    scaled[f][-1].append(np.array([nll(rec["e"], c * rec[f]).mean() for c in SCALES]))
            print(f"{data.name}/{case.name}: median |e| {np.median(np.linalg.norm(rec['e'], axis=1)):.1f} mm; "
                  + "; ".join(f"{f}: " + ", ".join(f"{k} {x:.2f}" for k, x in per[f][-1].items()) for f in forms),
                  flush=True)
        for f in forms:
            table[f].append({k: float(np.mean([s[k] for s in per[f]])) for k in per[f][0]})
        if a.rotation:
            for f in rot_forms:
                rot_table[f].append({k: float(np.mean([s[k] for s in rot_per[f]])) for k in rot_per[f][0]})
    keys = list(table[FORMS[0]][0])
    print("\nfused translation covariance against the fused error; mean over cases, pooled = mean of the sets' means")
    print(f"{'covariance':<26}{'set':<24}" + "".join(f"{k:>18}" for k in keys))
    for f in forms:
        for data, row in zip(a.data, table[f]):
            print(f"{f:<26}{data.name:<24}" + "".join(f"{row[k]:>18.3f}" for k in keys))
        print(f"{f:<26}{'pooled':<24}" + "".join(f"{np.mean([r[k] for r in table[f]]):>18.3f}" for k in keys))
    print("\nat the best single scale c (C -> c C), chosen on the pooled NLL")
    for f in FORMS:
        pooled = np.mean([np.mean(per_set, axis=0) for per_set in scaled[f]], axis=0)   # [scales]
        i = int(pooled.argmin())
        print(f"{f:<20} best c {SCALES[i]:8.2f}   pooled NLL {pooled[i]:.3f}   (at c = 1: {pooled[SCALES == 1][0]:.3f})")
    if a.rotation:
        print("\nfused rotation covariance (rad^2; 'median sigma mm' is rad here) against the rotation vector error")
        for f in rot_forms:
            for data, row in zip(a.data, rot_table[f]):
                print(f"{f:<26}{data.name:<24}" + "".join(f"{row[k]:>18.3f}" for k in keys))
            print(f"{f:<26}{'pooled':<24}" + "".join(f"{np.mean([r[k] for r in rot_table[f]]):>18.3f}" for k in keys))
        pooled = np.mean([np.mean(per_set, axis=0) for per_set in rot_scaled], axis=0)
        i = int(pooled.argmin())
        print(f"{'rotation':<20} best c {SCALES[i]:8.2f}   pooled NLL {pooled[i]:.3f}   (at c = 1: {pooled[SCALES == 1][0]:.3f})")


if __name__ == "__main__":
    main()
