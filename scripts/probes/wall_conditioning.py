"""Probe: how well does the wall fix the position? (docs/model.md, "Wall alignment", twenty-ninth session)

    python scripts/probes/wall_conditioning.py SET [SET...] [--cases 4] [--every 10] [--cache DIR]

For every `every`-th frame of the first `cases` cases of each set (cached by scripts/probes/depth_icp.py): the
depth network's depth put in the CT frame at the true pose, the surface normals n of the points within 8 mm of
the wall, and the ratio of the smallest to the largest eigenvalue of mean(n n^T): 0 where one direction is
free (a straight smooth tube: along its axis), 1/1 where the wall's normals point every way. Prints its
percentiles (10, 25, 50, 75, 90) per set.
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
from gabl_core.runtime.wall_align import WallAlign  # noqa: E402
from scripts.probes.depth_icp import cached_run  # noqa: E402


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("sets", nargs="+", type=Path)
    p.add_argument("--cases", type=int, default=4)
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--cache", type=Path, default=Path("/tmp/depth_icp_cache"))
    a = p.parse_args(argv)
    for s in a.sets:
        ratios = []
        for case in sorted(s.glob("case_*"))[:a.cases]:
            d = cached_run(case, None, a.cache)
            wall = WallAlign(*surface_samples(trimesh.load(case / "airway.ply", process=False)),
                             PriorBundle.load(case / "prior.npz").intrinsics)
            for T, depth in zip(d["T_gt"][::a.every], d["net"][::a.every]):
                pw = wall.points(depth) @ T[:3, :3].T + T[:3, 3]
                dist, idx = wall.tree.query(pw)
                n = wall.N[idx[dist < wall.conf.max_distance_mm]]
                ev = np.linalg.eigvalsh(n.T @ n / len(n))
                ratios.append(ev[0] / ev[2])
        print(f"{s.name:28s} frames {len(ratios):4d}  smallest/largest, percentiles 10 25 50 75 90: "
              + " ".join(f"{x:.3f}" for x in np.percentile(ratios, [10, 25, 50, 75, 90])))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
