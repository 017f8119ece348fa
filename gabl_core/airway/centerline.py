"""Centerline tree of an airway: voxelise, skeletonise, prune spurs, root at the trachea, name branches.

Every airway (mask or mesh) goes one way: its watertight surface is voxelised at `pitch` mm on an
axis-aligned grid by ray parity (fast, exact inside/outside per voxel centre), skeletonised with
scikit-image, turned into a networkx graph of voxel centres, reduced to a spanning tree, pruned of
spurs shorter than the local radius, rooted at the trachea's open end, smoothed along each branch,
and split into branches with generations and (where the anatomy allows) names.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import networkx as nx
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import AirwayError
from .tree import Branch, CenterlineTree


@dataclass
class CenterlineConf:
    pitch: float = 0.5            # voxel size (mm): 0.5 keeps 2 mm bronchi several voxels wide
    pad: int = 2                  # empty voxels around the airway
    spur_factor: float = 2.0      # a terminal branch shorter than this x the radius at its junction is a spur
    min_branch_mm: float = 3.0    # ... or shorter than this (mm), from its junction
    split_factor: float = 1.0     # an inner branch shorter than this x its radius is one split of a
                                  # trifurcation the skeleton resolved as two: no generation of its own
    root_window_mm: float = 10.0  # mean radius over this length from each tip picks the trachea end
    smooth_iters: int = 3         # passes of [1/4, 1/2, 1/4] smoothing along each branch (fixed ends)
    min_tips: int = 2             # fewer distal tips than this: no tree

    def __post_init__(self):
        if not 0.05 <= self.pitch <= 5.0:   # finer: a grid of billions of voxels; coarser: no bronchi left
            raise AirwayError(f"--pitch {self.pitch:g} mm is out of range",
                              "use a centerline voxel size between 0.05 and 5 mm (default 0.5)")


default_conf = CenterlineConf()
MAX_VOXELS = 1e9   # the skeleton's grid (about 1 byte per voxel, several copies): a 300 mm airway at 0.3 mm


# --- voxelisation ------------------------------------------------------------------------
def voxelize(mesh: trimesh.Trimesh, pitch: float, pad: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Inside/outside of a watertight mesh at voxel centres by z-ray parity.

    -> occ: [X, Y, Z] bool, origin: [3] mm (centre of voxel (0, 0, 0)); voxel (i, j, k) is at
    origin + pitch * (i, j, k). A column's crossings are counted below each centre: odd = inside.
    """
    # an irrational sub-voxel shift keeps rays off mesh edges and vertices (no double counts)
    origin = mesh.bounds[0] - pad * pitch + pitch * np.array([0.1234567, 0.2345671, 0.0])
    shape = np.ceil((mesh.bounds[1] - origin) / pitch).astype(int) + pad + 1
    if np.prod(shape.astype(float)) > MAX_VOXELS:   # a clear error, not a MemoryError (or the OOM killer)
        raise AirwayError(f"at --pitch {pitch:g} mm the airway's {'x'.join(map(str, shape))} voxel grid is "
                          f"larger than {MAX_VOXELS:.0e} voxels", "pass a larger --pitch (default 0.5 mm)")
    tri = (mesh.triangles - origin) / pitch                       # [F, 3, 3] in voxel units
    lo = np.ceil(tri[:, :, :2].min(axis=1)).astype(np.int64)       # [F, 2] first column inside the box
    hi = np.floor(tri[:, :, :2].max(axis=1)).astype(np.int64)
    n = np.clip(hi - lo + 1, 0, None)
    count = n[:, 0] * n[:, 1]
    f = np.repeat(np.arange(len(tri)), count)
    k = np.arange(len(f)) - np.repeat(np.cumsum(count) - count, count)
    ci = lo[f, 0] + k // n[f, 1]
    cj = lo[f, 1] + k % n[f, 1]
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    u, v, det = _barycentric_xy(a, b, c, np.stack([ci, cj], axis=1).astype(np.float64))
    hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = (a[:, 2] + u * (b[:, 2] - a[:, 2]) + v * (c[:, 2] - a[:, 2]))[hit]
    kz = np.clip(np.ceil(z), 0, shape[2]).astype(np.int64)      # first centre above the crossing
    flat = (ci[hit] * shape[1] + cj[hit]) * (shape[2] + 1) + kz
    idx, num = np.unique(flat, return_counts=True)
    toggles = np.zeros(shape[0] * shape[1] * (shape[2] + 1), dtype=np.uint8)
    toggles[idx] = (num & 1).astype(np.uint8)
    occ = np.cumsum(toggles.reshape(shape[0], shape[1], shape[2] + 1), axis=2, dtype=np.uint8)[..., :-1] & 1
    return occ.astype(bool), origin


