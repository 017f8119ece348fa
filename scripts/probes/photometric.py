"""Probe: the photometric match's weight (docs/model.md, "The photometric match").

    python scripts/probes/photometric.py DATA [DATA ...] [--model DIR] [--cases N] [--weights 1,2,3,5,8]
        [--match-views DIR [DIR ...]] [--blur 1,2] [--filters SIGMA:JUMP,...]

Runs the shipped runtime with the match off over the first N cases of each DATA, records the model's
anchor logits, then re-runs the anchor filter offline on `logits + weight * NCC` for each weight
(gabl_core.runtime.photometric, the runtime's own match). Scores the filtered anchor's position (ATE_trans,
SR-10), beside the model's argmax, the filter alone (weight 0) and the match alone (its argmax), per set
and pooled (the plain mean of the sets' means).

--match-views: for each DATA, a copy whose priors hold view sets (scripts/rebuild_case_priors.sh ...
--views 12x4,24x4); the model still runs on DATA's own prior, and the match is also run against every
view of each anchor, its NCC max-pooled over the views of one centre ("views, weight W" rows).
--blur: also the match with the frame blurred by each sigma (PhotometricConfig.blur_px; "blur S, weight W" rows).
--filters: also the anchor filter with these sigma_mm:jump_prob pairs ("filter S:J, weight W" rows).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import AnchorFilter, AnchorFilterConfig, Localizer, PhotometricConfig, PhotometricMatch, prepare_image  # noqa: E402
from training.data import find_cases, read_frames  # noqa: E402


def view_pooled(match: PhotometricMatch, bundle: PriorBundle, img: np.ndarray, intr) -> np.ndarray:
    """[K]: the match's NCC max-pooled over the view sets of a view-set prior (view set v's anchor k is
    row v * K + k, prior/bundle.py)."""
    return match.scores(img, intr)[0].reshape(bundle.view_sets, -1).max(axis=0)


def run_case(case: Path, model, weights: list[float], views: Path | None = None,
             blurs: tuple[float, ...] = (), filters: tuple[tuple[float, float], ...] = ()) -> dict[str, tuple[float, float]]:
    """-> estimate -> (ATE_trans mm, SR-10 %) of one case."""
    rgb, T_gt = read_frames(case)
    b = PriorBundle.load(case / "prior.npz")
    loc = Localizer(model, b, threads=2, photometric=PhotometricConfig(weight=0.0))
    match = PhotometricMatch(b.anchor_depths, b.intrinsics)
    if views is not None:
        bv = PriorBundle.load(views / case.name / "prior.npz")
        if bv.num_anchors != bv.view_sets * b.num_anchors or not np.allclose(bv.anchor_positions[:b.num_anchors], b.anchor_positions):
            raise SystemExit(f"{views / case.name}: not a view-set copy of {case}'s prior")
        match_v = PhotometricMatch(bv.anchor_depths, bv.intrinsics)
    blurred = {sg: PhotometricMatch(b.anchor_depths, b.intrinsics, PhotometricConfig(blur_px=sg)) for sg in blurs}
    logits, ncc, ncc_v, ncc_b = [], [], [], {sg: [] for sg in blurs}
    record = loc.anchor_filter.update
    loc.anchor_filter.update = lambda x: (logits.append(np.asarray(x, np.float64).reshape(-1)), record(x))[1]
    for frame in rgb:
        img = prepare_image(np.asarray(frame), loc.input_size)
        loc.step(img)
        ncc.append(match.scores(img, loc.intrinsics)[0])
        if views is not None:
            ncc_v.append(view_pooled(match_v, bv, img, loc.intrinsics))
        for sg, m in blurred.items():
            ncc_b[sg].append(m.scores(img, loc.intrinsics)[0])
    L, S, P, gt = np.stack(logits), np.stack(ncc), b.anchor_positions, T_gt[:, :3, 3]

    def score(k):
        e = np.linalg.norm(P[k] - gt, axis=1)
        return float(e.mean()), 100.0 * float((e < 10).mean())

    def filtered(x, conf=AnchorFilterConfig()):
        f = AnchorFilter(P, b.filter_edges(), conf)
        return np.array([f.update(row) for row in x])

    out = {"model argmax": score(L.argmax(1)), "match argmax": score(S.argmax(1)), "weight 0 (filter)": score(filtered(L))}
    for w in weights:
        out[f"weight {w:g}"] = score(filtered(L + w * S))
    for sigma, jump in filters:
        conf = AnchorFilterConfig(sigma_mm=sigma, jump_prob=jump)
        for w in weights:
            out[f"filter {sigma:g}:{jump:g}, weight {w:g}"] = score(filtered(L + w * S, conf))
    for sg in blurs:
        for w in weights:
            out[f"blur {sg:g}, weight {w:g}"] = score(filtered(L + w * np.stack(ncc_b[sg])))
    if views is not None:
        out["views, match argmax"] = score(np.stack(ncc_v).argmax(1))
        for w in weights:
            out[f"views, weight {w:g}"] = score(filtered(L + w * np.stack(ncc_v)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, nargs="+")
    ap.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--weights", default="1,2,3,5,8")
    ap.add_argument("--match-views", type=Path, nargs="+", default=None,
                    help="per DATA, a copy with view-set priors (scripts/rebuild_case_priors.sh ... --views 12x4,24x4)")
    ap.add_argument("--blur", default="", help="comma-separated blur sigmas (depth-map pixels) to try besides 0")
    ap.add_argument("--filters", default="", help="comma-separated sigma_mm:jump_prob pairs for the anchor filter")
    a = ap.parse_args()
    blurs = tuple(float(v) for v in a.blur.split(",") if v)
    filters = tuple(tuple(float(x) for x in v.split(":")) for v in a.filters.split(",") if v)
    if a.match_views is not None and len(a.match_views) != len(a.data):
        ap.error("--match-views needs one folder per DATA")
    weights = [float(w) for w in a.weights.split(",")]
    means = {}
    for i, d in enumerate(a.data):
        rows = []
        for case in find_cases(d)[:a.cases]:
            rows.append(run_case(case, a.model, weights, None if a.match_views is None else a.match_views[i], blurs, filters))
            print(f"{d.name} {case.name}: " + " | ".join(f"{k} {v[0]:.1f}/{v[1]:.0f}" for k, v in rows[-1].items()), flush=True)
        means[d.name] = {k: np.mean([r[k] for r in rows], axis=0) for k in rows[0]}
    names = list(next(iter(means.values())))
    print(f"\n{'estimate':20s} " + " ".join(f"{n[:24]:>24s}" for n in means) + f" {'pooled':>16s}   (ATE_trans mm / SR-10 %)")
    for k in names:
        pooled = np.mean([m[k] for m in means.values()], axis=0)
        print(f"{k:20s} " + " ".join(f"{m[k][0]:13.2f} / {m[k][1]:6.2f}" for m in means.values())
              + f" {pooled[0]:7.2f} / {pooled[1]:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
