"""Procedural airways: a synthetic patient (watertight surface mesh + its exact centerline tree).

The tree grows generation by generation (breadth first) in a CT-like RAS frame (mm; +x patient
left, +y anterior, +z superior), trachea running down -z. Sizes follow the Horsfield (1994)
symmetric model with a random spread per branch; directions come from Tawhai-style space filling:
each branch owns the seed points of its lung territory, the territory is split in two by a plane
through the branch and the territory's centroid, and each child turns towards the centroid of its
half by the morphometric branching angle (the child with the larger share turns less, as in
Kitaoka's flow-division rule). The first splits of each main bronchus follow the lobes (data in
`default_conf["lobes"]`). A child that would leave the lung or come closer than the sum of radii
(+ a margin) to any non-adjacent branch is shortened and re-aimed, and the split is dropped (the
parent becomes a tip) if no try fits.

The surface is the union (manifold3d) of one cylinder per branch and one sphere of the branch's
radius at its distal end: bifurcations are rounded, tips are closed hemispheres, and the top of the
trachea is a flat closed cap `cap_mm` above the root of the tree (the mesh is watertight and the
whole centerline, root included, lies strictly inside it). Radii are constant along a branch, so 2 * median radius is exactly the branch diameter.
"""
from __future__ import annotations

import argparse
import copy
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import GablError
from ..fileio import atomic_path
from .tree import Branch, CenterlineTree

if TYPE_CHECKING:
    import trimesh

FORMAT_VERSION = 1