# --- skeleton graph ------------------------------------------------------------------------
def skeleton_graph(occ: np.ndarray, origin: np.ndarray, pitch: float) -> tuple[nx.Graph, np.ndarray, np.ndarray]:
    """-> G (a minimum spanning tree of the largest 26-connected skeleton component; edge weight
    length / radius), points: [N, 3] mm,
    radii: [N] mm (Euclidean distance transform: distance from the voxel centre to the nearest
    outside voxel centre, minus half a voxel: the wall lies between the two centres)."""
    from skimage.morphology import skeletonize

    skel = skeletonize(occ)
    ijk = np.argwhere(skel)
    if len(ijk) < 2:
        raise AirwayError("the airway has no centerline (its skeleton is a point)",
                          "give the airway lumen (trachea and bronchi), not a blob")
    # the Euclidean distance transform at the skeleton voxels only: the nearest outside voxel always
    # has a 6-neighbour inside (a step towards the point would otherwise be nearer), so a k-d tree
    # of those gives the exact EDT value and skips a whole-grid transform (10x slower here)
    near = np.zeros_like(occ)
    for axis in range(3):  # 6-neighbour dilation by shifted ORs (4x faster than binary_dilation)
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        near[tuple(lo)] |= occ[tuple(hi)]
        near[tuple(hi)] |= occ[tuple(lo)]
    shell = np.argwhere(near & ~occ)
    radii = pitch * cKDTree(shell).query(ijk)[0] - 0.5 * pitch
    points = origin + pitch * ijk
    pairs = cKDTree(ijk).query_pairs(np.sqrt(3) + 1e-3, output_type="ndarray")
    g = nx.Graph()
    g.add_nodes_from(range(len(ijk)))
    # weight length / radius: a loop (two branches touching, a segmentation bridge) is cut where the
    # lumen is narrowest, i.e. at the contact, not at an arbitrary point of a real branch
    w = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1) / np.minimum(
        radii[pairs[:, 0]], radii[pairs[:, 1]])
    g.add_weighted_edges_from(zip(pairs[:, 0].tolist(), pairs[:, 1].tolist(), w.tolist()))
    g = g.subgraph(max(nx.connected_components(g), key=len))
    return nx.minimum_spanning_tree(g), points, radii


def _arm(g: nx.Graph, tip: int) -> list[int]:
    """Nodes from a leaf to (and including) the first node of degree != 2."""
    path, prev, cur = [tip], None, tip
    while True:
        nxt = [n for n in g.neighbors(cur) if n != prev]
        if len(nxt) != 1:
            return path
        prev, cur = cur, nxt[0]
        path.append(cur)
        if g.degree(cur) != 2:
            return path


def _arm_length(points: np.ndarray, path: list[int]) -> float:
    return float(np.linalg.norm(np.diff(points[path], axis=0), axis=1).sum())


def prune_spurs(g: nx.Graph, points: np.ndarray, radii: np.ndarray, conf: CenterlineConf) -> nx.Graph:
    """Remove terminal arms shorter than max(spur_factor * junction radius, min_branch_mm), the
    shortest per junction per pass (two spurs at one junction must not take a real branch with them)."""
    g = nx.Graph(g)
    while True:
        shortest: dict[int, tuple[float, list[int]]] = {}
        for tip in [n for n, d in g.degree() if d == 1]:
            path = _arm(g, tip)
            junction = path[-1]
            if g.degree(junction) < 3:
                continue
            length = _arm_length(points, path)
            if length < max(conf.spur_factor * radii[junction], conf.min_branch_mm):
                if junction not in shortest or length < shortest[junction][0]:
                    shortest[junction] = (length, path)
        if not shortest:
            return g
        for _, path in shortest.values():
            g.remove_nodes_from(path[:-1])


