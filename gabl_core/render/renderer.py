"""Offscreen pyrender renderer: z-buffer depth in mm and lit RGB from a pose T_ct_cam (REP-103).

One EGL context renders colour and depth, each at its own size (and optionally from its own mesh):
two pyrender OffscreenRenderers in one process share the EGL display, and closing one ends both.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyrender
import trimesh
from pyrender.shader_program import ShaderProgramCache

from . import albedo as _albedo
from ..camera import Intrinsics
from ..errors import GablError

# pyrender cameras look down -z with y up (OpenGL); ours look down +z with y down (REP-103).
_GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])
# _FramebufferRenderer replaces private framebuffer code of exactly this pyrender (requirements.txt).
PYRENDER_VERSION = "0.1.45"
_POINT_LIGHT_FRAG = Path(__file__).with_name("shaders") / "mesh_point_light.frag"


class AlbedoPrimitive(pyrender.Primitive):
    """A pyrender.Primitive whose colour is `albedo`, evaluated per fragment by Renderer's shader.
    positions, normals: [V, 3]; texcoord_0: [V, 2] the ring coordinate (s mm, weight); indices: [F, 3]."""

    def __init__(self, *args, albedo: _albedo.ProceduralAlbedo, **kwargs):
        super().__init__(*args, **kwargs)
        self.albedo = albedo


class _ShaderCache(ShaderProgramCache):
    """pyrender's shader cache with its PBR mesh.frag swapped for shaders/mesh_point_light.frag
    (same formulas and output, half the per-pixel cost on llvmpipe) where that specialisation
    holds: metallic-roughness material with normals, no textures, no shadow maps. It has no
    directional or spot lights: only Renderer uses it, and its scene has one point light.
    For an AlbedoPrimitive (`procedural_albedo` set while its program is looked up) the shader computes
    its albedo per fragment; such a program is marked `procedural_albedo`."""

    procedural_albedo = False

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        d = dict(defines or {})
        if fragment_shader != "mesh.frag":
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, d)
        if "USE_METALLIC_MATERIAL" in d and "NORMAL_LOC" in d and not any(
                k.startswith("HAS_") or k.endswith("_SHADOWS") for k in d):
            fragment_shader = str(_POINT_LIGHT_FRAG)  # absolute: os.path.join keeps it
        elif self.procedural_albedo:
            raise GablError("a procedural albedo needs a metallic-roughness material with normals, no textures "
                            "and no shadows", "give the AlbedoPrimitive a MetallicRoughnessMaterial and no textures")
        if self.procedural_albedo and "TEXCOORD_0_LOC" not in d:
            raise GablError("an AlbedoPrimitive has no texcoord_0", "give it texcoord_0: [V, 2] the ring "
                            "coordinate (arc length mm, ring weight); zeros for no rings")
        if self.procedural_albedo:  # pyrender substitutes define names in the shader's text
            d.update(PROCEDURAL_ALBEDO=1, MAX_WAVES=_albedo.MAX_WAVES, MAX_VESSELS=_albedo.MAX_VESSELS,
                     SIGMA_PX=float(_albedo.SIGMA_PX), RING_BAND_MEAN=float(_albedo.RING_BAND_MEAN))
        program = super().get_program(vertex_shader, fragment_shader, geometry_shader, d)
        program.procedural_albedo = self.procedural_albedo
        return program


class _FramebufferRenderer(pyrender.renderer.Renderer):
    """pyrender 0.1.45's Renderer with its offscreen framebuffer setup (_configure_main_framebuffer,
    _delete_main_framebuffer) rewritten for two reasons:
    - the sample count is a parameter: pyrender hard-codes 4x multisampling, most of a small
      frame's cost on llvmpipe; with 0 every pixel is one sample at its centre;
    - one framebuffer pair is kept per viewport size, so one context renders 256x256 colour and
      64x64 depth in turn without pyrender reallocating its buffers on every size change.
    Its shaders come from _ShaderCache, and an AlbedoPrimitive's albedo is uploaded before it is drawn.
    pyrender's _read_main_framebuffer is kept: it blits the render target (`_main_fb_ms`, sampled
    `samples` times) into a single-sample one (`_main_fb`) and reads that."""

    def __init__(self, viewport_width: int, viewport_height: int, samples: int):
        super().__init__(viewport_width, viewport_height)
        self.samples = samples
        self._program_cache = _ShaderCache()
        self._fbs: dict[tuple[int, int], tuple[int, ...]] = {}  # (w, h) -> (fb, cb, db, fb_ms, cb_ms, db_ms)

    def _get_primitive_program(self, primitive, flags, program_flags):
        self._program_cache.procedural_albedo = isinstance(primitive, AlbedoPrimitive)
        try:
            return super()._get_primitive_program(primitive, flags, program_flags)
        finally:
            self._program_cache.procedural_albedo = False

    def _bind_and_draw_primitive(self, primitive, pose, program, flags):
        if getattr(program, "procedural_albedo", False):
            primitive.albedo.set_uniforms(program._program_id)
        super()._bind_and_draw_primitive(primitive, pose, program, flags)

    @staticmethod
    def _new_framebuffer(width: int, height: int, samples: int) -> tuple[int, int, int]:
        from OpenGL import GL

        cb, db = GL.glGenRenderbuffers(2)
        for rb, fmt in ((cb, GL.GL_RGBA), (db, GL.GL_DEPTH_COMPONENT24)):
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
            if samples:
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, width, height)
            else:
                GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, width, height)
        fb = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db)
        return fb, cb, db

    def _configure_main_framebuffer(self) -> None:
        key = (self.viewport_width, self.viewport_height)
        if key not in self._fbs:
            self._fbs[key] = (*self._new_framebuffer(*key, 0), *self._new_framebuffer(*key, self.samples))
        (self._main_fb, self._main_cb, self._main_db,
         self._main_fb_ms, self._main_cb_ms, self._main_db_ms) = self._fbs[key]
        self._main_fb_dims = key

    def _delete_main_framebuffer(self) -> None:
        from OpenGL import GL

        for fb, cb, db, fb_ms, cb_ms, db_ms in self._fbs.values():
            GL.glDeleteFramebuffers(2, [fb, fb_ms])
            GL.glDeleteRenderbuffers(4, [cb, db, cb_ms, db_ms])
        self._fbs.clear()
        self._main_fb = self._main_cb = self._main_db = None
        self._main_fb_ms = self._main_cb_ms = self._main_db_ms = None
        self._main_fb_dims = (None, None)


class Renderer:
    """Renders one airway from many poses. Not thread-safe: one per process.

    mesh: a trimesh (its visual is used for RGB) or a ready pyrender.Mesh.
    light_intensity: of a point light at the tip (pyrender point lights fall off as 1/d^2).
    inside: the camera is inside the lumen. Airway meshes are oriented outwards (airway.io), so the
    wall the camera sees is back-facing: pyrender would cull it and light it from behind. With
    inside=True a trimesh is rendered with its faces flipped (copy; the caller's mesh is untouched).
    depth_mesh, depth_intrinsics: what render_depth draws and at which size (default: mesh and
    intrinsics), e.g. a decimated mesh at the prior's depth size.
    samples: multisamples per pixel of colour (and render()'s depth); 0 = one at the pixel centre
    (aliased edges; the simulator blurs, adds noise and JPEG anyway), 4 = pyrender's default.
    """

    def __init__(self, mesh: trimesh.Trimesh | pyrender.Mesh, intrinsics: Intrinsics,
                 znear: float = 0.2, zfar: float = 1000.0, light_intensity: float = 30.0,
                 ambient: float = 0.0, smooth: bool = False, inside: bool = True,
                 depth_mesh: trimesh.Trimesh | pyrender.Mesh | None = None,
                 depth_intrinsics: Intrinsics | None = None, samples: int = 0):
        if pyrender.__version__ != PYRENDER_VERSION:
            raise GablError(f"pyrender {pyrender.__version__} is installed; gabl_core.render overrides "
                            f"framebuffer internals of pyrender {PYRENDER_VERSION}",
                            f"pip install pyrender=={PYRENDER_VERSION} (as pinned in requirements.txt)")
        self.intrinsics = intrinsics
        self.depth_intrinsics = intrinsics if depth_intrinsics is None else depth_intrinsics
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 255], ambient_light=[ambient] * 3)
        self.mesh = self._add_mesh(mesh, smooth, inside)
        self.depth_mesh = self.mesh if depth_mesh is None else self._add_mesh(depth_mesh, smooth, inside)
        # pyrender puts the principal point at window coordinate (cx, cy) (x right, y up, pixel i
        # spans [i, i+1)); ours (Intrinsics, OpenCV) puts pixel i's centre at i, y down.
        self._cc_color = (intrinsics.cx + 0.5, intrinsics.cy + 0.5)  # colour: resolved at pixel centres
        self._cc_depth: tuple[float, float] | None = None             # depth: see _depth_principal_point
        self.camera = pyrender.IntrinsicsCamera(intrinsics.fx, intrinsics.fy, *self._cc_color,
                                                znear=znear, zfar=zfar)
        self.cam_node = self.scene.add(self.camera, pose=np.eye(4))
        self.light = pyrender.PointLight(color=np.ones(3), intensity=light_intensity)
        self.light_node = self.scene.add(self.light, pose=np.eye(4))
        self._r = pyrender.OffscreenRenderer(intrinsics.width, intrinsics.height)
        # pyrender's Renderer holds no GL objects before its first render: swap in ours.
        self._r._renderer = _FramebufferRenderer(intrinsics.width, intrinsics.height, samples)

    def _add_mesh(self, mesh: trimesh.Trimesh | pyrender.Mesh, smooth: bool, inside: bool) -> pyrender.Mesh:
        if isinstance(mesh, trimesh.Trimesh) and inside:
            mesh = mesh.copy()
            mesh.invert()
        pm = mesh if isinstance(mesh, pyrender.Mesh) else pyrender.Mesh.from_trimesh(mesh, smooth=smooth)
        self.scene.add(pm)
        return pm

    def _setup(self, T_ct_cam: np.ndarray, K: Intrinsics, cc: tuple[float, float], mesh: pyrender.Mesh) -> None:
        """Camera at T_ct_cam with intrinsics K (principal point cc in pyrender's window convention),
        only `mesh` visible."""
        T_gl = np.asarray(T_ct_cam, dtype=np.float64) @ _GL_FROM_OPTICAL
        self.scene.set_pose(self.cam_node, T_gl)
        self.scene.set_pose(self.light_node, T_gl)
        self.camera.fx, self.camera.fy = K.fx, K.fy
        self.camera.cx, self.camera.cy = cc
        self._r.viewport_width, self._r.viewport_height = K.width, K.height
        self.mesh.is_visible = mesh is self.mesh
        self.depth_mesh.is_visible = mesh is self.depth_mesh

    def _depth_principal_point(self) -> tuple[float, float]:
        """pyrender resolves depth with a nearest blit, which keeps multisample 0, not the pixel
        centre (on llvmpipe at 4x, 1/8 px left, 3/8 px down: at 64x64 that is up to millimetres on
        walls seen at grazing angles). Ask the driver where sample 0 lies (the centre without
        multisampling) and shift the principal point so that depth pixel (u, v) is the ray through (u, v)."""
        from OpenGL import GL

        self._r._platform.make_current()
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._r._renderer._main_fb_ms)  # the depth size's
        sx = sy = 0.5
        if GL.glGetIntegerv(GL.GL_SAMPLES):
            pos = (GL.GLfloat * 2)()
            GL.glGetMultisamplefv(GL.GL_SAMPLE_POSITION, 0, pos)
            sx, sy = float(pos[0]), float(pos[1])  # in [0, 1] of the pixel, from its lower-left corner
        self._r._platform.make_uncurrent()
        # Sample 0 of our pixel (u, v) is at window (u + sx, H - 1 - v + sy).
        return self.depth_intrinsics.cx + sx, self.depth_intrinsics.cy + 1.0 - sy

    def render_depth(self, T_ct_cam: np.ndarray) -> np.ndarray:
        """-> depth [h, w] float32 at depth_intrinsics, z-buffer depth along the optical axis in mm,
        0 where nothing is hit, sampled exactly at the pixel centres' rays (Intrinsics.rays())."""
        # pyrender culls back faces in DEPTH_ONLY passes whatever the flags (SKIP_CULL_FACES only
        # acts with materials): the depth mesh must face the camera, as colour's (inside=True).
        flags = pyrender.RenderFlags.DEPTH_ONLY
        if self._cc_depth is None:
            self._setup(T_ct_cam, self.depth_intrinsics, self._cc_color, self.depth_mesh)
            self._r.render(self.scene, flags=flags)  # creates the depth size's framebuffers
            self._cc_depth = self._depth_principal_point()
        self._setup(T_ct_cam, self.depth_intrinsics, self._cc_depth, self.depth_mesh)
        return self._r.render(self.scene, flags=flags).astype(np.float32)

    def render(self, T_ct_cam: np.ndarray, flags: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """-> (rgb [H, W, 3] uint8, depth [H, W] float32 mm) at intrinsics, from mesh. The colour
        is resolved at pixel centres; this depth is multisample 0's (exact with samples=0; use
        render_depth for exact depth either way)."""
        self._setup(T_ct_cam, self.intrinsics, self._cc_color, self.mesh)
        rgb, depth = self._r.render(self.scene, flags=flags)
        return rgb[..., :3].copy(), depth.astype(np.float32)

    def close(self) -> None:
        self._r.delete()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