default_conf = {
    # Horsfield 1994 symmetric model, generations 0..6 (trachea = 0); generation > 6 repeats the
    # last ratio (see _morphometry).
    "horsfield_diameter_mm": [16.5, 12.0, 8.5, 6.1, 4.4, 3.6, 2.9],
    "horsfield_length_mm": [91.0, 38.0, 15.0, 8.3, 9.0, 8.1, 6.6],
    "horsfield_angle_deg": [36.0, 35.0, 28.0, 35.0, 39.0, 34.0],  # angle of generation 1..6 from its parent
    "max_generation": 6,
    # Per-branch spread: log-normal sigma on diameters/lengths, on angles; one patient scale on all.
    "diameter_sigma": 0.08,
    "length_sigma": 0.25,
    "angle_sigma": 0.15,
    "patient_scale_sd": 0.06,
    # The whole patient (every length and radius; the CT voxels stay in mm) times a factor drawn uniformly
    # from this range, from its own random stream: [1, 1] leaves every seed's airway as it was. Adult
    # tracheas span about 10-25 mm (Breatnach et al. 1984), wider than trachea_diameter_mm's 14.5-21.5;
    # the depth network reads size from the shape more than from the wall's mm texture
    # (docs/model.md, "Twenty-sixth session").
    "size_scale": [1.0, 1.0],
    # Trachea (issue range: 90-130 mm long, 14-22 mm wide); normal, clipped.
    "trachea_length_mm": {"mean": 110.0, "sd": 9.0, "min": 92.0, "max": 128.0},
    "trachea_diameter_mm": {"mean": 17.5, "sd": 1.8, "min": 14.5, "max": 21.5},
    "trachea_tilt_deg": {"posterior": 8.0, "sd": 3.0},  # the trachea runs down and back
    # Main bronchi: angle from the tracheal axis; the right one shorter, wider and steeper.
    "right_main": {"angle_deg": 25.0, "angle_sd": 3.5, "angle_range": [15.0, 33.0],
                   "length_factor": 0.6, "diameter_factor": 1.1},
    "left_main": {"angle_deg": 45.0, "angle_sd": 4.0, "angle_range": [37.0, 55.0],
                  "length_factor": 1.3, "diameter_factor": 0.92},
    "main_posterior_deg": 10.0,  # main bronchi also run slightly posterior
    # Lobar splits: territory split along an anatomical axis at a fixed share of points
    # (share = the first child's, e.g. right upper lobe ~ 30% of the right lung).
    "lobes": {
        "right main bronchus": {"axis": [0, 0, 1], "share": 0.3,
                                "children": ["right upper lobe bronchus", "bronchus intermedius"]},
        "bronchus intermedius": {"axis": [0, 1, 0], "share": 0.25,
                                 "children": ["right middle lobe bronchus", "right lower lobe bronchus"]},
        "left main bronchus": {"axis": [0, 0, 1], "share": 0.5,
                               "children": ["left upper lobe bronchus", "left lower lobe bronchus"]},
    },
    # Lungs: ellipsoids relative to the carina (RAS mm), minus the mediastinum and the heart.
    "lungs": {
        "right": {"center": [-70.0, -10.0, -45.0], "semi_axes": [65.0, 85.0, 125.0]},
        "left": {"center": [70.0, -10.0, -55.0], "semi_axes": [60.0, 80.0, 118.0]},
        "mediastinum_half_width_mm": 10.0,
        "heart": {"center": [30.0, 45.0, -100.0], "radius": 60.0},
        "scale_sd": 0.06,
    },
    "num_seed_points": 6000,      # drawn in the bounding box; ~half land in the lungs
    "min_territory_points": 4,    # a territory smaller than this is not split further
    "territory_bias": 0.6,        # how much both children lean towards their territory's centroid
    # Collision / containment.
    "clearance_margin_mm": 0.5,   # between non-adjacent tubes: distance > r1 + r2 + margin
    "min_length_radii": 2.0,      # a branch is at least this many of its parent's radii long
    "tries": 12,                  # per try: shorten by `shrink`, widen by `angle_grow`, jitter the angle,
    "roll_step_deg": 20.0,        # and roll the branching plane about the parent by this much more
    "shrink": 0.93,
    "angle_grow": 0.08,
    "angle_jitter_deg": 8.0,
    "containment_from_generation": 3,  # lobar bronchi start at the hilum, outside the lung proper
    # Frame offsets (CT-like): top of the trachea, RAS mm; small random rotation about z.
    "origin_mm": {"x": [-15.0, 15.0], "y": [-40.0, 10.0], "z": [0.0, 50.0]},
    "yaw_deg": 6.0,
    # Output sampling.
    "centerline_step_mm": 0.75,
    "mesh_segment_mm": 1.2,       # target edge length around a tube (sets circular segments)
    "mesh_segments": [12, 48],
    "cap_mm": 1.0,                # the closed top of the trachea lies this far above the root
    # The surface: "union" (exact cylinders and spheres, smooth) or "ct" (as a CT segmentation shows
    # the same tree: a voxel mask at a CT-like spacing with an irregular wall, through the marching
    # cubes that real masks go through, `io.mask_surface`). The tree is the same for both.
    "surface": {
        "kind": "union",
        "voxel_mm": [0.5, 0.75],            # ct: isotropic voxel size, drawn per patient (real masks: 0.46-0.75)
        "wall_noise": [0.03, 0.12],          # ct: wall displacement per unit of noise, in local radii (per patient)
        "noise_wavelength_mm": [6.0, 30.0],  # ct: wavelengths of the smooth random field
        "noise_terms": 32,
        "core": 0.6,                         # ct: within this many radii (and one voxel) of the centerline is always lumen
    },
}

SURFACES = ("union", "ct")


@dataclass
class _Seg:
    """One generated branch: a straight tube start -> end of radius r."""
    start: np.ndarray
    end: np.ndarray
    radius: float
    parent: int
    generation: int
    name: str
    points: np.ndarray  # [P] indices into the seed points (its territory)


# --- small geometry helpers --------------------------------------------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp(d: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """Unit component of v perpendicular to unit d, or None where v is (nearly) parallel to d."""
    w = v - np.dot(v, d) * d
    n = np.linalg.norm(w)
    return None if n < 1e-6 else w / n


def _any_perp(d: np.ndarray) -> np.ndarray:
    return _perp(d, np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))


