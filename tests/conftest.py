"""Shared pytest fixtures (each engineer appends theirs)."""


# --- a Y-shaped airway (trachea + two main bronchi) with its exact centerline, built by hand -----
import numpy as _np
import pytest as _pytest


def _y_airway(step_mm: float = 0.5):
    """-> (mesh: watertight trimesh in mm, tree: CenterlineTree) of a Y of capped tubes."""
    import trimesh

    from gabl_core.airway.tree import Branch, CenterlineTree

    root, carina = _np.array([0.0, 0.0, 100.0]), _np.array([0.0, 0.0, 40.0])
    tips = {"right main bronchus": _np.array([-30.0, 0.0, 12.0]), "left main bronchus": _np.array([30.0, 0.0, 12.0])}
    r_trachea, r_main = 8.0, 5.5
    # The tube is closed 3 mm above the centerline's root, so that a camera at the root is inside.
    segs = [(root + [0.0, 0.0, 3.0], carina, r_trachea)] + [(carina, tip, r_main) for tip in tips.values()]
    parts = [trimesh.creation.cylinder(radius=r, segment=[a, b], sections=48) for a, b, r in segs]
    parts += [trimesh.creation.icosphere(subdivisions=3, radius=r).apply_translation(b) for _, b, r in segs]
    mesh = trimesh.boolean.union(parts, engine="manifold")

    def line(a, b):
        n = int(round(_np.linalg.norm(b - a) / step_mm))
        return a + (b - a) * (_np.arange(n + 1) / n)[:, None]

    trachea = line(root, carina)  # node 0 = root, last = carina
    points, radii, edges, node_branch = [trachea], [_np.full(len(trachea), r_trachea)], [], [_np.zeros(len(trachea), int)]
    edges += [(i, i + 1) for i in range(len(trachea) - 1)]
    carina_node = len(trachea) - 1
    branches = [Branch(0, -1, 0, list(range(len(trachea))), "trachea")]
    start = len(trachea)
    for bid, (name, tip) in enumerate(tips.items(), start=1):
        seg = line(carina, tip)[1:]
        nodes = list(range(start, start + len(seg)))
        edges += [(carina_node, nodes[0])] + [(a, a + 1) for a in nodes[:-1]]
        points.append(seg)
        radii.append(_np.full(len(seg), r_main))
        node_branch.append(_np.full(len(seg), bid))
        branches.append(Branch(bid, 0, 1, nodes, name))
        start += len(seg)
    tree = CenterlineTree(points=_np.concatenate(points), radii=_np.concatenate(radii),
                          edges=_np.asarray(edges, dtype=_np.int64), root=0,
                          node_branch=_np.concatenate(node_branch), branches=branches)
    return mesh, tree


@_pytest.fixture(scope="session")
def y_airway():
    """A Y-shaped airway: (mesh, exact CenterlineTree), trachea root at node 0, along -z."""
    return _y_airway()


@_pytest.fixture(scope="session")
def y_prior(y_airway):
    """(mesh, PriorBundle) of the Y airway: 32 look-at anchors, depth maps really rendered at 64x64."""
    from gabl_core.camera import Intrinsics
    from gabl_core.prior.anchors import AnchorConf, make_anchors
    from gabl_core.prior.build import render_depths
    from gabl_core.prior.bundle import PriorBundle

    mesh, tree = y_airway
    intr = Intrinsics.snrlab().scaled(64)
    nodes, edges, poses, roll = make_anchors(tree, AnchorConf(num_anchors=32, seed=3))
    bundle = PriorBundle(tree=tree, anchor_positions=tree.points[nodes], anchor_poses=poses, anchor_roll=roll,
                         anchor_node=nodes, anchor_edges=edges, anchor_depths=render_depths(mesh, poses, intr, progress=False),
                         intrinsics=intr, canonical_from_ct=_np.eye(4),
                         source={"name": "Y", "sha256": "0", "frame": "unknown", "units": "mm"})
    return mesh, bundle
