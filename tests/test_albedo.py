"""The per-fragment wall albedo (gabl_core.render.albedo, shaders/mesh_point_light.frag): the shader
computes the reference formula, fades what is finer than a pixel, and the wall looks the same
whatever the mesh's vertex spacing."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

SIZE = 96


def _tube(edge_mm: float):
    """A tube of radius 5 mm along z, faces and normals turned into the lumen, edges <= edge_mm."""
    import trimesh

    m = trimesh.creation.cylinder(radius=5.0, height=40.0, sections=48)
    keep = np.abs(m.face_normals[:, 2]) < 0.5   # no caps
    m = trimesh.Trimesh(m.vertices, m.faces[keep], process=True)
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, edge_mm)
    normals = -np.concatenate([v[:, :2], np.zeros((len(v), 1))], 1) / np.linalg.norm(v[:, :2], axis=1, keepdims=True)
    return v, f[:, ::-1], normals


def _albedo(seed: int = 3, **kw):
    from gabl_core.sim.appearance import mucosa_albedo, sample_appearance

    a = sample_appearance(seed)
    return replace(mucosa_albedo(replace(a, vessel_width=0.08, vessel_density=1.5)), **kw)


def _white(albedo):
    return replace(albedo, base_rgb=np.ones(3), texture_strength=0.0, ring_strength=0.0,
                   vessel_weights=np.zeros_like(albedo.vessel_weights))


def _render(v, f, n, uv, albedos, T, K, intensity=40.0):
    """-> per albedo: (linear colour [H, W, 3], depth [H, W])."""
    import pyrender

    from gabl_core.render.renderer import AlbedoPrimitive, Renderer

    out = []
    for alb in albedos:
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0] * 4, metallicFactor=0.0, roughnessFactor=0.9)
        prim = AlbedoPrimitive(positions=v.astype(np.float32), normals=n.astype(np.float32),
                               texcoord_0=uv.astype(np.float32), indices=f.astype(np.uint32), material=mat, albedo=alb)
        with Renderer(pyrender.Mesh([prim]), K, light_intensity=intensity) as r:
            rgb, depth = r.render(T)
        out.append(((rgb.astype(np.float64) / 255.0) ** 2.2, depth))
    return out


def _look_at_wall(distance_mm: float) -> np.ndarray:
    """Camera on the tube's axis side, looking along +x at the wall (optical frame: z forward, y down)."""
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])  # x_cam = -y, y_cam = -z, z_cam = +x
    T[:3, 3] = [5.0 - distance_mm, 0, 0]
    return T


def _world_points(depth, T, K):
    rays = K.rays()                                          # [H, W, 3] unit
    return (rays / rays[..., 2:] * depth[..., None]) @ T[:3, :3].T + T[:3, 3]


def test_the_shader_computes_the_reference_albedo():
    """Colour over a white render of the same wall = the albedo at each pixel's surface point."""
    from gabl_core.camera import Intrinsics

    K = Intrinsics.snrlab().scaled(SIZE)
    v, f, n = _tube(1.0)
    uv = np.column_stack([v[:, 2], np.ones(len(v))])         # rings along z, everywhere
    alb = _albedo()
    T = _look_at_wall(4.0)
    (c, depth), (w, _) = _render(v, f, n, uv, [alb, _white(alb)], T, K)
    ok = (depth > 0) & (w.min(-1) > 0.15)                    # lit: 8-bit steps small against the signal
    assert ok.mean() > 0.5
    got = (c / np.maximum(w, 1e-6))[ok]
    p = _world_points(depth, T, K)[ok]
    want = alb.albedo(p, np.column_stack([p[:, 2], np.ones(len(p))]))
    err = np.abs(got - want)
    assert want.std(0).max() > 0.05                          # the albedo varies over the view
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.04, (np.median(err), np.percentile(err, 95))


