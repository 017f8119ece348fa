"""Mucosa appearance of the airway wall, randomised per case (domain randomisation).

The wall's albedo is a function of the surface point, evaluated per fragment (gabl_core.render.albedo):
a pink-red base (hue and saturation drawn per case), a smooth procedural texture, dark-red vessels
(zero crossings of smooth random fields), and cartilage rings in the trachea and main bronchi (bands
in arc length along the nearest centerline branch, carried per vertex). The
material is wet (low roughness, a little metallic: specular highlights from the tip light).
"""
from __future__ import annotations

import colorsys
from dataclasses import asdict, dataclass, replace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..airway.tree import CenterlineTree
from ..render.albedo import ProceduralAlbedo


@dataclass(frozen=True)
class AppearanceConf:
    """Ranges (lo, hi) each case's appearance is drawn from uniformly; the plain numbers are settings."""
    hue_deg: tuple[float, float] = (-6.0, 6.0)            # base hue (0 = red, 8 = orange-pink)
    saturation: tuple[float, float] = (0.55, 0.75)
    value: tuple[float, float] = (0.75, 0.95)
    texture_scale_mm: tuple[float, float] = (1.5, 5.0)     # wavelength of the mottled texture
    texture_strength: tuple[float, float] = (0.08, 0.22)
    vessel_density: tuple[float, float] = (0.6, 2.0)       # vessel fields per case (fractional = partial)
    vessel_scale_mm: tuple[float, float] = (6.0, 14.0)     # wavelength of the vessel paths
    vessel_width: tuple[float, float] = (0.03, 0.08)       # width of a vessel (in units of the field)
    vessel_strength: tuple[float, float] = (0.35, 0.7)
    ring_spacing_mm: tuple[float, float] = (3.5, 5.0)      # tracheal cartilage ring spacing
    ring_strength: tuple[float, float] = (0.12, 0.3)
    ring_max_generation: int = 1                           # trachea (0) and main bronchi (1)
    # Gaussian sigma (mm) of the smoothing of each branch's centerline before the rings are laid along it
    # (ring_axis): a CT skeleton wiggles by a voxel or two, a cartilage ring does not. 0 = the raw centerline.
    ring_axis_smoothing_mm: float = 5.0
    light_intensity: tuple[float, float] = (60.0, 160.0)     # tip point light (pyrender, 1/d^2 falloff)
    roughness: tuple[float, float] = (0.25, 0.5)
    metallic: tuple[float, float] = (0.0, 0.15)
    gain: tuple[float, float] = (0.85, 1.15)               # camera gain on top of auto-exposure
    noise_std: tuple[float, float] = (0.005, 0.02)         # sensor noise (fraction of full scale)
    jpeg_quality: tuple[int, int] = (60, 95)
    normal_smoothing_mm: float = 0.75                      # Gaussian sigma of the shading normals' average (smooth_normals)


@dataclass
class Appearance:
    """One case's concrete appearance (stored in meta.json)."""
    hue_deg: float
    saturation: float
    value: float
    texture_scale_mm: float
    texture_strength: float
    vessel_density: float
    vessel_scale_mm: float
    vessel_width: float
    vessel_strength: float
    ring_spacing_mm: float
    ring_strength: float
    light_intensity: float
    roughness: float
    metallic: float
    gain: float
    noise_std: float
    jpeg_quality: int
    seed: int

    def to_dict(self) -> dict:
        return asdict(self)


def sample_appearance(seed: int, conf: AppearanceConf = AppearanceConf()) -> Appearance:
    rng = np.random.default_rng(seed)
    vals = {}
    for name, rng_ in asdict(conf).items():
        if not isinstance(rng_, tuple):     # settings, not ranges drawn per case
            continue
        lo, hi = rng_
        vals[name] = int(rng.integers(lo, hi + 1)) if isinstance(lo, int) else float(rng.uniform(lo, hi))
    return Appearance(**vals, seed=int(seed))


