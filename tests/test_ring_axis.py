"""The cartilage rings' centreline (appearance.ring_axis): a CT skeleton's voxel wiggle is smoothed away before
the rings are laid along it, a branch's ends and its cm-scale bow stay, and a procedural airway's straight
branches are left exactly as they were (their video does not change)."""
import numpy as np
import trimesh

from gabl_core.airway.tree import Branch, CenterlineTree
from gabl_core.sim.appearance import AppearanceConf, ring_axis, ring_coordinates


def _wiggle(rng: np.random.Generator, n: int, std_mm: float) -> np.ndarray:
    """[n, 3] a skeleton's lateral wiggle: noise correlated over ~1.5 mm, std_mm in x and y (the real test
    airways' ringed branches depart from their 5 mm ring axis by 0.21-0.38 mm RMS: scripts/probes/skeleton_wiggle.py)."""
    from scipy.ndimage import gaussian_filter1d
    w = gaussian_filter1d(rng.normal(size=(n, 2)), 2.0, axis=0)
    return np.c_[w / w.std(0) * std_mm, np.zeros(n)]


def _tube_tree(wiggle_mm: float, bow_mm: float = 0.0, seed: int = 0, length: float = 100.0) -> tuple:
    """A 100 mm trachea along z (node every 0.75 mm, as a skeleton's) whose nodes depart from the axis
    x = bow sin(pi z / L) by a wiggle of wiggle_mm std, with two 30 mm main bronchi -> (tree, true axis)."""
    rng = np.random.default_rng(seed)
    z = np.arange(0.0, length + 1e-9, 0.75)
    axis = np.c_[bow_mm * np.sin(np.pi * z / length), np.zeros_like(z), z]
    trachea = axis + _wiggle(rng, len(z), wiggle_mm)
    trachea[[0, -1]] = axis[[0, -1]]
    pts, branches, edges = [trachea], [Branch(0, -1, 0, list(range(len(z))), "trachea")], []
    edges += [(i, i + 1) for i in range(len(z) - 1)]
    n = len(z)
    for k, side in enumerate((-1.0, 1.0)):
        s = np.arange(1, 41) * 0.75
        p = axis[-1] + np.c_[side * s * 0.6, np.zeros_like(s), s * 0.8] + _wiggle(rng, len(s), wiggle_mm)
        pts.append(p)
        branches.append(Branch(k + 1, 0, 1, list(range(n, n + len(s))), ""))
        edges += [(len(z) - 1, n)] + [(i, i + 1) for i in range(n, n + len(s) - 1)]
        n += len(s)
    P = np.concatenate(pts)
    node_branch = np.concatenate([np.full(len(b.nodes), b.id) for b in branches])
    tree = CenterlineTree(points=P, radii=np.full(len(P), 8.0), edges=np.asarray(edges), root=0,
                          node_branch=node_branch, branches=branches)
    return tree, axis


def _tilt_deg(x: np.ndarray, axis: np.ndarray) -> float:
    """rms angle between the polyline x's steps and the true axis's."""
    a, b = np.diff(x, axis=0), np.diff(axis, axis=0)
    c = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(c, -1, 1))) ** 2)))


def test_ring_axis_removes_the_wiggle_and_keeps_the_ends_and_the_bow():
    bowed, axis = _tube_tree(wiggle_mm=0.0, bow_mm=6.0)
    t = bowed.branches[0].nodes
    assert np.linalg.norm(ring_axis(bowed, 5.0)[t] - axis, axis=1).max() < 0.1      # a 6 mm bow kept
    tree, axis = _tube_tree(wiggle_mm=0.5, bow_mm=6.0)
    out = ring_axis(tree, 5.0)
    raw, smooth = _tilt_deg(tree.points[t], axis), _tilt_deg(out[t], axis)
    assert raw > 15 and smooth < raw / 4, (raw, smooth)         # the tilt that bends a ring is gone
    for b in tree.branches:                                  # every branch's last node (the junctions) stays
        assert np.array_equal(out[b.nodes[-1]], tree.points[b.nodes[-1]])
    assert np.array_equal(out[0], tree.points[0])
    assert np.array_equal(ring_axis(tree, 0.0), tree.points)                       # 0: the raw centreline


def test_straight_branches_are_left_as_they_are():
    from gabl_core.airway.procedural import generate_airway
    mesh, tree = generate_airway(5)
    assert np.abs(ring_axis(tree, 5.0) - tree.points).max() < 1e-9
    raw = ring_coordinates(mesh, tree, AppearanceConf(ring_axis_smoothing_mm=0.0))
    assert np.abs(ring_coordinates(mesh, tree) - raw).max() < 1e-6


def test_rings_on_a_wiggly_skeleton_lie_across_the_tube():
    """On a straight cylinder whose skeleton wiggles, a ring (equal arc length) should be a plane z = const:
    the wall's arc-length coordinate minus its height spreads by a fraction of a ring spacing when the axis is
    smoothed, and by far more on the raw skeleton."""
    tree, axis = _tube_tree(wiggle_mm=0.5, seed=1)
    tube = trimesh.creation.cylinder(radius=8.0, height=90.0, sections=48)
    tube = tube.subdivide_to_size(1.0)
    tube.apply_translation([0, 0, 50.0])
    keep = np.abs(tube.vertices[:, 2] - 50.0) < 40.0            # the wall, away from the carina and the cut
    spread = {}
    for sigma in (0.0, 5.0):
        s = ring_coordinates(tube, tree, AppearanceConf(ring_axis_smoothing_mm=sigma))[keep, 0]
        r = s - tube.vertices[keep, 2]
        spread[sigma] = float(np.std(r - np.median(r)))
    assert spread[5.0] < 0.35 and spread[0.0] > 3 * spread[5.0], spread
