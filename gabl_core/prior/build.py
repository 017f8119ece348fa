"""Build a prior bundle: centerline -> canonical frame -> anchors -> anchor depth maps."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from tqdm import tqdm

from ..airway.tree import CenterlineTree
from ..camera import Intrinsics
from ..errors import AirwayError, ModelError
from .anchors import AnchorConf, expand_views, make_anchors, view_rotations
from .bundle import PriorBundle, mesh_sha256

DEFAULT_DEPTH_SIZE = 64  # the shipped model's anchor depth size (docs/architecture.md)


@dataclass(frozen=True)
class PriorConf:
    anchors: AnchorConf = field(default_factory=AnchorConf)
    depth_size: tuple[int, int] = (DEFAULT_DEPTH_SIZE, DEFAULT_DEPTH_SIZE)  # (h, w) of the anchor depth maps
    intrinsics: Intrinsics | None = None  # at depth_size; None = Intrinsics.snrlab() scaled to it
    progress: bool = True                 # tqdm bars for the long stages
    znear_mm: float = 0.05                # near clip: anchors in thin bronchi sit ~0.2 mm from the wall

    def camera(self) -> Intrinsics:
        h, w = self.depth_size
        intr = self.intrinsics or Intrinsics.snrlab().scaled(w, h)
        if (intr.height, intr.width) != (h, w):
            raise ModelError(f"depth intrinsics are for {intr.width}x{intr.height}, not the depth size {w}x{h}",
                             "pass intrinsics at the depth size")
        return intr


def depth_camera_from_model(model_dir: str | Path) -> tuple[tuple[int, int], Intrinsics]:
    """Read `depth_size` ("h,w") and `depth_intrinsics` (JSON) from MODEL_DIR/anchor_encoder.onnx's metadata."""
    import onnx  # only with --model

    path = Path(model_dir) / "anchor_encoder.onnx"
    if not path.is_file():
        raise ModelError(f"{path} does not exist", "pass --model the folder written by `gabl export`")
    try:
        props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    except Exception as e:  # noqa: BLE001 - any parse failure means the same to the user
        raise ModelError(f"{path} is not a readable ONNX model ({type(e).__name__})",
                         "re-export it with `gabl export`") from None
    try:
        h, w = (int(v) for v in props["depth_size"].split(","))
        intr = Intrinsics.from_dict(json.loads(props["depth_intrinsics"]))
    except (KeyError, ValueError) as e:
        raise ModelError(f"{path} lacks valid depth_size/depth_intrinsics metadata ({e})",
                         "re-export it with this version's `gabl export`") from None
    return (h, w), intr


def render_depths(mesh: trimesh.Trimesh, poses: np.ndarray, intrinsics: Intrinsics,
                  progress: bool = True, znear_mm: float = PriorConf.znear_mm) -> np.ndarray:
    """poses: [K, 4, 4] T_ct_cam -> depths [K, h, w] float32 mm (z-buffer, 0 where nothing is hit)."""
    from ..render.renderer import Renderer  # pyrender/EGL only when rendering

    out = np.empty((len(poses), intrinsics.height, intrinsics.width), dtype=np.float32)
    with Renderer(mesh, intrinsics, znear=znear_mm, zfar=2000.0) as r:
        for i, T in enumerate(tqdm(poses, desc="anchor depth maps", unit="map", disable=not progress, leave=False)):
            out[i] = r.render_depth(T)
    return out


SURFACE_DENSITY_PER_MM2 = 2.0   # the wall alignment fits to the nearest sample's plane: ~0.7 mm apart


def surface_samples(mesh: trimesh.Trimesh, density_per_mm2: float = SURFACE_DENSITY_PER_MM2,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The airway's surface as the wall alignment reads it (runtime/wall_align.py): points drawn by area
    (density per mm^2; a mesh's own vertices would leave gaps tens of mm wide on a CAD or procedural mesh's long
    triangles, and crowd a marching-cubes one), with the vertex normals interpolated at each point (smooth where
    the triangles are not). Seeded: the same mesh gives the same samples -> (points [P, 3], unit normals [P, 3]),
    float32."""
    n = max(1, int(np.ceil(density_per_mm2 * mesh.area)))
    points, faces, bary = trimesh.sample.sample_surface(mesh, n, return_barycentric=True, seed=seed)
    normals = np.einsum("nk,nkj->nj", bary, mesh.vertex_normals[mesh.faces[faces]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return points.astype(np.float32), normals.astype(np.float32)


def build_prior(airway: Any, conf: PriorConf = PriorConf(), tree: CenterlineTree | None = None,
                timings: dict[str, float] | None = None, source: dict | None = None) -> PriorBundle:
    """An airway -> its PriorBundle.

    airway: an `Airway` (gabl_core.airway.io: .mesh in mm, .sha256, .frame, .name) or a bare
    trimesh in mm; tree: its centerline when known exactly (procedural airways), else extracted
    (needs an Airway). timings, when given, receives seconds per stage: centerline, canonical,
    anchors, render, total. source: entries that override the bundle's source record (name, frame).
    """
    t0 = time.perf_counter()
    timings = {} if timings is None else timings
    mesh = airway if isinstance(airway, trimesh.Trimesh) else getattr(airway, "mesh", None)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise AirwayError("the airway has no surface mesh", "load it with `gabl airway` first")
    intr = conf.camera()

    t = time.perf_counter()
    if tree is None:
        if isinstance(airway, trimesh.Trimesh):
            raise AirwayError("a bare mesh needs its centerline tree", "pass tree=, or load the file with load_airway")
        from ..airway.centerline import extract_centerline
        tree = extract_centerline(airway)
    timings["centerline"] = time.perf_counter() - t

    t = time.perf_counter()
    from ..airway.canonical import canonical_from_ct
    canonical = np.asarray(canonical_from_ct(tree), dtype=np.float64)
    timings["canonical"] = time.perf_counter() - t

    t = time.perf_counter()
    nodes, edges, poses, roll = make_anchors(tree, conf.anchors)
    view_sets = len(view_rotations(conf.anchors.views))     # validates the rings too
    if view_sets > 1:
        poses, edges = expand_views(poses, edges, conf.anchors.views)
        nodes, roll = np.tile(nodes, view_sets), np.tile(roll, view_sets)
    timings["anchors"] = time.perf_counter() - t

    t = time.perf_counter()
    depths = render_depths(mesh, poses, intr, conf.progress, conf.znear_mm)
    timings["render"] = time.perf_counter() - t

    sha = getattr(airway, "sha256", None) or mesh_sha256(mesh.vertices, mesh.faces)
    source = {"name": str(getattr(airway, "name", "") or ""), "sha256": sha,
              "frame": str(getattr(airway, "frame", "unknown") or "unknown"), "units": "mm",
              "anchors": {"num_anchors": conf.anchors.num_anchors, "max_spacing_mm": conf.anchors.max_spacing_mm,
                          "look_ahead_mm": conf.anchors.look_ahead_mm,
                          "seed": conf.anchors.seed, "views": [list(v) for v in conf.anchors.views]},
              **(source or {})}
    bundle = PriorBundle(tree=tree, anchor_positions=tree.points[nodes].astype(np.float64), anchor_poses=poses,
                         anchor_roll=roll, anchor_node=nodes, anchor_edges=edges, anchor_depths=depths,
                         intrinsics=intr, canonical_from_ct=canonical, source=source, view_sets=view_sets,
                         **dict(zip(("surface_points", "surface_normals"), surface_samples(mesh))))
    timings["total"] = time.perf_counter() - t0
    return bundle
