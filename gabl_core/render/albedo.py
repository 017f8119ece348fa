"""A procedural albedo evaluated per fragment (shaders/mesh_point_light.frag, PROCEDURAL_ALBEDO).

The wall's colour is a function of the surface point, not of the mesh: sums of cosines of the world
position (a mottled texture, and smooth fields whose zero crossings are thin vessel lines) and bands
in a per-vertex coordinate interpolated over the faces (the cartilage rings' arc length). Per-vertex
colours made how the wall looks depend on the vertex spacing: 4 mm faces in smooth airways and
0.5 mm in CT meshes gave two looks of the same appearance, and the depth network read that
sharpness as depth (docs/model.md, "The depth match").

Each cosine is filtered to the pixel (a Gaussian pixel of SIGMA_PX): its amplitude falls with how fast
its phase moves across the pixel, so a texture finer than the pixels fades to its mean instead of
aliasing, at any mesh resolution and distance. `albedo` is the unfiltered reference the tests hold
the shader to.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIGMA_PX = 0.5            # the pixel filter's standard deviation (pixels)
MAX_WAVES = 96            # uniform array size in the shader (texture + vessel waves)
MAX_VESSELS = 4
RING_BAND_MEAN = 0.328913  # mean over a period of clip(1.6 cos(x) - 0.3, 0, 1): a ring band seen from afar


@dataclass(frozen=True)
class ProceduralAlbedo:
    """waves: [W, 4] wave vector (rad/mm) and phase (rad); amps: [W].
    Waves [0, n_texture) sum to the texture field t, albedo = base (1 + texture_strength tanh t).
    Waves [n_texture + i n_vessel, ...) sum to vessel field f_i, drawn as a line
    vessel_weights[i] exp(-(f_i / vessel_width)^2) blended towards vessel_rgb.
    Rings: band(s) = clip(1.6 cos(ring_frequency s) - 0.3, 0, 1) of the primitive's texcoord u = s (mm),
    blended towards ring_rgb by ring_strength band(s) v, texcoord v in [0, 1] (1 where rings are)."""
    base_rgb: np.ndarray
    texture_strength: float
    waves: np.ndarray
    amps: np.ndarray
    n_texture: int
    n_vessel: int          # waves per vessel field
    vessel_weights: np.ndarray
    vessel_width: float
    ring_frequency: float
    ring_strength: float
    vessel_rgb: tuple[float, float, float] = (0.45, 0.05, 0.08)
    ring_rgb: tuple[float, float, float] = (0.95, 0.8, 0.75)

    def __post_init__(self):
        if len(self.waves) > MAX_WAVES or len(self.vessel_weights) > MAX_VESSELS:
            raise ValueError(f"{len(self.waves)} waves and {len(self.vessel_weights)} vessel fields; the shader "
                             f"holds {MAX_WAVES} and {MAX_VESSELS}")
        if len(self.waves) != self.n_texture + self.n_vessel * len(self.vessel_weights):
            raise ValueError("waves must be n_texture + n_vessel per vessel field")
        if len(self.amps) != len(self.waves):
            raise ValueError(f"{len(self.amps)} amps for {len(self.waves)} waves")

    def albedo(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """xyz: [N, 3] mm, uv: [N, 2] ring coordinate -> unfiltered albedo [N, 3] in [0, 1]."""
        c = np.cos(xyz @ self.waves[:, :3].T + self.waves[:, 3]) * self.amps  # [N, W]
        t = c[:, :self.n_texture].sum(1)
        rgb = self.base_rgb[None] * (1.0 + self.texture_strength * np.tanh(t))[:, None]
        band = np.clip(1.6 * np.cos(self.ring_frequency * uv[:, 0]) - 0.3, 0, 1)
        ring = (self.ring_strength * band * uv[:, 1])[:, None]
        rgb = rgb * (1 - ring) + np.asarray(self.ring_rgb)[None] * ring
        for i, w in enumerate(self.vessel_weights):
            lo = self.n_texture + i * self.n_vessel
            f = c[:, lo:lo + self.n_vessel].sum(1)
            line = (w * np.exp(-(f / self.vessel_width) ** 2))[:, None]
            rgb = rgb * (1 - line) + np.asarray(self.vessel_rgb)[None] * line
        return np.clip(rgb, 0, 1)

    def set_uniforms(self, program_id: int) -> None:
        """Upload to the bound program (raw GL: pyrender's set_uniform has no arrays)."""
        from OpenGL import GL

        def loc(name: str) -> int:
            return GL.glGetUniformLocation(program_id, name)

        GL.glUniform3fv(loc("albedo_base"), 1, np.asarray(self.base_rgb, np.float32))
        GL.glUniform1f(loc("texture_strength"), float(self.texture_strength))
        GL.glUniform1i(loc("n_texture_waves"), int(self.n_texture))
        GL.glUniform4fv(loc("waves"), len(self.waves), np.ascontiguousarray(self.waves, np.float32))
        GL.glUniform1fv(loc("amps"), len(self.amps), np.ascontiguousarray(self.amps, np.float32))
        GL.glUniform1i(loc("n_vessels"), len(self.vessel_weights))
        GL.glUniform1i(loc("n_vessel_waves"), int(self.n_vessel))
        if len(self.vessel_weights):
            GL.glUniform1fv(loc("vessel_weights"), len(self.vessel_weights),
                            np.asarray(self.vessel_weights, np.float32))
        GL.glUniform1f(loc("vessel_width"), float(self.vessel_width))
        GL.glUniform3fv(loc("vessel_rgb"), 1, np.asarray(self.vessel_rgb, np.float32))
        GL.glUniform1f(loc("ring_frequency"), float(self.ring_frequency))
        GL.glUniform1f(loc("ring_strength"), float(self.ring_strength))
        GL.glUniform3fv(loc("ring_rgb"), 1, np.asarray(self.ring_rgb, np.float32))


