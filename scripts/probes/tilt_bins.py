"""Probe: how the anchor error grows with the angle between the camera's optical axis and that of its
nearest anchor (docs/model.md, "View sets").

    python scripts/probes/tilt_bins.py DATA [--model DIR] [--frames N]

Per frame: the tilt (deg) between the true optical axis and that of the nearest centre's look-at anchor
(view set 0, the paper's: all views of a centre share its position, so the bins are the same frames with
or without view sets), and the
distance (mm) from the camera to the anchor chosen by (a) the depth-oracle (training/depth_oracle.py, the
frame's exact depth) and (b) the model's own argmax (the Localizer's anchor_model, filter off). Printed
per tilt bin, pooled over the cases.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, Localizer, prepare_image  # noqa: E402
from training.data import find_cases  # noqa: E402
from training.depth_oracle import retrieve  # noqa: E402

BINS = [(0, 5), (5, 10), (10, 20), (20, 180)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data")
    p.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    p.add_argument("--frames", type=int, default=None, help="first N frames of each case")
    a = p.parse_args()
    tilt, e_oracle, e_model = [], [], []
    for case in find_cases(Path(a.data)):
        b = PriorBundle.load(case / "prior.npz")
        T = np.load(case / "poses.npy")[:a.frames]
        depth = np.load(case / "depth.npy", mmap_mode="r")[:len(T)].astype(np.float32)
        rgb = np.load(case / "rgb.npy", mmap_mode="r")
        P = b.anchor_positions
        near = np.linalg.norm(P[None] - T[:, None, :3, 3], axis=2).argmin(1)
        tilt.append(np.degrees(np.arccos(np.clip((b.anchor_poses[near, :3, 2] * T[:, :3, 2]).sum(1), -1, 1))))
        e_oracle.append(np.linalg.norm(P[retrieve(depth, b)[0]] - T[:, :3, 3], axis=1))
        loc = Localizer(a.model, b, anchor_filter=AnchorFilterConfig(enabled=False))
        k = [loc.step(prepare_image(np.asarray(rgb[i]), loc.input_size)).anchor_model for i in range(len(T))]
        e_model.append(np.linalg.norm(P[k] - T[:, :3, 3], axis=1))
    tilt, e_oracle, e_model = map(np.concatenate, (tilt, e_oracle, e_model))
    print(f"{a.data}: {len(tilt)} frames, view sets per prior: {b.view_sets}")
    print(f"{'tilt (deg)':<11} {'frames %':>8}  {'oracle mm':>9} {'SR-10':>6}  {'model mm':>8} {'SR-10':>6}")
    for lo, hi in BINS + [(0, 180)]:
        m = (tilt >= lo) & (tilt < hi)
        if m.any():
            print(f"{f'{lo}-{hi}':<11} {100 * m.mean():8.1f}  {e_oracle[m].mean():9.2f} {100 * (e_oracle[m] < 10).mean():6.1f}"
                  f"  {e_model[m].mean():8.2f} {100 * (e_model[m] < 10).mean():6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