def test_what_is_finer_than_a_pixel_fades_to_its_mean():
    """The texture 15 times finer (0.1-0.3 mm waves) seen from 25 mm (0.4 mm a pixel) renders as an
    even wall at its mean, not as aliasing noise, while at its own scale it shows in full."""
    from gabl_core.camera import Intrinsics

    K = Intrinsics.snrlab().scaled(SIZE)
    v, f, n = _tube(2.0)
    v = v * np.array([6.0, 6.0, 1.0])                        # radius 30 mm
    T = _look_at_wall(25.0)
    T[:3, 3] = [5.0, 0, 0]
    spread = {}
    for scale in (1.0, 15.0):
        alb = _albedo(waves=_albedo().waves * np.array([scale, scale, scale, 1.0]),
                      vessel_weights=np.zeros(2), ring_strength=0.0)
        (c, depth), (w, _) = _render(v, f, n, np.zeros((len(v), 2)), [alb, _white(alb)], T, K, intensity=2000.0)
        ok = (depth > 0) & (w.min(-1) > 0.3)
        assert ok.mean() > 0.5
        got = (c / np.maximum(w, 1e-6))[ok][:, 0]
        want = alb.albedo(_world_points(depth, T, K)[ok], np.zeros((int(ok.sum()), 2)))[:, 0]
        spread[scale] = got.std() / want.std()
        assert abs(got.mean() - want.mean()) < 0.1 * want.std()
    assert spread[1.0] > 0.9 and spread[15.0] < 0.35, spread  # what is left is mostly 8-bit steps


def test_the_wall_looks_the_same_whatever_the_vertex_spacing():
    """The defect this fixed: per-vertex colours on 4 mm faces and on 0.5 mm faces were two looks of one
    appearance. A procedural airway rendered as the simulator renders it (render_mesh_for: albedo, rings,
    normals), once from its mesh split to 4 mm edges and once to 1 mm, gives the same frames."""
    from gabl_core.airway.procedural import generate_airway
    from gabl_core.camera import Intrinsics
    from gabl_core.render.renderer import Renderer
    from gabl_core.sim.appearance import render_mesh_for, sample_appearance
    from gabl_core.sim.scope import ScopeConf, render_geometry
    from gabl_core.sim.trajectory import LumenClearance, sample_trajectory

    mesh, tree = generate_airway(3)
    poses = sample_trajectory(tree, LumenClearance(mesh), 90, 3).poses[::15]
    K = Intrinsics.snrlab().scaled(SIZE)
    a = sample_appearance(5)
    frames = []
    for edge in (4.0, 1.0):
        _, colour, _ = render_geometry(mesh, ScopeConf(max_edge_mm=edge))
        with Renderer(render_mesh_for(colour, tree, a), K, light_intensity=a.light_intensity) as r:
            frames.append(np.stack([r.render(T)[0] for T in poses]).astype(float))
    assert frames[0].std() > 10                                # a textured, lit wall
    err = np.abs(frames[0] - frames[1])
    # per-vertex colours (the old way, same normals): mean 2.1, 99th percentile 12 grey levels
    assert err.mean() < 0.5 and np.percentile(err, 99) < 4, (err.mean(), np.percentile(err, 99))


def test_a_procedural_albedo_needs_the_point_light_shader():
    """The albedo lives only in gabl_core's shader: a material pyrender's own PBR shader would take
    (here a base colour texture) is refused with what to do."""
    import pyrender

    from gabl_core.camera import Intrinsics
    from gabl_core.errors import GablError
    from gabl_core.render.renderer import AlbedoPrimitive, Renderer

    v, f, n = _tube(4.0)
    tex = pyrender.Texture(source=np.full((2, 2, 3), 200, np.uint8), source_channels="RGB")
    mat = pyrender.MetallicRoughnessMaterial(baseColorTexture=tex)
    prim = AlbedoPrimitive(positions=v.astype(np.float32), normals=n.astype(np.float32),
                           texcoord_0=np.zeros((len(v), 2), np.float32), indices=f.astype(np.uint32),
                           material=mat, albedo=_albedo())
    with Renderer(pyrender.Mesh([prim]), Intrinsics.snrlab().scaled(32)) as r:
        with pytest.raises(GablError, match="procedural albedo needs"):
            r.render(_look_at_wall(4.0))


def test_smoothed_normals_never_turn_away_from_the_wall():
    """The shading normals of a procedural tube tree (long thin faces after refinement) stay on their faces'
    side: Taubin smoothing of the positions folded some faces, turning 4.6% of the corner normals past 90 degrees
    from their face, some all the way round (which drew black seams). What is left is at the branch junctions'
    creases, where a vertex normal averages faces on both sides (plain vertex normals reach -0.51 there)."""
    from gabl_core.airway.procedural import generate_airway
    from gabl_core.sim.appearance import AppearanceConf, smooth_normals
    from gabl_core.sim.scope import ScopeConf, render_geometry

    mesh, _ = generate_airway(3)
    _, colour, _ = render_geometry(mesh, ScopeConf())
    n = smooth_normals(colour, AppearanceConf().normal_smoothing_mm)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    along = np.einsum("fkj,fj->fk", n[colour.faces], colour.face_normals)   # each corner's normal on its face's
    assert along.min() > -0.5 and (along < 0).mean() < 0.005, (along.min(), (along < 0).mean())