def find_root(g: nx.Graph, points: np.ndarray, radii: np.ndarray, conf: CenterlineConf) -> int:
    """The trachea's open end: the leaf whose first `root_window_mm` has the largest mean radius."""
    best, best_r = -1, -1.0
    for tip in [n for n, d in g.degree() if d == 1]:
        path = _arm(g, tip)
        steps = np.r_[0, np.cumsum(np.linalg.norm(np.diff(points[path], axis=0), axis=1))]
        r = float(radii[np.asarray(path)[steps <= conf.root_window_mm]].mean())
        if r > best_r:
            best, best_r = tip, r
    return best


# --- the tree ------------------------------------------------------------------------------
def extract_centerline(airway, conf: CenterlineConf | dict | None = None,
                       timings: dict | None = None) -> CenterlineTree:
    """airway: gabl_core.airway.io.Airway (or anything with a watertight `.mesh` and `.frame`).
    timings, if given, receives the seconds per stage (voxelize, skeleton, tree)."""
    if isinstance(conf, dict):
        conf = CenterlineConf(**conf)
    conf = conf or default_conf
    t = {"start": time.perf_counter()}
    occ, origin = voxelize(airway.mesh, conf.pitch, conf.pad)
    t["voxelize"] = time.perf_counter()
    g, points, radii = skeleton_graph(occ, origin, conf.pitch)
    t["skeleton"] = time.perf_counter()
    g = prune_spurs(g, points, radii, conf)
    root = find_root(g, points, radii, conf)
    tree = build_tree(g, root, points, radii, conf)
    n_tips = len(tree.tips())
    if n_tips < conf.min_tips:
        raise AirwayError(f"{airway.source.name if hasattr(airway, 'source') else 'the airway'} has no airway "
                          f"tree: its centerline has {n_tips} distal tip(s), no bifurcation",
                          "give the airway lumen segmentation (trachea and bronchi)")
    name_branches(tree, airway.frame)
    t["tree"] = time.perf_counter()
    if timings is not None:
        keys = list(t)
        timings.update({k: t[k] - t[p] for p, k in zip(keys[:-1], keys[1:])})
    return tree


def build_tree(g: nx.Graph, root: int, points: np.ndarray, radii: np.ndarray, conf: CenterlineConf) -> CenterlineTree:
    """Relabel nodes in BFS order from the root (root = 0), split into branches, smooth each branch.

    A branch's nodes run from the child of its parent's last node to its own last node (a
    bifurcation or a tip). Generations count bifurcations from the trachea (0), except that the
    children of a branch shorter than `split_factor` x its radius share its generation."""
    order = [root] + [v for _, v in nx.bfs_edges(g, root)]
    new = {old: i for i, old in enumerate(order)}
    edges = np.array([(new[u], new[v]) for u, v in nx.bfs_edges(g, root)], dtype=np.int64).reshape(-1, 2)
    pts, rad = points[order].copy(), radii[order].copy()
    children: list[list[int]] = [[] for _ in order]
    for u, v in edges:
        children[u].append(int(v))
    parent_of = np.full(len(order), -1)
    parent_of[edges[:, 1]] = edges[:, 0]
    node_branch = np.full(len(order), -1, dtype=np.int64)
    branches: list[Branch] = []
    stack = [(0, -1, 0)]  # (first node, parent branch, generation)
    while stack:
        start, parent, gen = stack.pop()
        nodes = [start]
        while len(children[nodes[-1]]) == 1:
            nodes.append(children[nodes[-1]][0])
        b = Branch(id=len(branches), parent=parent, generation=gen, nodes=nodes)
        branches.append(b)
        node_branch[nodes] = b.id
        chain = [parent_of[start]] + nodes
        split = parent >= 0 and (np.linalg.norm(np.diff(pts[chain], axis=0), axis=1).sum()
                                 < conf.split_factor * np.median(rad[nodes]))
        stack += [(c, b.id, gen if split else gen + 1) for c in reversed(children[nodes[-1]])]
    # smooth each branch between its fixed ends (the parent junction and its own last node)
    smoothed = pts.copy()
    for b in branches:
        chain = ([parent_of[b.nodes[0]]] if b.parent >= 0 else []) + b.nodes
        x = pts[chain]
        for _ in range(conf.smooth_iters):
            x[1:-1] = 0.25 * x[:-2] + 0.5 * x[1:-1] + 0.25 * x[2:]
        smoothed[chain[1:-1]] = x[1:-1]
    return CenterlineTree(points=smoothed, radii=rad, edges=edges, root=0, node_branch=node_branch,
                          branches=branches)


