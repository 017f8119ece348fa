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

from gabl_core.errors import GablError  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, Localizer, prepare_image  # noqa: E402
from training.data import find_cases, require_case_files  # noqa: E402
from training.depth_oracle import retrieve  # noqa: E402

BINS = [(0, 5), (5, 10), (10, 20), (20, 180)]


def frame_errors(case: Path, model: str | None = None, frames: int | None = None) -> tuple[np.ndarray, ...]:
    """-> (tilt deg, oracle error mm, model error mm), each [N], for the first `frames` frames of one case."""
    require_case_files(case, ("rgb.npy", "depth.npy", "poses.npy", "prior.npz"))
    b = PriorBundle.load(case / "prior.npz")
    T = np.load(case / "poses.npy")[:frames]
    depth = np.load(case / "depth.npy", mmap_mode="r")[:len(T)].astype(np.float32)
    rgb = np.load(case / "rgb.npy", mmap_mode="r")
    P = b.anchor_positions
    # argmin takes the first of equal distances: set 0's anchor, as the views of a centre share its position
    near = np.linalg.norm(P[None] - T[:, None, :3, 3], axis=2).argmin(1)
    tilt = np.degrees(np.arccos(np.clip((b.anchor_poses[near, :3, 2] * T[:, :3, 2]).sum(1), -1, 1)))
    e_oracle = np.linalg.norm(P[retrieve(depth, b)[0]] - T[:, :3, 3], axis=1)
    loc = Localizer(model, b, anchor_filter=AnchorFilterConfig(enabled=False))
    k = [loc.step(prepare_image(np.asarray(rgb[i]), loc.input_size)).anchor_model for i in range(len(T))]
    return tilt, e_oracle, np.linalg.norm(P[k] - T[:, :3, 3], axis=1)


def table(tilt: np.ndarray, e_oracle: np.ndarray, e_model: np.ndarray) -> list[str]:
    """The printed rows: share of the frames, mean error and SR-10 of each tilt bin, then of all."""
    rows = [f"{'tilt (deg)':<11} {'frames %':>8}  {'oracle mm':>9} {'SR-10':>6}  {'model mm':>8} {'SR-10':>6}"]
    for lo, hi in BINS + [(0, 180)]:
        m = (tilt >= lo) & (tilt < hi)
        if m.any():
            rows.append(f"{f'{lo}-{hi}':<11} {100 * m.mean():8.1f}  {e_oracle[m].mean():9.2f} {100 * (e_oracle[m] < 10).mean():6.1f}"
                        f"  {e_model[m].mean():8.2f} {100 * (e_model[m] < 10).mean():6.1f}")
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data")
    p.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    p.add_argument("--frames", type=int, default=None, help="first N frames of each case")
    a = p.parse_args()
    try:
        cases = find_cases(Path(a.data))
        per_case = [frame_errors(case, a.model, a.frames) for case in cases]
    except GablError as e:
        print(f"tilt_bins: error: {e}", file=sys.stderr)
        return 2
    tilt, e_oracle, e_model = (np.concatenate(x) for x in zip(*per_case))
    view_sets = PriorBundle.load(cases[-1] / "prior.npz").view_sets
    print(f"{a.data}: {len(tilt)} frames, view sets per prior: {view_sets}")
    print("\n".join(table(tilt, e_oracle, e_model)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
