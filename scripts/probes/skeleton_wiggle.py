"""Probe: how far a case's centreline wiggles where the cartilage rings are (a report; it chooses nothing).

    python scripts/probes/skeleton_wiggle.py SET_OR_CASE [SIGMA_MM...]

For each case (a `gabl simulate` case folder, or every case of a set), over the branches with rings (generation
<= AppearanceConf.ring_max_generation): the RMS distance between the centreline's nodes and the rings' centreline
(appearance.ring_axis) at each SIGMA_MM (default 3 5 10), and the RMS angle between their steps at the shipped
smoothing (what tilts a ring: a ring is laid perpendicular to the centreline it follows). A procedural tree's
straight branches give 0. Then the case's trajectory's jitter (poses.npy): the mean angle of the optical axis'
second difference from frame to frame (degrees), as the scope's path follows the same centreline.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.sim.appearance import AppearanceConf, ring_axis  # noqa: E402


def _step_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between the rows of a and b (degrees)."""
    c = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    root = Path(argv[0])
    sigmas = [float(x) for x in argv[1:]] or [3.0, 5.0, 10.0]
    conf = AppearanceConf()
    cases = [root] if (root / "prior.npz").is_file() else sorted(p.parent for p in root.glob("case_*/prior.npz"))
    if not cases:
        print(f"skeleton_wiggle: no case (prior.npz) in {root}", file=sys.stderr)
        return 2
    for case in cases:
        tree = PriorBundle.load(case / "prior.npz").tree
        ringed = [b for b in tree.branches if b.generation <= conf.ring_max_generation and len(b.nodes) > 1]
        if not ringed:
            print(f"{case.parent.name} {case.name}: no branch with rings (generation <= {conf.ring_max_generation})")
            continue
        nodes = np.concatenate([b.nodes for b in ringed])
        parts = []
        for s in sigmas:
            d = np.linalg.norm(ring_axis(tree, s)[nodes] - tree.points[nodes], axis=1)
            parts.append(f"{s:g} mm {np.sqrt(np.mean(d ** 2)):.2f}")
        smooth = ring_axis(tree, conf.ring_axis_smoothing_mm)
        tilt = np.concatenate([_step_angle_deg(np.diff(tree.points[b.nodes], axis=0), np.diff(smooth[b.nodes], axis=0))
                               for b in ringed])
        z = np.load(case / "poses.npy")[:, :3, 2]
        jitter = np.degrees(np.linalg.norm(z[2:] - 2 * z[1:-1] + z[:-2], axis=1)).mean()
        print(f"{case.parent.name} {case.name}: {len(ringed)} ringed branches, {len(nodes)} nodes; RMS departure "
              f"from the ring axis at {', '.join(parts)}; RMS step tilt at {conf.ring_axis_smoothing_mm:g} mm "
              f"{np.sqrt(np.mean(tilt ** 2)):.1f} deg; optical axis jitter {jitter:.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