# --- names -----------------------------------------------------------------------------------
_RIGHT = {"RAS": np.array([1.0, 0, 0]), "LPS": np.array([-1.0, 0, 0])}
_ANTERIOR = {"RAS": np.array([0, 1.0, 0]), "LPS": np.array([0, -1.0, 0])}


def branch_direction(tree: CenterlineTree, b: Branch, reach_mm: float = 20.0) -> np.ndarray:
    """Unit vector from a branch's start (its parent junction) to its point `reach_mm` along (or its end)."""
    parent = tree.parent_of()[b.nodes[0]]
    chain = ([parent] if parent >= 0 else []) + b.nodes
    p = tree.points[chain]
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    d = p[min(np.searchsorted(s, reach_mm), len(p) - 1)] - p[0]
    return d / max(np.linalg.norm(d), 1e-9)


def name_branches(tree: CenterlineTree, frame: str = "unknown") -> None:
    """Name trachea, main bronchi and lobar bronchi in place, where each split is a bifurcation.

    Right is +x in RAS and -x in LPS; in an unknown frame the right main bronchus is the one more in
    line with the trachea (steeper) — it is in humans. Upper-lobe bronchi leave more cranially
    (smaller angle to -trachea axis); the middle lobe bronchus leaves anteriorly (or, in an unknown
    frame, the lower lobe bronchus is the one more in line with the trachea).
    """
    kids = {b.id: [c for c in tree.branches if c.parent == b.id] for b in tree.branches}
    trachea = tree.branches[0]
    trachea.name = "trachea"
    axis = tree.points[trachea.nodes[-1]] - tree.points[trachea.nodes[0]]
    axis /= max(np.linalg.norm(axis), 1e-9)   # distal along the trachea
    dirs = {b.id: branch_direction(tree, b) for b in tree.branches}

    def split(pair: list[Branch], score) -> tuple[Branch, Branch]:
        a, b = pair
        return (a, b) if score(a) >= score(b) else (b, a)

    mains = kids[trachea.id]
    if len(mains) != 2:
        return
    if frame in _RIGHT:
        right, left = split(mains, lambda b: dirs[b.id] @ _RIGHT[frame])
    else:
        right, left = split(mains, lambda b: dirs[b.id] @ axis)
    right.name, left.name = "right main bronchus", "left main bronchus"
    if len(kids[right.id]) == 2:
        inter, rul = split(kids[right.id], lambda b: dirs[b.id] @ axis)
        rul.name, inter.name = "right upper lobe bronchus", "bronchus intermedius"
        if len(kids[inter.id]) == 2:
            if frame in _ANTERIOR:
                rml, rll = split(kids[inter.id], lambda b: dirs[b.id] @ _ANTERIOR[frame])
            else:
                rll, rml = split(kids[inter.id], lambda b: dirs[b.id] @ axis)
            rml.name, rll.name = "right middle lobe bronchus", "right lower lobe bronchus"
    if len(kids[left.id]) == 2:
        lll, lul = split(kids[left.id], lambda b: dirs[b.id] @ axis)
        lul.name, lll.name = "left upper lobe bronchus", "left lower lobe bronchus"


