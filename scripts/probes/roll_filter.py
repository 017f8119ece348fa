"""Probe: the roll filter's numbers (docs/model.md, "The roll filter").

    python scripts/probes/roll_filter.py DATA [DATA ...] [--model DIR] [--cases N]
        [--sharpness 3,10,30] [--diffusion 1,3] [--threads 2]

Runs the shipped runtime (roll filter off) over the first N cases of each DATA and records, per frame,
the selected anchor, its correlation curve over the roll and the frame's ring descriptor. Then re-runs
the roll filter offline (gabl_core.runtime.roll_filter, the runtime's own) for each sharpness x
diffusion, with and without odometry, and scores the detected rotation (the selected anchor turned by
the roll): ATE_rot (deg), beside each frame's own roll (the runtime without the filter) and the best
roll the anchor allows (the twist of the true rotation about the anchor's axis: the ceiling). Per set
and pooled (the plain mean of the sets' means).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.geometry import rotation_angle_deg  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import Localizer, prepare_image  # noqa: E402
from gabl_core.runtime.roll_filter import RollFilter, RollFilterConfig, twist_about_z  # noqa: E402
from training.data import find_cases, read_frames  # noqa: E402


def record(case: Path, model, threads: int) -> dict[str, np.ndarray]:
    rgb, T_gt = read_frames(case)
    b = PriorBundle.load(case / "prior.npz")
    loc = Localizer(model, b, threads=threads)    # the roll filter off: each frame's own roll
    ks, corr, Q, R_det = [], [], [], []
    for frame in rgb:
        img = prepare_image(np.asarray(frame), loc.input_size)
        r = loc.step(img)
        q, c = loc.photometric.correlate(img, loc.intrinsics)
        ks.append(r.anchor), corr.append(c[r.anchor]), Q.append(q), R_det.append(r.T_detect[:3, :3])
    k = np.array(ks)
    return {"R_anchor": b.anchor_poses[k, :3, :3], "corr": np.stack(corr), "Q": np.stack(Q), "R_gt": T_gt[:, :3, :3],
            "R_detect": np.stack(R_det)}


def rot_err(rec: dict, rolls: np.ndarray) -> float:
    """Detected ATE_rot (deg) with the selected anchors turned by rolls [N]; where a roll is NaN (no shading
    yet), the runtime's own detected rotation (the fine offset's), as the Localizer does."""
    turned = rec["R_anchor"] @ Rotation.from_rotvec(np.nan_to_num(rolls)[:, None] * [0.0, 0.0, 1.0]).as_matrix()
    R = np.where(np.isnan(rolls)[:, None, None], rec["R_detect"], turned)
    return float(rotation_angle_deg(R, rec["R_gt"]).mean())


def score(rec: dict, conf: RollFilterConfig | None) -> float:
    if conf is None:   # each frame's own roll: the runtime as shipped
        return float(rotation_angle_deg(rec["R_detect"], rec["R_gt"]).mean())
    f = RollFilter(rec["corr"].shape[1], conf)
    return rot_err(rec, np.array([f.update(c, R, q) for c, R, q in zip(rec["corr"], rec["R_anchor"], rec["Q"])]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--sharpness", default="3,10,30")
    ap.add_argument("--diffusion", default="1,3")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    confs = {"frame roll": None}
    for s in map(float, a.sharpness.split(",")):
        for d in map(float, a.diffusion.split(",")):
            for odo in (True, False):
                confs[f"filter s{s:g} d{d:g}{' odo' if odo else ''}"] = RollFilterConfig(sharpness=s, diffusion_deg=d, odometry=odo)
    table: dict[str, list[float]] = {}
    for data in a.data:
        per: dict[str, list[float]] = {name: [] for name in [*confs, "best roll (ceiling)"]}
        for case in find_cases(data)[:a.cases]:
            rec = record(case, a.model, a.threads)
            for name, conf in confs.items():
                per[name].append(score(rec, conf))
            ceiling = np.array([twist_about_z(Ra.T @ Rg) for Ra, Rg in zip(rec["R_anchor"], rec["R_gt"])])
            per["best roll (ceiling)"].append(rot_err(rec, ceiling))
            print(f"{data.name}/{case.name}: " + ", ".join(f"{n} {v[-1]:.1f}" for n, v in per.items()), flush=True)
        for name, v in per.items():
            table.setdefault(name, []).append(float(np.mean(v)))
    print(f"\ndetected rotation ATE_rot (deg), mean over cases; pooled = mean of the sets' means")
    print(f"{'estimate':<28}" + "".join(f"{d.name:>24}" for d in a.data) + f"{'pooled':>10}")
    for name, v in table.items():
        print(f"{name:<28}" + "".join(f"{x:>24.2f}" for x in v) + f"{np.mean(v):>10.2f}")


if __name__ == "__main__":
    main()
