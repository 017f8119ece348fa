"""Probe: how often a judge tells the right place from the look-alike a re-detection offers, frame by frame.

    python scripts/probes/judge_pairs.py CASE [CASE...] [--every N] [--cache DIR] [--wrong-mm 10]

The wall alignment keeps its lock unless a re-detection fits the wall better (docs/model.md, "Wall alignment"),
so its accuracy rests on one frame's judge between two aligned poses. Here, on the depth_icp probe's cache (the
shipped runtime's poses and the depth network's depth per frame; `scripts/probes/depth_icp.py` fills it), every
N-th frame whose re-detection (the paper's fused pose) lies beyond --wrong-mm of the truth gives one pair: the
right place (the true pose, aligned) and the look-alike (the re-detection, aligned, still beyond --wrong-mm).
Each judge scores both; printed per case and pooled: the share of pairs where it ranks the right place better,
and where the look-alike wins by the rule's switch margin (a right lock given up). Judges:
    icp      the alignment's RMS point-to-plane residual (the shipped judge)
    render   the mean of |log(network depth / depth rendered at the pose)|, capped at --cap, over the depth
             pixels (every third, within the scope's circle, all depths): the depth the CT airway would show
             from there, by sphere tracing the distance to the surface samples
    far      `render` over the pixels the network reads farther than --far-mm only (down the lumen)
Then where the shipped rule's output (WallTracker, replayed on the cache as depth_icp.py does) is wrong, pooled:
its error along the true camera's optical axis and across it, by error band; and on every N-th wrong frame whose
re-detection is right (within --wrong-mm), how much better the aligned re-detection and the aligned true pose fit
than the lock (the rule takes a re-detection only if it fits better by the margin).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.build import surface_samples  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime.wall_align import WallAlign, WallAlignConfig, WallTracker  # noqa: E402
from scripts.probes.depth_icp import cached_run  # noqa: E402


def cast(wall: WallAlign, T: np.ndarray, rays: np.ndarray, far_mm: float = 200.0, hit_mm: float = 0.5,
         steps: int = 64) -> np.ndarray:
    """T: [4, 4] T_ct_cam; rays: [P, 3] camera rays with z = 1 -> [P] z-buffer depth (mm) where each ray first
    comes within hit_mm of a surface sample or crosses to its outer side (far_mm where neither within far_mm):
    sphere tracing, each step the distance to the nearest sample."""
    norm = np.linalg.norm(rays, axis=1)
    dirs = (rays / norm[:, None]) @ T[:3, :3].T
    s = np.zeros(len(rays))
    live = np.ones(len(rays), bool)
    for _ in range(steps):
        if not live.any():
            break
        idx = np.flatnonzero(live)
        q = T[:3, 3] + s[idx, None] * dirs[idx]
        d, near = wall.tree.query(q)
        out = ((q - wall.V[near]) * wall.N[near]).sum(1) > 0   # crossed the wall between samples
        s[idx] += np.where(out, 0.0, d)
        live[idx[(d < hit_mm) | out | (s[idx] > far_mm)]] = False
    return np.minimum(s, far_mm) / norm


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("cases", nargs="+", type=Path)
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--cache", type=Path, default=Path("/tmp/depth_icp_cache"))
    p.add_argument("--wrong-mm", type=float, default=10.0)
    p.add_argument("--cap", type=float, default=0.5)
    p.add_argument("--far-mm", type=float, default=20.0)
    a = p.parse_args(argv)
    judges = ("icp", "render", "far")
    pooled = {j: [] for j in judges}
    slide, missed = [], []   # [(error, along, across)] per frame; [(lock, re-detection, true pose) RMS] per pair
    for case in a.cases:
        b = PriorBundle.load(case / "prior.npz")
        wall = WallAlign(*surface_samples(trimesh.load(case / "airway.ply", process=False)), b.intrinsics)
        margin = wall.conf.switch_margin_mm
        d = cached_run(case, None, a.cache)
        rows = {j: [] for j in judges}
        for i in range(0, len(d["T_gt"]), a.every):
            gt = d["T_gt"][i]
            if np.linalg.norm(d["T_fused"][i][:3, 3] - gt[:3, 3]) < a.wrong_mm:
                continue
            pts = wall.points(d["net"][i])
            (R, rms_r), (W, rms_w) = wall.align(gt, pts), wall.align(d["T_fused"][i], pts)
            if not (np.isfinite(rms_r) and np.isfinite(rms_w)) or np.linalg.norm(W[:3, 3] - gt[:3, 3]) < a.wrong_mm:
                continue
            net = np.asarray(d["net"][i], np.float64)[wall._pix]
            score = {}
            for name, T in (("r", R), ("w", W)):
                err = np.minimum(np.abs(np.log(net / cast(wall, T, wall._rays))), a.cap)
                score[name] = (err.mean(), err[net > a.far_mm].mean() if (net > a.far_mm).any() else np.nan)
            rows["icp"].append((rms_r, rms_w, margin))
            rows["render"].append((score["r"][0], score["w"][0], 0.0))
            rows["far"].append((score["r"][1], score["w"][1], 0.0))
        tracker = WallTracker(wall)
        for i, (T_r, D, gt) in enumerate(zip(d["T_fused"], d["net"], d["T_gt"])):
            T, rms, _ = tracker.update(T_r, D)
            dv = T[:3, 3] - gt[:3, 3]
            along = float(dv @ gt[:3, 2])
            slide.append((np.linalg.norm(dv), abs(along), np.linalg.norm(dv - along * gt[:3, 2])))
            if (i % a.every == 0 and slide[-1][0] >= a.wrong_mm and np.isfinite(rms)
                    and np.linalg.norm(T_r[:3, 3] - gt[:3, 3]) < a.wrong_mm):
                pts = wall.points(D)
                missed.append((rms, wall.align(T_r, pts)[1], wall.align(gt, pts)[1]))
        line = [f"{case}: {len(rows['icp'])} pairs"]
        for j in judges:
            pooled[j] += rows[j]
            line.append(summary(j, rows[j]))
        print(*line, sep="\n  ", flush=True)
    print(f"pooled over {len(a.cases)} cases", *(summary(j, pooled[j]) for j in judges), sep="\n  ")
    e = np.array(slide)
    print(f"the shipped rule's output, {len(e)} frames: error along the true optical axis and across it (mean mm)")
    for lo, hi in ((0, 5), (5, 10), (10, 20), (20, 50), (50, np.inf)):
        m = (e[:, 0] >= lo) & (e[:, 0] < hi)
        if not m.any():
            continue
        print(f"  {lo:3g}-{hi:<4g} mm  {100 * m.mean():5.1f}% of frames  along {e[m, 1].mean():5.1f}  across "
              f"{e[m, 2].mean():5.1f}")
    r = np.array(missed, float).reshape(-1, 3)
    r = r[np.isfinite(r).all(1)]
    if len(r):
        margin = WallAlignConfig().switch_margin_mm
        print(f"wrong output, right re-detection ({len(r)} frames): the lock's RMS minus the aligned re-detection's, "
              f"median {np.median(r[:, 0] - r[:, 1]):+.2f} mm (by the margin {margin} in "
              f"{100 * (r[:, 1] < r[:, 0] - margin).mean():.1f}%); minus the aligned true pose's, median "
              f"{np.median(r[:, 0] - r[:, 2]):+.2f} mm (by the margin in {100 * (r[:, 2] < r[:, 0] - margin).mean():.1f}%)")
    return 0


def summary(name: str, rows: list) -> str:
    """rows: (right's score, look-alike's, the switch margin) -> the judge's share right, and of look-alike wins."""
    if not rows:
        return f"{name:7s} no pairs"
    r = np.array(rows, float)
    ok = np.isfinite(r[:, :2]).all(1)
    r = r[ok]
    return (f"{name:7s} right ranked better {100 * (r[:, 0] < r[:, 1]).mean():5.1f}%   look-alike wins by the margin "
            f"{100 * (r[:, 1] < r[:, 0] - r[:, 2]).mean():5.1f}%   (n {len(r)})")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