# --- measures -------------------------------------------------------------------------------
def _densify(segments_a: np.ndarray, segments_b: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` mm along segments a[i] -> b[i] -> points: [P, 3], weights: [P] (mm each)."""
    length = np.linalg.norm(segments_b - segments_a, axis=1)
    n = np.maximum(np.ceil(length / step).astype(int), 1)
    seg = np.repeat(np.arange(len(length)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / n[seg]
    pts = segments_a[seg] + frac[:, None] * (segments_b - segments_a)[seg]
    return pts, (length / n)[seg]


def centerline_accuracy(tree: CenterlineTree, reference_polylines: list[np.ndarray], within_mm: float = 2.0,
                        step: float = 0.1, merge_mm: float = 0.5) -> dict:
    """Compare with reference centerlines (e.g. VMTK's root-to-tip paths, which overlap).

    reference_polylines: [[M, 3]] mm, same frame as the tree.
    -> {"mean_mm": mean distance from our centerline points to the reference, "p95_mm", "max_mm",
        "coverage": share of the reference length within `within_mm` of ours, "reference_mm":
        reference length with overlapping paths counted once (a path's samples closer than
        `merge_mm` to an earlier path are dropped), "ours_mm": our total length}
    """
    kept_pts, kept_w = [], []
    for line in reference_polylines:
        pts, w = _densify(line[:-1], line[1:], step)
        if kept_pts:
            new = cKDTree(np.concatenate(kept_pts)).query(pts, distance_upper_bound=merge_mm)[0] > merge_mm
            pts, w = pts[new], w[new]
        kept_pts.append(pts)
        kept_w.append(w)
    ref, ref_w = np.concatenate(kept_pts), np.concatenate(kept_w)
    ours, w = _densify(tree.points[tree.edges[:, 0]], tree.points[tree.edges[:, 1]], step)
    d_ours = cKDTree(ref).query(tree.points)[0]
    d_ref = cKDTree(ours).query(ref)[0]
    return {"mean_mm": float(d_ours.mean()), "p95_mm": float(np.percentile(d_ours, 95)),
            "max_mm": float(d_ours.max()), "coverage": float(ref_w[d_ref <= within_mm].sum() / ref_w.sum()),
            "reference_mm": float(ref_w.sum()), "ours_mm": float(w.sum())}


def points_inside(mesh: trimesh.Trimesh, points: np.ndarray, cell: float = 2.0) -> np.ndarray:
    """points: [M, 3] -> [M] bool, inside the watertight mesh (odd number of crossings of a +z ray).

    Triangles are binned by their xy box on a `cell` mm grid, so each point tests only its cell's
    (trimesh's `contains` without embree needs gigabytes on a real airway)."""
    tri = mesh.triangles
    lo = np.floor(tri[:, :, :2].min(axis=1) / cell).astype(np.int64)
    hi = np.floor(tri[:, :, :2].max(axis=1) / cell).astype(np.int64)
    n = hi - lo + 1
    count = n[:, 0] * n[:, 1]
    f = np.repeat(np.arange(len(tri)), count)
    k = np.arange(len(f)) - np.repeat(np.cumsum(count) - count, count)
    key_tri = _cell_key(lo[f, 0] + k // n[f, 1], lo[f, 1] + k % n[f, 1])
    order = np.argsort(key_tri, kind="stable")
    key_tri, f = key_tri[order], f[order]
    q = np.floor(points[:, :2] / cell).astype(np.int64)
    key_q = _cell_key(q[:, 0], q[:, 1])
    start, stop = np.searchsorted(key_tri, key_q, "left"), np.searchsorted(key_tri, key_q, "right")
    m = stop - start
    pi = np.repeat(np.arange(len(points)), m)
    ti = f[np.repeat(start, m) + np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)]
    a, b, c = tri[ti, 0], tri[ti, 1], tri[ti, 2]
    u, v, det = _barycentric_xy(a, b, c, points[pi, :2])
    hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + v * (c[:, 2] - a[:, 2])
    above = hit & (z > points[pi, 2])
    return (np.bincount(pi[above], minlength=len(points)) & 1).astype(bool)


def _cell_key(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return (i + (1 << 20)) * (1 << 21) + (j + (1 << 20))


def _barycentric_xy(a: np.ndarray, b: np.ndarray, c: np.ndarray, p: np.ndarray):
    """Barycentric (u, v) of xy points p: [P, 2] in triangles (a, b, c): [P, 3] projected on xy."""
    v0, v1, w = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2], p - a[:, :2]
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    flat = det == 0  # a triangle seen edge-on: no crossing (u = v = -1)
    safe = np.where(flat, 1.0, det)
    u = np.where(flat, -1.0, (w[:, 0] * v1[:, 1] - w[:, 1] * v1[:, 0]) / safe)
    v = np.where(flat, -1.0, (v0[:, 0] * w[:, 1] - v0[:, 1] * w[:, 0]) / safe)
    return u, v, det


def lumen_share(tree: CenterlineTree, mesh: trimesh.Trimesh) -> float:
    """Share of centerline points inside the (watertight) airway surface."""
    return float(points_inside(mesh, tree.points).mean())
