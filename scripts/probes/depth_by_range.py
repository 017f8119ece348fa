"""Probe: where the depth network's error lies, by the true depth of the pixel (a report; it chooses nothing).

    python scripts/probes/depth_by_range.py SET[,SET...] NETWORK [STRIDE]

NETWORK as in depth_gate.py (a checkpoint, a depth_net.onnx or a model folder). Every STRIDE-th frame
(default 10) of every case. Per case: the lumen's scale (median true depth over hit pixels, mm), the share of
pixels with no hit, the L1 error and the signed bias (network - truth) in log(1 + d / 10 mm), overall and in the
frames whose camera is in the trachea (the prior tree's generation 0), and the trachea's mean wall radius (the
mean distance of the wall's vertices nearest a trachea node from that node); then, pooled per SET, the L1 and bias per
band of true depth, so a shortfall at far range shows as a negative bias there.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import depth_target  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from scripts.probes.depth_gate import Network  # noqa: E402
from training.data import find_cases  # noqa: E402

BANDS_MM = [0, 10, 20, 40, 80, 200.01]   # the last band ends at the cap; no hit is its own row


def wall_radius(case: Path, tree) -> float:
    """The trachea's mean wall radius (mm): each wall vertex whose nearest centreline node is the trachea's, its
    distance from that node, averaged (a skeleton's node radius is the inscribed one, smaller)."""
    import trimesh
    from scipy.spatial import cKDTree
    x = np.asarray(trimesh.load(case / "airway.ply", process=False).vertices)
    dist, node = cKDTree(tree.points).query(x)
    on = np.isin(tree.node_branch[node], [b.id for b in tree.branches if b.generation == 0])
    return float(dist[on].mean())


def main(argv: list[str]) -> int:
    import torch
    if len(argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    stride = int(argv[2]) if len(argv) == 3 else 10
    sets = argv[0].split(",")
    net = Network(Path(argv[1]), find_cases(Path(sets[0]))[0])
    for data in sets:
        rows = {k: [] for k in range(len(BANDS_MM))}
        for case in find_cases(Path(data)):
            rgb = np.asarray(np.load(case / "rgb.npy", mmap_mode="r")[::stride])
            d = np.asarray(np.load(case / "depth.npy", mmap_mode="r")[::stride], np.float32)
            out = net(rgb)
            err = out - depth_target(d, net.conf)
            hit = np.isfinite(d) & (d > 0)
            tree = PriorBundle.load(case / "prior.npz").tree
            trachea = np.isin(np.load(case / "branch.npy")[::stride], [b.id for b in tree.branches if b.generation == 0])
            tr = (f"trachea {100 * trachea.mean():3.0f}% of frames, bias {err[trachea].mean():+.3f}" if trachea.any()
                  else "trachea -") + f", wall radius {wall_radius(case, tree):.1f} mm"
            band = np.where(hit, np.digitize(np.where(hit, d, 0), BANDS_MM[1:-1]), len(BANDS_MM) - 1)
            for k in rows:
                rows[k].append(err[band == k])
            print(f"{Path(data).name} {case.name} median depth {np.median(d[hit]):5.1f} mm, no hit "
                  f"{100 * (1 - hit.mean()):4.1f}%, L1 {np.abs(err).mean():.3f}, bias {err.mean():+.3f}; {tr}", flush=True)
        print(f"{Path(data).name} pooled, per band of true depth:")
        for k, v in rows.items():
            e = np.concatenate(v)
            name = "no hit" if k == len(BANDS_MM) - 1 else f"{BANDS_MM[k]:g}-{BANDS_MM[k + 1]:.0f} mm"
            if e.size:
                print(f"  {name:>10}: {100 * e.size / sum(x.size for r in rows.values() for x in r):5.1f}% of pixels, "
                      f"L1 {np.abs(e).mean():.3f}, bias {e.mean():+.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