def _waves(rng: np.random.Generator, wavelength: float, k: int, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """k random plane waves of a smooth field of about unit variance (times gain) ->
    (waves [k, 4]: wave vector rad/mm, phase; amps [k])."""
    dirs = rng.standard_normal((k, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = 2 * np.pi / (wavelength * rng.uniform(0.6, 1.6, k))
    phase = rng.uniform(0, 2 * np.pi, k)
    return np.concatenate([dirs * freq[:, None], phase[:, None]], 1), np.full(k, gain * np.sqrt(2.0 / k))


def mucosa_albedo(app: Appearance) -> ProceduralAlbedo:
    """The wall's albedo as a function of the surface point (gabl_core.render.albedo): a mottled texture
    (two octaves), cartilage rings, and vessel lines where smooth wiggled fields cross zero."""
    rng = np.random.default_rng(app.seed + 7919)
    parts = [_waves(rng, app.texture_scale_mm, 16), _waves(rng, app.texture_scale_mm / 2.5, 16, 0.5)]
    n_fields = int(np.ceil(app.vessel_density))
    for _ in range(n_fields):
        parts += [_waves(rng, app.vessel_scale_mm, 8), _waves(rng, app.vessel_scale_mm / 3, 8, 0.3)]  # + wiggle
    weights = [min(app.vessel_density - i, 1.0) * app.vessel_strength for i in range(n_fields)]
    base = np.array(colorsys.hsv_to_rgb((app.hue_deg % 360) / 360.0, app.saturation, app.value))
    return ProceduralAlbedo(base_rgb=base, texture_strength=app.texture_strength,
                            waves=np.concatenate([w for w, _ in parts]), amps=np.concatenate([a for _, a in parts]),
                            n_texture=32, n_vessel=16, vessel_weights=np.asarray(weights),
                            vessel_width=app.vessel_width, ring_frequency=2 * np.pi / app.ring_spacing_mm,
                            ring_strength=app.ring_strength)


def _branch_segments(tree: CenterlineTree) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per node n: (prev [N], next [N], s [N]): the node before n on its branch (the branch's parent node for
    its first node; n itself at the root), the node after it (-1 at the branch's end), and n's arc length from
    the start of its branch (mm)."""
    N = len(tree.points)
    prev, nxt, s = np.arange(N), np.full(N, -1), np.zeros(N)
    parent = tree.parent_of()
    for b in tree.branches:
        p = parent[b.nodes[0]] if parent[b.nodes[0]] >= 0 else b.nodes[0]
        acc = 0.0
        for n in b.nodes:
            acc += float(np.linalg.norm(tree.points[n] - tree.points[p]))
            prev[n], s[n] = p, acc
            if p != n and tree.node_branch[p] == tree.node_branch[n]:
                nxt[p] = n
            p = n
    return prev, nxt, s


def ring_axis(tree: CenterlineTree, sigma_mm: float) -> np.ndarray:
    """-> [N, 3] the centerline the rings are laid along: per branch (from its parent's last node to its own
    last node), the nodes' departure from the chord between its ends smoothed along it (Gaussian, sigma_mm),
    its ends kept. A CT skeleton's voxel wiggle (on the real test airways 0.2-0.4 mm RMS off this axis, its
    steps tilted 9-13 deg: scripts/probes/skeleton_wiggle.py) tilted and bunched the rings (3.5-5 mm apart); a
    bowed trachea keeps its cm-scale bow, and a straight branch (every procedural one) stays where it is."""
    from scipy.ndimage import gaussian_filter1d

    P = np.asarray(tree.points, np.float64)
    out = P.copy()
    if sigma_mm <= 0:
        return out
    parent = tree.parent_of()
    for b in tree.branches:
        chain = ([parent[b.nodes[0]]] if parent[b.nodes[0]] >= 0 else []) + list(b.nodes)
        if len(chain) < 4:
            continue
        x = P[chain]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))]
        t = (arc / max(arc[-1], 1e-12))[:, None]
        chord = x[0] + t * (x[-1] - x[0])
        sigma = sigma_mm / max(arc[-1] / (len(x) - 1), 1e-6)     # in nodes
        m = int(np.ceil(4 * sigma))
        # padded by point reflection about each end (the departure is 0 there), so that a bow's slope at the
        # ends is kept and not pulled to 0 as zero padding would
        dev = np.pad(x - chord, ((m, m), (0, 0)), mode="reflect", reflect_type="odd")
        dev = gaussian_filter1d(dev, sigma, axis=0, mode="nearest")[m:-m]
        dev -= dev[0] + t * (dev[-1] - dev[0])
        out[b.nodes] = (chord + dev)[len(chain) - len(b.nodes):]
        out[chain[0]], out[chain[-1]] = P[chain[0]], P[chain[-1]]   # bit-exact ends: branches still meet
    return out


def ring_coordinates(mesh: trimesh.Trimesh, tree: CenterlineTree,
                     conf: AppearanceConf = AppearanceConf()) -> np.ndarray:
    """-> [V, 2] per vertex: arc length along its branch (mm), and 1 where that branch has cartilage rings
    (generation <= conf.ring_max_generation), else 0. The arc length is the vertex's projection onto the
    nearer of the two centerline segments at its nearest node, so it is continuous along the wall: a node's
    own value (nodes are 0.75 mm apart, rings 3.5-5 mm) would step the rings on fine meshes and not on coarse.
    The centerline is the smoothed one of ring_axis (conf.ring_axis_smoothing_mm)."""
    uv = np.zeros((len(mesh.vertices), 2))
    if not tree.branches:
        return uv
    tree = replace(tree, points=ring_axis(tree, conf.ring_axis_smoothing_mm))
    x = np.asarray(mesh.vertices, np.float64)
    node = cKDTree(tree.points).query(x)[1]
    prev, nxt, s = _branch_segments(tree)
    P = tree.points

    def along(a: np.ndarray, b: np.ndarray, sa: np.ndarray, sb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projection of x onto segment a-b -> (arc length there, distance)."""
        d = P[b] - P[a]
        t = np.clip(np.einsum("ij,ij->i", x - P[a], d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0, 1)
        return sa + t * (sb - sa), np.linalg.norm(P[a] + t[:, None] * d - x, axis=1)

    p = prev[node]
    s_before, d_before = along(p, node, s[node] - np.linalg.norm(P[node] - P[p], axis=1), s[node])
    n2 = np.where(nxt[node] >= 0, nxt[node], node)
    s_after, d_after = along(node, n2, s[node], s[n2])
    uv[:, 0] = np.where(d_after < d_before, s_after, s_before)
    gen = np.array([b.generation for b in tree.branches])[tree.node_branch[node]]
    uv[:, 1] = gen <= conf.ring_max_generation
    return uv


def smooth_normals(mesh: trimesh.Trimesh, sigma_mm: float) -> np.ndarray:
    """-> [V, 3] unit shading normals: the vertex normals averaged over the surface with Gaussian weights of
    sigma_mm (within 3 sigma), each neighbour weighted by its area and only where it faces the same way (not the
    opposite wall of a thin bronchus). The voxel terraces of CT masks shade smoothly. The normals are smoothed,
    not the surface: Taubin smoothing of the positions folded the tubes' long thin faces, and their normals,
    turned from the light, drew black seams. In mm, so a mesh's vertex spacing does not set how far it reaches."""
    import scipy.sparse as sp

    n0 = np.asarray(mesh.vertex_normals, np.float64)
    x = np.asarray(mesh.vertices, np.float64)
    V = len(x)
    area = np.zeros(V)
    np.add.at(area, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    if sigma_mm <= 0:
        return n0
    ij = cKDTree(x).query_pairs(3.0 * sigma_mm, output_type="ndarray")
    i, j = np.r_[ij[:, 0], ij[:, 1], np.arange(V)], np.r_[ij[:, 1], ij[:, 0], np.arange(V)]
    w = (np.exp(-np.sum((x[i] - x[j]) ** 2, axis=1) / (2 * sigma_mm ** 2)) * area[j]
         * np.clip(np.einsum("ij,ij->i", n0[i], n0[j]), 0, None))
    n = sp.csr_matrix((w, (i, j)), shape=(V, V)) @ n0
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render_mesh_for(mesh: trimesh.Trimesh, tree: CenterlineTree, app: Appearance,
                    conf: AppearanceConf = AppearanceConf()):
    """-> a pyrender.Mesh of the airway seen from inside: faces turned to the lumen, its albedo
    (mucosa_albedo) evaluated per fragment, with a wet metallic-roughness material."""
    import pyrender

    from ..render.renderer import AlbedoPrimitive

    inner = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)  # normals into the lumen
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=app.metallic,
        roughnessFactor=app.roughness, doubleSided=False)  # faces point into the lumen
    prim = AlbedoPrimitive(positions=inner.vertices.astype(np.float32),
                           normals=smooth_normals(inner, conf.normal_smoothing_mm).astype(np.float32),
                           texcoord_0=ring_coordinates(mesh, tree, conf).astype(np.float32),
                           indices=inner.faces.astype(np.uint32), material=material, albedo=mucosa_albedo(app))
    return pyrender.Mesh([prim])
