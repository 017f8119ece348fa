"""Probe: wall-alignment rules (gabl_core/runtime/wall_align.py) replayed on the shipped runtime's poses.

    python scripts/probes/depth_icp.py CASE [CASE...] [--frames N] [--cache DIR]

For each case (a `gabl simulate` folder with airway.ply and a prior with view sets): the shipped runtime without
the wall alignment (fused and detected pose and the pose tracker's offset per frame) and the depth network's
depth, cached in DIR. Then rules that choose, per frame, between the previous output and a re-detection, each
aligned to the wall (airway.ply's surface as `gabl prior build` samples it), replayed on the cached poses (the
replay's decisions differ from the runtime's by floating-point detail where two fits are close: val3 + val4
7.28 mm here, 6.98 in `gabl evaluate` of 2026-12-22 10:00 UTC). "trackgt" starts at the true first pose and only
tracks (what the alignment does from a known start, without re-detection); with --gtstart, "gtstart" is the
shipped rule with the true first pose as its first re-detection; "exact-" rules use the simulator's depth. Prints the
translation error (mean, SR-10, SR-5) per rule and case, and pooled.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import decode_depth  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.prior.build import surface_samples  # noqa: E402
from gabl_core.runtime.wall_align import WallAlign, WallAlignConfig, WallTracker  # noqa: E402


def cached_run(case: Path, frames: int | None, cache: Path) -> dict:
    """The shipped runtime without the alignment over a case, cached in `cache` by set, case and frame count (the
    shipped model only) -> {"T_gt", "T_fused", "T_detect", "motion": [N, 4, 4] (the pose tracker's offset from the
    frame before; identity at 0), "net", "exact": [N, h, w] depth mm}. A cache file from before "motion" gets it
    added by running the runtime again (not the depth network): its poses are then the runtime's of now, which is
    right only while the runtime without the alignment has not changed since the file was written."""
    f = cache / f"{case.parent.name}_{case.name}_{frames}.npz"
    d = dict(np.load(f)) if f.is_file() else {}
    if "motion" in d:
        return d
    from training.evaluate import run_case
    run = run_case(case, None, max_frames=frames, wall_align=WallAlignConfig(enabled=False))
    n, trk = len(run.T_gt), run.T_track_only
    d.update(T_gt=run.T_gt, T_fused=run.T_fused, T_detect=run.T_detect,
             motion=np.concatenate([np.eye(4)[None], np.linalg.solve(trk[:-1], trk[1:])]))
    if "net" not in d:
        from scripts.probes.depth_gate import Network
        net = Network(Path("gabl_core/models/realtime"), case)
        d.update(net=decode_depth(net(np.load(case / "rgb.npy", mmap_mode="r")[:n]), net.conf.depth_scale_mm,
                                  net.conf.no_hit_mm),
                 exact=np.load(case / "depth.npy")[:n].astype(np.float32))
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache, suffix=".npz")   # its own name: two probes may fill the same cache
    with os.fdopen(fd, "wb") as out:
        np.savez(out, **d)
    Path(tmp).replace(f)
    return d


def replay(wall: WallAlign, depth: np.ndarray, redetect: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """The Localizer's rule (WallTracker) over a case: [N, 4, 4] outputs."""
    tracker = WallTracker(wall)
    return np.stack([tracker.update(T, D, None if i == 0 else M)[0]
                     for i, (T, D, M) in enumerate(zip(redetect, depth, motion))])


def track_only(wa: WallAlign, depth: np.ndarray, start: np.ndarray) -> np.ndarray:
    """depth: [N, h, w] mm; start: [4, 4] -> [N, 4, 4]: fitted from the previous pose only, from `start` on."""
    out = [start]
    for i in range(1, len(depth)):
        out.append(wa.align(out[-1], wa.points(depth[i]))[0])
    return np.stack(out)


