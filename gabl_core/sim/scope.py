"""The virtual scope: renders poses of one airway into camera frames (RGB with camera effects)
and z-buffer depth at the prior's depth size. One per process (it holds two EGL renderers)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from ..airway.tree import CenterlineTree
from ..camera import Intrinsics
from .appearance import Appearance, AppearanceConf, render_mesh_for
from .camera_effects import CameraEffects, EffectsConf


@dataclass(frozen=True)
class ScopeConf:
    max_render_faces: int = 60_000   # llvmpipe cost grows with faces: decimate above this
    max_edge_mm: float = 2.5         # then split longer edges: vertex colours and normals need density
    # Decimation tolerances tried in turn (mm): the rendered surface stays within this of the mesh.
    simplify_tolerance_mm: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.3)
    znear_mm: float = 0.2
    zfar_mm: float = 500.0
    effects: EffectsConf = field(default_factory=EffectsConf)
    appearance: AppearanceConf = field(default_factory=AppearanceConf)


def render_geometry(mesh: trimesh.Trimesh, conf: ScopeConf) -> tuple[trimesh.Trimesh, float]:
    """The mesh to render: error-bounded decimation (manifold3d simplify) to at most
    conf.max_render_faces where the tolerances allow, then edges split to <= conf.max_edge_mm
    (long thin triangles would smear vertex colours and normals).
    -> (mesh, decimation tolerance used in mm, 0 when not decimated)."""
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                            tri_verts=np.asarray(mesh.faces, np.uint32)))
    if m.status() != manifold3d.Error.NoError:  # not a valid manifold: render it as it is
        return mesh, 0.0
    tol = 0.0
    if len(mesh.faces) > conf.max_render_faces:
        for tol in conf.simplify_tolerance_mm:
            s = m.simplify(tol)
            if s.num_tri() <= conf.max_render_faces:
                break
        m = s
    out = m.refine_to_length(conf.max_edge_mm).to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(out.tri_verts).astype(np.int64), process=False), tol


class VirtualScope:
    """rgb intrinsics at the simulator size; depth intrinsics at the prior's depth size."""

    def __init__(self, mesh: trimesh.Trimesh, tree: CenterlineTree, intrinsics: Intrinsics,
                 depth_intrinsics: Intrinsics, appearance: Appearance, fps: float = 30.0,
                 conf: ScopeConf = ScopeConf()):
        from ..render.renderer import Renderer

        self.conf, self.appearance, self.fps = conf, appearance, fps
        self.mesh, self.tolerance_mm = render_geometry(mesh, conf)
        self.rgb = Renderer(render_mesh_for(self.mesh, tree, appearance, conf.appearance), intrinsics,
                            znear=conf.znear_mm, zfar=conf.zfar_mm, light_intensity=appearance.light_intensity)
        # Depth at the prior's size from a second camera in the same scene and context: two pyrender
        # OffscreenRenderers in one process share the EGL display, and closing one terminates it.
        import pyrender

        Kd = depth_intrinsics
        self.depth_intrinsics = Kd
        self._depth_cam = pyrender.IntrinsicsCamera(Kd.fx, Kd.fy, Kd.cx, Kd.cy, znear=conf.znear_mm,
                                                    zfar=conf.zfar_mm)
        self.reset(appearance.seed)

    def reset(self, seed: int) -> None:
        """Start a new video (auto-gain and noise state)."""
        a = self.appearance
        self.effects = CameraEffects(self.rgb.intrinsics, self.fps, a.gain, a.noise_std, a.jpeg_quality,
                                     seed, self.conf.effects)
        self._prev = None

    def frame(self, T_ct_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (rgb [H, W, 3] uint8 with camera effects, depth [h, w] float32 mm at the depth size)."""
        rgb, depth_full = self.rgb.render(T_ct_cam)
        out = self.effects(rgb, depth_full, self._prev, T_ct_cam)
        self._prev = T_ct_cam
        return out, self._render_depth_small()

    def _render_depth_small(self) -> np.ndarray:
        """Depth [h, w] float32 mm at the depth intrinsics, from the pose last placed."""
        import pyrender

        r, node, Kd = self.rgb._r, self.rgb.cam_node, self.depth_intrinsics
        main = node.camera
        size = (r.viewport_width, r.viewport_height)
        node.camera, r.viewport_width, r.viewport_height = self._depth_cam, Kd.width, Kd.height
        try:
            depth = r.render(self.rgb.scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
        finally:
            node.camera, (r.viewport_width, r.viewport_height) = main, size
        return depth.astype(np.float32)

    def close(self) -> None:
        self.rgb.close()