def _turn(d: np.ndarray, towards: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotate unit d by angle_deg in the plane of (d, towards), towards `towards`."""
    a = np.radians(angle_deg)
    return np.cos(a) * d + np.sin(a) * towards


def _point_segment_dist(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """P: [M, 3], A, B: [S, 3] -> [M, S] distance from each point to each segment."""
    AB = B - A
    t = np.einsum("msk,sk->ms", P[:, None] - A[None], AB) / np.maximum(np.einsum("sk,sk->s", AB, AB), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    closest = A[None] + t[..., None] * AB[None]
    return np.linalg.norm(P[:, None] - closest, axis=-1)


def _frame(d: np.ndarray) -> np.ndarray:
    """[3, 3] rotation whose third column is unit d."""
    x = _any_perp(d)
    return np.stack([x, np.cross(d, x), d], axis=1)


# --- the lungs -----------------------------------------------------------------------------------

class _Lungs:
    """Two ellipsoids minus the mediastinum slab and the heart, in the un-rotated patient frame."""

    def __init__(self, conf: dict, carina: np.ndarray, rng: np.random.Generator):
        lc = conf["lungs"]
        self.mid_x = carina[0]
        self.half_width = lc["mediastinum_half_width_mm"]
        self.ell = {}
        for side in ("right", "left"):
            scale = np.exp(rng.normal(0.0, lc["scale_sd"], 3))
            self.ell[side] = (carina + np.asarray(lc[side]["center"]), np.asarray(lc[side]["semi_axes"]) * scale)
        self.heart_c = carina + np.asarray(lc["heart"]["center"])
        self.heart_r = lc["heart"]["radius"]

    def side_of(self, x: np.ndarray) -> np.ndarray:
        """x: [M, 3] -> [M] 0 outside, 1 right lung, 2 left lung, with a margin [M] or scalar (mm)."""
        return self.inside(x, 0.0)

    def inside(self, x: np.ndarray, margin) -> np.ndarray:
        x = np.atleast_2d(x)
        margin = np.broadcast_to(np.asarray(margin, dtype=float), len(x))
        out = np.zeros(len(x), dtype=np.int64)
        for k, side in enumerate(("right", "left"), start=1):
            c, ax = self.ell[side]
            shrunk = np.maximum(ax[None] - margin[:, None], 1e-3)
            ok = (((x - c) / shrunk) ** 2).sum(1) <= 1.0
            ok &= (x[:, 0] - self.mid_x) * (1 if side == "left" else -1) > self.half_width + margin
            if side == "left":
                ok &= np.linalg.norm(x - self.heart_c, axis=1) > self.heart_r + margin
            out[ok] = k
        return out

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """-> [P, 3] uniform seed points inside the lungs (n drawn in the bounding box)."""
        lo = np.min([c - a for c, a in self.ell.values()], axis=0)
        hi = np.max([c + a for c, a in self.ell.values()], axis=0)
        x = rng.uniform(lo, hi, size=(n, 3))
        return x[self.inside(x, 0.0) > 0]


# --- the tree ------------------------------------------------------------------------------------

def _morphometry(conf: dict, g: int) -> tuple[float, float, float]:
    """(diameter mm, length mm, angle deg) of generation g; past the table the last ratio repeats."""
    D, L, A = conf["horsfield_diameter_mm"], conf["horsfield_length_mm"], conf["horsfield_angle_deg"]
    def ext(v, i):
        return v[i] if i < len(v) else v[-1] * (v[-1] / v[-2]) ** (i - len(v) + 1)
    return ext(D, g), ext(L, g), (A[min(g - 1, len(A) - 1)] if g >= 1 else 0.0)


def _clipped_normal(rng, spec: dict) -> float:
    return float(np.clip(rng.normal(spec["mean"], spec["sd"]), spec["min"], spec["max"]))


def _grow(conf: dict, rng: np.random.Generator) -> tuple[list[_Seg], np.ndarray]:
    """-> (branches, seed points) in the un-rotated patient frame, trachea top at the origin."""
    segs: list[_Seg] = []
    tilt = np.radians(rng.normal(conf["trachea_tilt_deg"]["posterior"], conf["trachea_tilt_deg"]["sd"]))
    d0 = _unit(np.array([0.0, -np.sin(tilt), -np.cos(tilt)]))
    L0 = _clipped_normal(rng, conf["trachea_length_mm"])
    D0 = _clipped_normal(rng, conf["trachea_diameter_mm"])
    carina = L0 * d0
    segs.append(_Seg(np.zeros(3), carina, D0 / 2, -1, 0, "trachea", np.zeros(0, np.int64)))
    lungs = _Lungs(conf, carina, rng)
    pts = lungs.sample(conf["num_seed_points"], rng)
    side = lungs.side_of(pts)
    scale = float(np.exp(rng.normal(0.0, conf["patient_scale_sd"])))
    D1, L1, _ = _morphometry(conf, 1)

    # Main bronchi: fixed anatomy (angles from the tracheal axis, lateral and slightly posterior).
    post = np.radians(conf["main_posterior_deg"])
    for name, key, lateral, k in (("right main bronchus", "right_main", -1.0, 1),
                                  ("left main bronchus", "left_main", 1.0, 2)):
        mc = conf[key]
        ang = float(np.clip(rng.normal(mc["angle_deg"], mc["angle_sd"]), *mc["angle_range"]))
        towards = _perp(d0, np.array([lateral * np.cos(post), -np.sin(post), 0.0]))
        d = _turn(d0, towards, ang)
        L = L1 * mc["length_factor"] * scale * np.exp(rng.normal(0.0, conf["length_sigma"] / 2))
        D = min(D1 * mc["diameter_factor"] * scale * np.exp(rng.normal(0.0, conf["diameter_sigma"])), 0.9 * D0)
        segs.append(_Seg(carina, carina + L * d, D / 2, 0, 1, name, np.flatnonzero(side == k)))

    queue = [1, 2]
    while queue:
        i = queue.pop(0)
        if segs[i].generation >= conf["max_generation"] or len(segs[i].points) < 2 * conf["min_territory_points"]:
            continue
        kids = _split(conf, rng, segs, i, pts, lungs, scale)
        for kid in kids:
            segs.append(kid)
            queue.append(len(segs) - 1)
    return segs, pts


def _split(conf, rng, segs: list[_Seg], i: int, pts: np.ndarray, lungs: _Lungs, scale: float) -> list[_Seg]:
    """Two children of branch i (or none where no try fits)."""
    par = segs[i]
    P, d = par.end, _unit(par.end - par.start)
    terr = pts[par.points]
    lobe = conf["lobes"].get(par.name)
    if lobe is not None:  # anatomical split: the first `share` of points along the axis
        axis = _perp(d, np.asarray(lobe["axis"], float))
        order = np.argsort(-(terr @ axis))
        n1 = int(round(lobe["share"] * len(terr)))
        halves = [order[:n1], order[n1:]]
        names = lobe["children"]
        split = axis
    else:  # Tawhai: the plane through the branch and the territory's centroid
        g = _perp(d, terr.mean(0) - P)
        split = _perp(d, np.cross(d, g)) if g is not None else _any_perp(d)
        s = (terr - P) @ split
        halves = [np.flatnonzero(s >= 0), np.flatnonzero(s < 0)]
        names = ["", ""]
    # Children turn to opposite sides of the splitting plane, leaning towards the territory.
    bias = _perp(d, terr.mean(0) - P)
    bias = np.zeros(3) if bias is None else conf["territory_bias"] * bias
    if min(len(h) for h in halves) < conf["min_territory_points"]:
        return []
    g = par.generation + 1
    Dg, Lg, Ag = _morphometry(conf, g)
    shares = np.array([len(h) for h in halves], float) / len(terr)
    others = [j for j, s in enumerate(segs) if j != i and s.parent != i]  # parent and its children share P
    A = np.array([segs[j].start for j in others])
    B = np.array([segs[j].end for j in others])
    R = np.array([segs[j].radius for j in others])
    plan = []  # per child: (territory, name, turn direction, angle, radius, length)
    for h, share, name, sign in zip(halves, shares, names, (1.0, -1.0)):
        towards = _perp(d, sign * split + bias)
        f = float(np.clip(share, 0.25, 0.75))
        angle = Ag * 2.0 * (1.0 - f) * np.exp(rng.normal(0.0, conf["angle_sigma"]))
        D = min(Dg * scale * (2.0 * f) ** (1 / 3) * np.exp(rng.normal(0.0, conf["diameter_sigma"])),
                0.95 * 2 * par.radius)
        L = Lg * scale * np.exp(rng.normal(0.0, conf["length_sigma"]))
        plan.append((h, name, sign * split if towards is None else towards, angle, D / 2, L))
    min_len = conf["min_length_radii"] * par.radius
    for t in range(conf["tries"]):  # try the pair as sampled, then shorter, wider and re-aimed
        kids = []
        # Re-aim: rotate the branching plane about the parent by +-roll_step, +-2 roll_step, ...
        phi = np.radians(conf["roll_step_deg"] * ((t + 1) // 2) * (1 if t % 2 else -1))
        for h, name, towards, angle, r, L in plan:
            a = angle * (1.0 + conf["angle_grow"] * t) + (rng.uniform(-1, 1) * conf["angle_jitter_deg"] if t else 0.0)
            towards = np.cos(phi) * towards + np.sin(phi) * np.cross(d, towards)
            u = _unit(_turn(d, towards, min(a, 85.0)))
            length = max(L * conf["shrink"] ** t, min_len)
            end = P + length * u
            if g >= conf["containment_from_generation"] and lungs.inside(end, r)[0] == 0:
                break
            samples = P + u * np.linspace(0.0, length, max(2, int(np.ceil(length / 0.5)) + 1))[:, None]
            if len(others) and np.any(_point_segment_dist(samples, A, B) < r + R[None] + conf["clearance_margin_mm"]):
                break
            kids.append(_Seg(P, end, r, i, g, name, par.points[h]))
        if len(kids) < 2:
            continue
        # Siblings share P and merge near it (as real ones do); their distal ends must be apart.
        k1, k2 = kids
        gap = min(_point_segment_dist(k1.end[None], k2.start[None], k2.end[None])[0, 0],
                  _point_segment_dist(k2.end[None], k1.start[None], k1.end[None])[0, 0])
        if gap >= k1.radius + k2.radius + conf["clearance_margin_mm"]:
            return kids
    return []


# --- tree -> CenterlineTree, mesh -------------------------------------------------------------------

def _to_tree(segs: list[_Seg], step: float) -> CenterlineTree:
    points, radii, node_branch, edges, branches = [], [], [], [], []
    last_node: dict[int, int] = {}
    n = 0
    for b, s in enumerate(segs):
        k = max(1, int(np.ceil(np.linalg.norm(s.end - s.start) / step)))
        t = np.arange(0 if s.parent < 0 else 1, k + 1) / k  # the start node belongs to the parent
        p = s.start + t[:, None] * (s.end - s.start)
        nodes = list(range(n, n + len(p)))
        if s.parent >= 0:
            edges.append((last_node[s.parent], nodes[0]))
        edges += [(a, a + 1) for a in nodes[:-1]]
        points.append(p)
        radii.append(np.full(len(p), s.radius))
        node_branch.append(np.full(len(p), b))
        branches.append(Branch(b, s.parent, s.generation, nodes, s.name))
        last_node[b] = nodes[-1]
        n += len(p)
    return CenterlineTree(points=np.concatenate(points), radii=np.concatenate(radii),
                          edges=np.asarray(edges, dtype=np.int64), root=0,
                          node_branch=np.concatenate(node_branch).astype(np.int64), branches=branches)


def _mesh(segs: list[_Seg], conf: dict):
    """Union of a cylinder per branch and a sphere at each distal end -> watertight trimesh."""
    import manifold3d
    import trimesh

    lo, hi = conf["mesh_segments"]
    parts = []
    for s in segs:
        n = int(np.clip(round(2 * np.pi * s.radius / conf["mesh_segment_mm"]), lo, hi))
        v = s.end - s.start
        length = float(np.linalg.norm(v))
        start = s.start
        if s.parent < 0:  # the cap sits `cap_mm` above the root, so the root is strictly inside
            start = s.start - conf["cap_mm"] * v / length
            length += conf["cap_mm"]
        T = np.concatenate([_frame(v / np.linalg.norm(v)), start[:, None]], axis=1)  # [3, 4]
        parts.append(manifold3d.Manifold.cylinder(length, s.radius, s.radius, n).transform(T))
        parts.append(manifold3d.Manifold.sphere(s.radius, n).translate(tuple(s.end)))
    m = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add).to_mesh()
    # float32 vertices, as the PLY file stores them: the mesh in memory and on disk hash the same.
    return trimesh.Trimesh(np.asarray(m.vert_properties, dtype=np.float32)[:, :3].astype(np.float64),
                           np.asarray(m.tri_verts).astype(np.int64), process=False)


def _ct_mesh(segs: list[_Seg], conf: dict, rng: np.random.Generator):
    """The tree as a CT segmentation shows it -> watertight trimesh.

    Signed distance to the union of capsules (one per branch, radius r), plus a smooth random field
    times the local radius (folds and flattened lumens, as segmented walls have), thresholded on a
    voxel grid and surfaced by the marching cubes used for real masks: staircase and all."""
    import trimesh
    from scipy import ndimage

    from ..errors import AirwayError
    from .io import _clean_mesh, default_conf as io_conf, mask_surface_capped

    sc = conf["surface"]
    voxel = float(rng.uniform(*sc["voxel_mm"]))
    noise = float(rng.uniform(*sc["wall_noise"]))
    starts = np.array([s.start if s.parent >= 0 else
                       s.start - conf["cap_mm"] * _unit(s.end - s.start) for s in segs])
    ends = np.array([s.end for s in segs])
    radii = np.array([s.radius for s in segs])
    pad = radii.max() * (1 + 2 * noise) + 3 * voxel
    lo = np.minimum(starts, ends).min(0) - pad
    shape = np.ceil((np.maximum(starts, ends).max(0) + pad - lo) / voxel).astype(int) + 1
    # Per voxel: distance to the nearest capsule's wall (mm, < 0 inside) and that capsule's radius.
    sdf = np.full(shape, np.inf, np.float32)
    rad = np.zeros(shape, np.float32)
    reach = 1 + 2 * noise
    root_box = None
    for a, b, r, seg in zip(starts, ends, radii, segs):
        i0 = np.maximum(np.floor((np.minimum(a, b) - r * reach - voxel - lo) / voxel).astype(int), 0)
        i1 = np.minimum(np.ceil((np.maximum(a, b) + r * reach + voxel - lo) / voxel).astype(int) + 1, shape)
        box = tuple(slice(p, q) for p, q in zip(i0, i1))
        g = np.stack(np.meshgrid(*[lo[k] + voxel * np.arange(i0[k], i1[k]) for k in range(3)],
                                 indexing="ij"), -1)
        d = _point_segment_dist(g.reshape(-1, 3), a[None], b[None]).reshape(g.shape[:3]) - r
        closer = d < sdf[box]
        sdf[box] = np.where(closer, d, sdf[box])
        rad[box] = np.where(closer, r, rad[box])
        if seg.parent < 0:   # above the cap's plane is outside, as in the smooth airway (cut after the noise)
            root_box, above = box, (g - a) @ _unit(a - b) > 0
    # A sum of random plane waves, unit variance, clipped at 2 (so the wall moves at most
    # 2 * wall_noise radii and the centreline stays inside).
    near = np.flatnonzero(np.abs(sdf) < 2 * noise * rad + voxel)
    x = lo + voxel * np.stack(np.unravel_index(near, shape), -1)
    n = int(sc["noise_terms"])
    k = rng.normal(size=(n, 3))
    k *= (2 * np.pi / rng.uniform(*sc["noise_wavelength_mm"], n) / np.linalg.norm(k, axis=1))[:, None]
    field = np.cos(x @ k.T + rng.uniform(0, 2 * np.pi, n)).sum(1) * np.sqrt(2.0 / n)
    noisy = sdf.reshape(-1).copy()
    noisy[near] += noise * rad.reshape(-1)[near] * np.clip(field, -2, 2)
    # Near the axis is always lumen (at least a voxel wide, so thin branches stay connected): the
    # centreline is inside, and no branch of the tree is lost.
    mask = (noisy.reshape(shape) < 0) | (sdf + rad < np.maximum(sc["core"] * rad, voxel))
    mask[root_box] &= ~above
    labels, count = ndimage.label(mask)
    if count > 1:  # the noise can cut off a sliver of wall; a segmentation keeps one component
        mask = labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    mask = ndimage.binary_fill_holes(mask)  # nor does it leave air pockets in the wall
    affine = np.eye(4)
    affine[:3, :3] *= voxel
    affine[:3, 3] = lo
    # Every centreline point's voxel is lumen (the core above makes it so; checked, as the prior relies on it).
    pts = np.concatenate([a + np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / voxel) + 1))[:, None] * (b - a)
                          for a, b in zip([s.start for s in segs], ends)])
    ijk = np.clip(np.round((pts - lo) / voxel).astype(int), 0, shape - 1)
    if not mask[tuple(ijk.T)].all():
        raise GablError(f"the CT surface of this airway leaves {int((~mask[tuple(ijk.T)]).sum())} centreline points "
                        f"outside (voxel {voxel:.2f} mm)", "report it with the seed; use surface kind 'union' meanwhile")
    verts, faces, _ = mask_surface_capped(mask, affine, io_conf["mc_step"], io_conf["max_faces"])
    try:
        with warnings.catch_warnings():  # what the cleaning fixes is by design here (a corner-joined sliver)
            warnings.simplefilter("ignore")
            mesh, _ = _clean_mesh(trimesh.Trimesh(verts, faces, process=True), "procedural", [])  # as a real mask's
    except AirwayError as e:
        raise GablError(f"the CT surface of this procedural airway is not closed ({e.problem})",
                        "report it with the seed; use surface kind 'union' meanwhile") from None
    # float32 vertices, as the PLY file stores them: the mesh in memory and on disk hash the same.
    return trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64), mesh.faces,
                           process=False)


def generate_airway(seed: int, conf: dict | None = None) -> tuple["trimesh.Trimesh", CenterlineTree]:
    """A synthetic patient for `seed` -> (mesh: trimesh.Trimesh in mm, RAS, watertight, one
    component; tree: CenterlineTree, nodes every ~centerline_step_mm, rooted at the trachea top).

    conf: overrides of `default_conf` (nested dicts are merged one level deep)."""
    conf = merge_conf(conf)
    kind = conf["surface"]["kind"]
    if kind not in SURFACES:
        raise GablError(f"unknown procedural airway surface '{kind}'", f"use one of: {', '.join(SURFACES)}")
    rng = np.random.default_rng(int(seed))
    segs, _ = _grow(conf, rng)
    lo, hi = conf["size_scale"]
    if not 0 < lo <= hi:
        raise GablError(f"size_scale {lo}, {hi} is not a range of positive factors", "give LO,HI with 0 < LO <= HI")
    if (lo, hi) != (1.0, 1.0):   # about the trachea top (the origin here)
        k = float(np.random.default_rng([int(seed), 3]).uniform(lo, hi))
        for s in segs:
            s.start, s.end, s.radius = s.start * k, s.end * k, s.radius * k
    # Place the patient in a CT-like frame: small yaw, random offset of the trachea top.
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("z", rng.normal(0.0, conf["yaw_deg"]), degrees=True).as_matrix()
    o = conf["origin_mm"]
    t = np.array([rng.uniform(*o["x"]), rng.uniform(*o["y"]), rng.uniform(*o["z"])])
    for s in segs:
        s.start, s.end = R @ s.start + t, R @ s.end + t
    if kind == "ct":  # its own stream: the same seed gives the same tree for both surfaces
        mesh = _ct_mesh(segs, conf, np.random.default_rng([int(seed), 1]))
    else:
        mesh = _mesh(segs, conf)
    return mesh, _to_tree(segs, conf["centerline_step_mm"])


def merge_conf(conf: dict | None) -> dict:
    out = copy.deepcopy(default_conf)
    for k, v in (conf or {}).items():
        if k not in out:
            raise GablError(f"unknown procedural airway setting '{k}'",
                            f"use one of: {', '.join(default_conf)}")
        out[k] = {**out[k], **v} if isinstance(out[k], dict) and isinstance(v, dict) else v
    return out


# --- files and the CLI ---------------------------------------------------------------------------

def generated_meta(seed: int, conf: dict, mesh, tree: CenterlineTree) -> dict:
    """meta.json of a generated airway: its seed and conf (what makes it again), hash and summary."""
    from ..prior.bundle import mesh_sha256
    from .stats import tree_summary
    return {"version": FORMAT_VERSION, "kind": "procedural", "seed": int(seed), "units": "mm", "frame": "RAS",
            "sha256": mesh_sha256(mesh.vertices, mesh.faces), "conf": conf, "summary": tree_summary(tree),
            "faces": int(len(mesh.faces))}


def save_generated(out: str | Path, mesh, tree: CenterlineTree, meta: dict, overwrite: bool = False) -> Path:
    """Write DIR/{airway.ply, centerline.npz, meta.json} atomically (the folder appears whole)."""
    out = Path(out)
    with atomic_path(out, overwrite=overwrite) as tmp:
        tmp.mkdir()
        mesh.export(tmp / "airway.ply")
        np.savez_compressed(tmp / "centerline.npz", **tree.to_arrays(),
                            tree_meta=np.array(json.dumps(tree.meta())))
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    return out


def load_generated(path: str | Path) -> tuple["trimesh.Trimesh", CenterlineTree, dict]:
    """DIR written by `gabl airway generate` -> (mesh, tree, meta)."""
    import trimesh

    path = Path(path)
    missing = [f for f in ("airway.ply", "centerline.npz", "meta.json") if not (path / f).is_file()]
    if missing:
        raise GablError(f"{path} is not a generated airway folder (missing {', '.join(missing)})",
                        "make one with `gabl airway generate --seed S --out DIR`")
    with np.load(path / "centerline.npz") as z:
        arrays = {k: z[k] for k in z.files}
    tree = CenterlineTree.from_arrays(arrays, json.loads(str(arrays.pop("tree_meta"))))
    return trimesh.load(path / "airway.ply", process=False), tree, json.loads((path / "meta.json").read_text())


def _scale_range(text: str) -> list[float]:
    """'LO,HI' (or one factor) -> [LO, HI], 0 < LO <= HI; argparse turns the error into a usage message."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) == 1:
        v = v * 2
    if len(v) != 2 or not (0 < v[0] <= v[1] and np.isfinite(v[1])):
        raise argparse.ArgumentTypeError(f"'{text}' is not LO,HI with 0 < LO <= HI (e.g. 0.8,1.3)")
    return v


def add_generate_parser(subparsers) -> argparse.ArgumentParser:
    """`gabl airway generate`: for the airway CLI's subparsers."""
    from .io import seed_arg

    p = subparsers.add_parser("generate", help="a procedural airway (mesh + exact centerline) from a seed")
    p.add_argument("--seed", type=seed_arg, required=True, help="random seed (an integer >= 0): one seed, one patient")
    p.add_argument("--out", required=True, help="output folder (airway.ply, centerline.npz, meta.json)")
    p.add_argument("--generations", type=int, default=None,
                   help=f"deepest generation (default {default_conf['max_generation']})")
    p.add_argument("--surface", choices=SURFACES, default=default_conf["surface"]["kind"],
                   help="union: exact smooth tubes (default); ct: the same tree as a CT segmentation shows it "
                        "(voxel mask with an irregular wall, through marching cubes)")
    p.add_argument("--size-scale", type=_scale_range, default=None, metavar="LO,HI",
                   help="the whole patient times a factor drawn uniformly from LO..HI (default 1,1: as drawn)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=main_generate)
    return p


def main_generate(args: argparse.Namespace) -> int:
    if Path(args.out).exists() and not args.overwrite:
        raise GablError(f"{args.out} exists", "pass --overwrite to replace it, or choose another --out")
    gens = getattr(args, "generations", None)
    if gens is not None and not 1 <= gens <= 12:
        raise GablError(f"--generations {gens} is out of range", "use 1 to 12")
    over = {"surface": {"kind": getattr(args, "surface", None) or default_conf["surface"]["kind"]}}
    if gens is not None:
        over["max_generation"] = gens
    if getattr(args, "size_scale", None) is not None:
        over["size_scale"] = list(args.size_scale)
    conf = merge_conf(over)
    mesh, tree = generate_airway(args.seed, conf)
    meta = generated_meta(args.seed, conf, mesh, tree)
    save_generated(args.out, mesh, tree, meta, overwrite=args.overwrite)
    s = meta["summary"]
    print(f"wrote {args.out}: {len(mesh.faces)} faces, {len(tree.branches)} branches, {s['tips']} tips, "
          f"generations 0-{s['max_generation']}, trachea {s['trachea_length_mm']:.1f} mm x "
          f"{s['trachea_diameter_mm']:.1f} mm")
    return 0
