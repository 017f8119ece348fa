"""Probe: what makes the depth network misread a trachea (a report; it chooses nothing).

    python scripts/probes/trachea_variants.py CASE OTHER_CASE [SCALE...]

Renders CASE's first trachea frames (up to 150 from the first in the trachea) again, as the simulator does
(gabl_core/sim/scope.py), changing one thing at a time, and prints the shipped depth network's mean bias
(network - truth, log(1 + d / 10 mm)) and L1 on each: as stored; rendered again (the same); OTHER_CASE's
appearance; no cartilage rings; the mesh Taubin-smoothed (20 iterations); the geometry moved so that its centre
is the origin (the texture is a function of the world position); the rings laid along the raw centreline, as
renderer 3 laid them (renderer 4 smooths it, appearance.ring_axis: a skeleton's wiggle bends the rings); and, per
SCALE, the whole geometry (mesh, centreline, camera positions, true depth) times SCALE with the wall's texture
kept in mm.
"""
from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.camera import Intrinsics  # noqa: E402
from gabl_core.model.depth_conf import depth_target  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.sim.appearance import Appearance  # noqa: E402
from gabl_core.sim.dataset import SimConf  # noqa: E402
from gabl_core.sim.scope import VirtualScope  # noqa: E402
from scripts.probes.depth_gate import Network  # noqa: E402

def main(argv: list[str]) -> int:
    import torch
    import trimesh
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    case, other = Path(argv[0]), Path(argv[1])
    meta, other_meta = (json.loads((c / "meta.json").read_text()) for c in (case, other))
    net = Network(Path("gabl_core/models/realtime"), case)
    prior = PriorBundle.load(case / "prior.npz")
    trachea = [b.id for b in prior.tree.branches if b.generation == 0]
    br = np.load(case / "branch.npy")
    lo = int(np.flatnonzero(np.isin(br, trachea))[0])
    span = slice(lo, min(lo + 150, len(br)))       # a run of frames, so the auto-gain settles as in the video
    keep = np.isin(br[span], trachea)
    poses, depth = np.load(case / "poses.npy")[span], np.load(case / "depth.npy")[span][keep]
    mesh = trimesh.load(case / "airway.ply", process=False)
    conf = SimConf().scope
    k1, k2 = meta.get("distortion", [0.0, 0.0])
    conf = replace(conf, effects=replace(conf.effects, distortion_k1=k1, distortion_k2=k2))

    def report(name: str, rgb: np.ndarray, d: np.ndarray) -> None:
        e = net(rgb) - depth_target(d, net.conf)
        print(f"{name:30s} bias {e.mean():+.3f}  L1 {np.abs(e).mean():.3f}", flush=True)

    def render(name, m=mesh, tree=prior.tree, app=meta["appearance"], sconf=conf, P=poses, d=depth):
        with VirtualScope(m, tree, Intrinsics(**meta["intrinsics"]), prior.intrinsics, Appearance(**app),
                          meta["fps"], sconf) as scope:
            report(name, scope.rgb(P, meta["seed"])[keep], d)

    print(f"{case}: frames {lo}-{span.stop - 1}, {int(keep.sum())} in the trachea")
    report("as stored", np.asarray(np.load(case / "rgb.npy", mmap_mode="r")[span])[keep], depth)
    render("rendered again")
    render(f"appearance of {other.name}", app=other_meta["appearance"])
    render("no rings", sconf=replace(conf, appearance=replace(conf.appearance, ring_max_generation=-1)))
    smooth = mesh.copy()
    trimesh.smoothing.filter_taubin(smooth, iterations=20)
    render("Taubin-smoothed mesh", m=smooth)
    c = mesh.vertices.mean(0)
    m = mesh.copy()
    m.vertices = mesh.vertices - c
    P = poses.copy()
    P[:, :3, 3] -= c
    render("geometry moved to the origin", m=m, tree=replace(prior.tree, points=prior.tree.points - c), P=P)
    raw = replace(conf, appearance=replace(conf.appearance, ring_axis_smoothing_mm=0.0))
    render("rings on the raw centreline", sconf=raw)   # renderer 3's; renderer 4 smooths it (ring_axis)
    for s in (float(x) for x in argv[2:]):
        m = mesh.copy()
        m.vertices = mesh.vertices * s
        P = poses.copy()
        P[:, :3, 3] *= s
        render(f"geometry x{s:g}", m=m, tree=replace(prior.tree, points=prior.tree.points * s,
                                                     radii=prior.tree.radii * s), P=P, d=depth * s)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
