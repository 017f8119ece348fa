"""Mucosa appearance of the airway wall, randomised per case (domain randomisation).

The wall is coloured per vertex: a pink-red base (hue and saturation drawn per case), a smooth
procedural texture, dark-red vessels (zero crossings of smooth random fields), and cartilage rings
in the trachea and main bronchi (bands in arc length along the nearest centerline branch). The
material is wet (low roughness, a little metallic: specular highlights from the tip light).
"""
from __future__ import annotations

import colorsys
from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..airway.tree import CenterlineTree


@dataclass(frozen=True)
class AppearanceConf:
    """Ranges (lo, hi) each case's appearance is drawn from uniformly."""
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
    light_intensity: tuple[float, float] = (60.0, 160.0)     # tip point light (pyrender, 1/d^2 falloff)
    roughness: tuple[float, float] = (0.25, 0.5)
    metallic: tuple[float, float] = (0.0, 0.15)
    gain: tuple[float, float] = (0.85, 1.15)               # camera gain on top of auto-exposure
    noise_std: tuple[float, float] = (0.005, 0.02)         # sensor noise (fraction of full scale)
    jpeg_quality: tuple[int, int] = (60, 95)
    normal_smoothing_iterations: int = 10                  # Taubin smoothing of the shading normals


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
        if name in ("ring_max_generation", "normal_smoothing_iterations"):
            continue
        lo, hi = rng_
        vals[name] = int(rng.integers(lo, hi + 1)) if isinstance(lo, int) else float(rng.uniform(lo, hi))
    return Appearance(**vals, seed=int(seed))


def _fourier_field(xyz: np.ndarray, rng: np.random.Generator, wavelength: float, k: int = 16) -> np.ndarray:
    """A smooth random scalar field at points xyz: [V, 3] -> [V], about unit variance."""
    dirs = rng.standard_normal((k, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = 2 * np.pi / (wavelength * rng.uniform(0.6, 1.6, k))
    phase = rng.uniform(0, 2 * np.pi, k)
    return np.cos(xyz @ (dirs * freq[:, None]).T + phase).sum(axis=1) * np.sqrt(2.0 / k)


def _branch_arclength(tree: CenterlineTree) -> np.ndarray:
    """[N] arc length of each centerline node from the start of its branch (mm)."""
    s = np.zeros(len(tree.points))
    parent = tree.parent_of()
    for b in tree.branches:
        prev = parent[b.nodes[0]] if parent[b.nodes[0]] >= 0 else b.nodes[0]
        acc = 0.0
        for n in b.nodes:
            acc += float(np.linalg.norm(tree.points[n] - tree.points[prev]))
            s[n] = acc
            prev = n
    return s


def mucosa_colors(mesh: trimesh.Trimesh, tree: CenterlineTree, app: Appearance,
                  conf: AppearanceConf = AppearanceConf()) -> np.ndarray:
    """-> vertex colours [V, 4] uint8 for mesh."""
    rng = np.random.default_rng(app.seed + 7919)
    xyz = mesh.vertices
    base = np.array(colorsys.hsv_to_rgb((app.hue_deg % 360) / 360.0, app.saturation, app.value))
    tex = np.tanh(_fourier_field(xyz, rng, app.texture_scale_mm)
                  + 0.5 * _fourier_field(xyz, rng, app.texture_scale_mm / 2.5))
    rgb = base[None] * (1.0 + app.texture_strength * tex)[:, None]

    # Cartilage rings: paler bands across the trachea and main bronchi.
    if tree.branches:
        node = cKDTree(tree.points).query(xyz)[1]
        gen = np.array([b.generation for b in tree.branches])[tree.node_branch[node]]
        s = _branch_arclength(tree)[node]
        band = np.clip(np.cos(2 * np.pi * s / app.ring_spacing_mm) * 1.6 - 0.3, 0, 1)
        ring = app.ring_strength * band * (gen <= conf.ring_max_generation)
        rgb = rgb * (1 - ring[:, None]) + np.array([0.95, 0.8, 0.75])[None] * ring[:, None]

    # Vessels: thin dark-red lines where smooth fields cross zero.
    vessel_rgb = np.array([0.45, 0.05, 0.08])
    n_fields = int(np.ceil(app.vessel_density))
    for i in range(n_fields):
        amount = min(app.vessel_density - i, 1.0)
        f = _fourier_field(xyz, rng, app.vessel_scale_mm, k=8)
        f += 0.3 * _fourier_field(xyz, rng, app.vessel_scale_mm / 3, k=8)  # wiggle
        line = np.exp(-(f / app.vessel_width) ** 2) * amount * app.vessel_strength
        rgb = rgb * (1 - line[:, None]) + vessel_rgb[None] * line[:, None]
    rgba = np.concatenate([np.clip(rgb, 0, 1), np.ones((len(xyz), 1))], axis=1)
    return (rgba * 255).round().astype(np.uint8)


def render_mesh_for(mesh: trimesh.Trimesh, tree: CenterlineTree, app: Appearance,
                    conf: AppearanceConf = AppearanceConf()):
    """-> a pyrender.Mesh of the airway seen from inside: faces turned to the lumen, coloured,
    with a wet metallic-roughness material."""
    import pyrender

    inner = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)  # normals into the lumen
    # Shade with the normals of a smoothed copy (voxel terraces of CT masks, cylinder facets) while
    # the positions, and so the depth, stay exact.
    smooth = trimesh.smoothing.filter_taubin(inner.copy(), iterations=conf.normal_smoothing_iterations)
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=app.metallic,
        roughnessFactor=app.roughness, doubleSided=False)  # faces point into the lumen
    # Built by hand: pyrender.Mesh.from_trimesh drops vertex colours when a material is given.
    prim = pyrender.Primitive(positions=inner.vertices.astype(np.float32),
                              normals=smooth.vertex_normals.astype(np.float32),
                              color_0=mucosa_colors(mesh, tree, app, conf)[:, :3].astype(np.float32) / 255.0,  # RGB: RGBA takes pyrender's slow blended path
                              indices=inner.faces.astype(np.uint32), material=material)
    return pyrender.Mesh([prim])