def summary(name: str, e: np.ndarray) -> str:
    """e: [N] translation errors (mm) -> one line: mean, SR-10, SR-5."""
    return f"  {name:22s} {e.mean():6.2f} mm  SR-10 {100 * (e < 10).mean():5.1f}%  SR-5 {100 * (e < 5).mean():5.1f}%"


FIELDS = {"margin": "switch_margin_mm", "beyond": "redetect_beyond_mm", "depth": "max_depth_mm",
          "pull": "detection_pull", "after": "switch_after_frames", "scale": "fit_scale", "sdamp": "scale_damping",
          "predict": "predict_motion", "rediter": "redetect_iterations", "outlier": "outlier_mm",
          "evidence": "evidence_frames", "free": "free_space_mm",
          "axis": "axis_gain", "axislat": "axis_lateral_mm"}


def variants(text: str) -> dict[str, WallAlignConfig]:
    """'margin=0.1,0.3;stride=2;rediter=20&challenger=1' -> one WallAlignConfig per value, each one change from
    the defaults, or the changes joined by '&' together."""
    out = {"default": WallAlignConfig()}

    def change(conf: WallAlignConfig, name: str, v: str) -> WallAlignConfig:
        field = FIELDS.get(name, name)
        return replace(conf, **{field: type(getattr(WallAlignConfig(), field))(float(v))})

    for part in filter(None, text.split(";")):
        if "&" in part:
            conf = WallAlignConfig()
            for item in part.split("&"):
                conf = change(conf, *item.split("=", 1))
            out[part] = conf
            continue
        name, _, values = part.partition("=")
        for v in values.split(","):
            out[f"{name}={v}"] = change(WallAlignConfig(), name, v)
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("cases", nargs="+", type=Path)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--cache", type=Path, default=Path("/tmp/depth_icp_cache"))
    p.add_argument("--vary", default="", help="e.g. 'margin=0,0.1;stride=2;rediter=20&challenger=1': WallAlignConfig fields, one change each, or "
                        "changes joined by '&' as one variant")
    p.add_argument("--source", default="fused", choices=("fused", "detect"), help="the re-detection (default fused)")
    p.add_argument("--exact", action="store_true", help="also the rules on the simulator's exact depth")
    p.add_argument("--gtstart", action="store_true", help="also the shipped rule started from the true first pose "
                        "(what a known start, such as the trachea's, would give)")
    a = p.parse_args(argv)
    confs = variants(a.vary)
    pooled: dict[str, list] = {}
    for case in a.cases:
        b = PriorBundle.load(case / "prior.npz")
        surface = surface_samples(trimesh.load(case / "airway.ply", process=False))
        d = cached_run(case, a.frames, a.cache)
        res = {"unaligned": (d["T_fused"], 0.0)}
        for depth in ["net"] + ["exact"] * a.exact:
            for name, conf in confs.items():
                wall = WallAlign(*surface, b.intrinsics, conf)
                t0 = time.perf_counter()
                T = replay(wall, d[depth], d["T_" + a.source], d["motion"])
                res[f"{depth}-{name}"] = (T, (time.perf_counter() - t0) / len(T))
            res[f"{depth}-trackgt"] = (track_only(WallAlign(*surface, b.intrinsics), d[depth], d["T_gt"][0]), 0.0)
            if a.gtstart:   # the shipped rule, its first re-detection the true pose
                start = np.concatenate([d["T_gt"][:1], d["T_" + a.source][1:]])
                res[f"{depth}-gtstart"] = (replay(WallAlign(*surface, b.intrinsics), d[depth], start, d["motion"]), 0.0)
        row = []
        for name, (T, sec) in res.items():
            e = np.linalg.norm(T[:, :3, 3] - d["T_gt"][:, :3, 3], axis=1)
            pooled.setdefault(name, []).append(e)
            row.append(f"{summary(name, e)}  {1e3 * sec:4.1f} ms/frame")
        print(case, *row, sep="\n", flush=True)
    print(f"pooled over {len(a.cases)} cases")
    for k, v in pooled.items():
        print(summary(k, np.concatenate(v)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
