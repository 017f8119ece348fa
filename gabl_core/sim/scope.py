"""The virtual scope: renders poses of one airway into camera frames (RGB with camera effects)
and z-buffer depth at the prior's depth size. One per process (it holds an EGL renderer; close it
before another renderer in the process is made)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from tqdm import tqdm

from ..airway.tree import CenterlineTree
from ..camera import Intrinsics
from .appearance import Appearance, AppearanceConf, render_mesh_for
from .camera_effects import CameraEffects, EffectsConf


@dataclass(frozen=True)
class ScopeConf:
    max_render_faces: int = 60_000   # llvmpipe cost grows with faces: decimate the depth mesh above this
    max_edge_mm: float = 4.0         # then split longer edges: the shading normals and ring coordinate are per vertex
    # Decimation tolerances tried in turn (mm): the rendered surface stays within this of the mesh.
    simplify_tolerance_mm: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.3)
    samples: int = 0                 # multisampling of colour (0 = none: 4x made a frame 1.7x slower on
                                     # llvmpipe, and the camera effects blur and add noise anyway)
    znear_mm: float = 0.2
    zfar_mm: float = 500.0
    effects: EffectsConf = field(default_factory=EffectsConf)
    appearance: AppearanceConf = field(default_factory=AppearanceConf)


def _trimesh(m) -> trimesh.Trimesh:
    out = m.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(out.tri_verts).astype(np.int64), process=False)


def render_geometry(mesh: trimesh.Trimesh, conf: ScopeConf) -> tuple[trimesh.Trimesh, trimesh.Trimesh, float]:
    """The meshes to render: error-bounded decimation (manifold3d simplify) to at most
    conf.max_render_faces where the tolerances allow, for depth only, and the whole surface with
    edges split to <= conf.max_edge_mm for colour (long thin triangles would smear the per-vertex
    normals and ring coordinate; splitting does not move the surface; the albedo itself is per fragment).
    The colour mesh is never decimated: a decimated one (0.3 mm for the large CT trees) lost the
    fine texture and terraces, so a tree's size changed how its wall looks, and the depth network
    saw those tracheas too near (docs/model.md, "The depth match").
    -> (depth mesh, colour mesh, decimation tolerance used in mm, 0 when not decimated)."""
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                            tri_verts=np.asarray(mesh.faces, np.uint32)))
    if m.status() != manifold3d.Error.NoError:  # not a valid manifold: render it as it is
        return mesh, mesh, 0.0
    tol, depth = 0.0, m
    if len(mesh.faces) > conf.max_render_faces:
        for tol in conf.simplify_tolerance_mm:
            depth = m.simplify(tol)
            if depth.num_tri() <= conf.max_render_faces:
                break
    return _trimesh(depth), _trimesh(m.refine_to_length(conf.max_edge_mm)), tol


class VirtualScope:
    """Renders videos of one airway. rgb intrinsics at the simulator size; depth intrinsics at the
    prior's depth size. One renderer (one EGL context, made on first use) draws both, depth from the
    decimated mesh and colour from the refined one; close() it (or use `with`) when done."""

    def __init__(self, mesh: trimesh.Trimesh, tree: CenterlineTree, intrinsics: Intrinsics,
                 depth_intrinsics: Intrinsics, appearance: Appearance, fps: float = 30.0,
                 conf: ScopeConf = ScopeConf()):
        self.conf, self.appearance, self.fps, self.tree = conf, appearance, fps, tree
        self.intrinsics, self.depth_intrinsics = intrinsics, depth_intrinsics
        self.depth_mesh, self.mesh, self.tolerance_mm = render_geometry(mesh, conf)
        self._renderer = None

    def _r(self):
        if self._renderer is None:
            from ..render.renderer import Renderer

            a = self.appearance
            pm = render_mesh_for(self.mesh, self.tree, a, self.conf.appearance)
            self._renderer = Renderer(pm, self.intrinsics, znear=self.conf.znear_mm, zfar=self.conf.zfar_mm,
                                      light_intensity=a.light_intensity, depth_mesh=self.depth_mesh,
                                      depth_intrinsics=self.depth_intrinsics, samples=self.conf.samples)
        return self._renderer

    def depth(self, poses: np.ndarray, progress: bool = False) -> np.ndarray:
        """poses: [N, 4, 4] -> depth [N, h, w] float32 mm (z-buffer, 0 where nothing is hit)."""
        r = self._r()
        out = np.empty((len(poses), self.depth_intrinsics.height, self.depth_intrinsics.width), np.float32)
        for i in tqdm(range(len(poses)), desc="depth", unit="frame", disable=not progress, leave=False):
            out[i] = r.render_depth(poses[i])
        return out

    def rgb(self, poses: np.ndarray, seed: int, progress: bool = False) -> np.ndarray:
        """poses: [N, 4, 4] (one video, in order) -> rgb [N, H, W, 3] uint8 with camera effects."""
        a, K, r = self.appearance, self.intrinsics, self._r()
        effects = CameraEffects(K, self.fps, a.gain, a.noise_std, a.jpeg_quality, seed, self.conf.effects)
        out = np.empty((len(poses), K.height, K.width, 3), np.uint8)
        for i in tqdm(range(len(poses)), desc="rgb", unit="frame", disable=not progress, leave=False):
            rgb, depth = r.render(poses[i])
            out[i] = effects(rgb, depth, poses[i - 1] if i else None, poses[i])
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "VirtualScope":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
