"""Offscreen pyrender renderer: z-buffer depth in mm and lit RGB from a pose T_ct_cam (REP-103)."""
from __future__ import annotations


import numpy as np
import pyrender
import trimesh

from ..camera import Intrinsics

# pyrender cameras look down -z with y up (OpenGL); ours look down +z with y down (REP-103).
_GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


class Renderer:
    """Renders one airway mesh from many poses. Not thread-safe: one per process.

    mesh: a trimesh (its visual is used for RGB) or a ready pyrender.Mesh.
    light_intensity: of a point light at the tip (pyrender point lights fall off as 1/d^2).
    inside: the camera is inside the lumen. Airway meshes are oriented outwards (airway.io), so the
    wall the camera sees is back-facing: pyrender would cull it and light it from behind. With
    inside=True a trimesh is rendered with its faces flipped (copy; the caller's mesh is untouched).
    """

    def __init__(self, mesh: trimesh.Trimesh | pyrender.Mesh, intrinsics: Intrinsics,
                 znear: float = 0.2, zfar: float = 1000.0, light_intensity: float = 30.0,
                 ambient: float = 0.0, smooth: bool = False, inside: bool = True):
        self.intrinsics = intrinsics
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 255], ambient_light=[ambient] * 3)
        if isinstance(mesh, trimesh.Trimesh) and inside:
            mesh = mesh.copy()
            mesh.invert()
        pm = mesh if isinstance(mesh, pyrender.Mesh) else pyrender.Mesh.from_trimesh(mesh, smooth=smooth)
        self.mesh_node = self.scene.add(pm)
        # pyrender puts the principal point at window coordinate (cx, cy) (x right, y up, pixel i
        # spans [i, i+1)); ours (Intrinsics, OpenCV) puts pixel i's centre at i, y down.
        self._cc_color = (intrinsics.cx + 0.5, intrinsics.cy + 0.5)  # colour: MSAA-resolved at pixel centres
        self._cc_depth: tuple[float, float] | None = None             # depth: see _depth_principal_point
        cam = pyrender.IntrinsicsCamera(intrinsics.fx, intrinsics.fy, *self._cc_color, znear=znear, zfar=zfar)
        self.camera = cam
        self.cam_node = self.scene.add(cam, pose=np.eye(4))
        self.light = pyrender.PointLight(color=np.ones(3), intensity=light_intensity)
        self.light_node = self.scene.add(self.light, pose=np.eye(4))
        self._r = pyrender.OffscreenRenderer(intrinsics.width, intrinsics.height)

    def _place(self, T_ct_cam: np.ndarray) -> None:
        T_gl = np.asarray(T_ct_cam, dtype=np.float64) @ _GL_FROM_OPTICAL
        self.scene.set_pose(self.cam_node, T_gl)
        self.scene.set_pose(self.light_node, T_gl)

    def _depth_principal_point(self) -> tuple[float, float]:
        """pyrender renders into a 4x multisample buffer and resolves depth with a nearest blit,
        which keeps sample 0, not the pixel centre (on llvmpipe 1/8 px left, 3/8 px down: at 64x64
        that is up to millimetres on walls seen at grazing angles). Ask the driver where sample 0
        lies and shift the principal point so that depth pixel (u, v) is the ray through (u, v)."""
        from OpenGL import GL

        self._r._platform.make_current()
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._r._renderer._main_fb_ms)
        pos = (GL.GLfloat * 2)()
        GL.glGetMultisamplefv(GL.GL_SAMPLE_POSITION, 0, pos)
        sx, sy = float(pos[0]), float(pos[1])  # in [0, 1] of the pixel, from its lower-left corner
        # Sample 0 of our pixel (u, v) is at window (u + sx, H - 1 - v + sy).
        return self.intrinsics.cx + sx, self.intrinsics.cy + 1.0 - sy

    def render_depth(self, T_ct_cam: np.ndarray) -> np.ndarray:
        """-> depth [H, W] float32, z-buffer depth along the optical axis in mm, 0 where nothing is hit,
        sampled exactly at the pixel centres' rays (Intrinsics.rays())."""
        # Depth ignores orientation: the nearest surface either way (robust to inconsistent winding).
        flags = pyrender.RenderFlags.DEPTH_ONLY | pyrender.RenderFlags.SKIP_CULL_FACES
        if self._cc_depth is None:
            self._r.render(self.scene, flags=flags)  # creates the framebuffers
            self._cc_depth = self._depth_principal_point()
        self.camera.cx, self.camera.cy = self._cc_depth
        self._place(T_ct_cam)
        depth = self._r.render(self.scene, flags=flags)
        return depth.astype(np.float32)

    def render(self, T_ct_cam: np.ndarray, flags: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """-> (rgb [H, W, 3] uint8, depth [H, W] float32 mm). The colour is resolved at pixel
        centres; this depth is multisample 0's (use render_depth for exact depth)."""
        self.camera.cx, self.camera.cy = self._cc_color
        self._place(T_ct_cam)
        rgb, depth = self._r.render(self.scene, flags=flags)
        return rgb[..., :3].copy(), depth.astype(np.float32)

    def close(self) -> None:
        self._r.delete()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
