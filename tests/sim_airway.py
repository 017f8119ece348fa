"""A small hand-built airway for the simulator tests: a trachea and two generations of bronchi
(tubes and joint spheres unioned with manifold3d) and its exact CenterlineTree."""
from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

from gabl_core.airway.tree import Branch, CenterlineTree

# (parent index, start, direction, length mm, radius mm, name); branch 0 is the trachea.
_SEGMENTS = [
    (-1, (0, 0, 0), (0, 0, 1), 90.0, 8.0, "trachea"),
    (0, None, (np.sin(0.6), 0, np.cos(0.6)), 40.0, 6.0, "right main bronchus"),
    (0, None, (-np.sin(0.7), 0, np.cos(0.7)), 45.0, 5.5, "left main bronchus"),
    (1, None, (np.sin(1.1), 0.3, np.cos(1.1)), 25.0, 4.0, ""),
    (1, None, (np.sin(0.1), -0.3, np.cos(0.1)), 25.0, 4.0, ""),
    (2, None, (-np.sin(1.2), 0.2, np.cos(1.2)), 25.0, 4.0, ""),
    (2, None, (-np.sin(0.2), -0.2, np.cos(0.2)), 25.0, 4.0, ""),
]


def _tube(a: np.ndarray, b: np.ndarray, r: float) -> manifold3d.Manifold:
    d = b - a
    length = float(np.linalg.norm(d))
    z = d / length
    x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.column_stack([x, y, z, a])  # 3x4 affine
    return manifold3d.Manifold.cylinder(length, r, r, 48).transform(M)


def y_airway(step_mm: float = 1.0) -> tuple[trimesh.Trimesh, CenterlineTree]:
    """-> (watertight mesh, centerline tree with nodes every `step_mm`)."""
    ends, solids = [], []
    points, radii, node_branch, edges, branches = [], [], [], [], []
    for bid, (parent, start, direc, length, r, name) in enumerate(_SEGMENTS):
        a = np.array(start, float) if parent < 0 else ends[parent]
        d = np.array(direc, float)
        d /= np.linalg.norm(d)
        b = a + length * d
        ends.append(b)
        # The trachea starts below the open end; the tree's root is at z=0 (the cut).
        solids.append(_tube(a - (5.0 * d if parent < 0 else 0), b, r))
        solids.append(manifold3d.Manifold.sphere(r, 48).translate(b))
        n = int(round(length / step_mm))
        first = 0 if parent < 0 else 1
        ids = []
        if parent >= 0:
            ids.append(branches[parent].nodes[-1])
        for i in range(first, n + 1):
            points.append(a + d * length * i / n)
            radii.append(r)
            node_branch.append(bid)
            ids.append(len(points) - 1)
        edges += list(zip(ids[:-1], ids[1:]))
        gen = 0 if parent < 0 else branches[parent].generation + 1
        branches.append(Branch(bid, parent, gen, ids if parent < 0 else ids[1:], name))
    solid = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    # Cut the trachea open at z=0 would make it non-watertight; keep it closed 5 mm above the root.
    m = solid.to_mesh()
    mesh = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts), process=True)
    tree = CenterlineTree(points=np.array(points), radii=np.array(radii), edges=np.array(edges),
                          root=0, node_branch=np.array(node_branch), branches=branches)
    return mesh, tree
