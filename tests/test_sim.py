"""Simulator: trajectories in the lumen, depth vs ray casting, bags (rosbags + mcap-ros2), atomic
resumable datasets, and clear errors. Small sizes and a hand-built Y airway keep it fast."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gabl_core.errors import AirwayError, BundleError, GablError
from sim_airway import y_airway

FRAMES, SIZE = 8, 64


@pytest.fixture(scope="module")
def y_case(tmp_path_factory):
    """A generated-airway folder of the Y airway and a small prior of it (32 anchors, 32x32)."""
    from gabl_core.airway.procedural import save_generated
    from gabl_core.prior.anchors import AnchorConf
    from gabl_core.prior.build import PriorConf, build_prior
    from gabl_core.sim.dataset import CaseSpec, load_case_airway

    root = tmp_path_factory.mktemp("yair")
    mesh, tree = y_airway()
    save_generated(root / "airway", mesh, tree, {"seed": None})
    spec = CaseSpec(index=0, seed=1, frames=FRAMES, airway=str(root / "airway"))
    mesh, tree, source, _ = load_case_airway(spec)
    prior = build_prior(mesh, PriorConf(anchors=AnchorConf(num_anchors=32), depth_size=(32, 32), progress=False),
                        tree=tree, source={"name": source["name"], "sha256": source["sha256"]})
    prior.save(root / "prior.npz")
    return replace(spec, prior=str(root / "prior.npz")), mesh, tree


def _conf(**kw):
    from gabl_core.sim.dataset import SimConf
    return SimConf(size=SIZE, **kw)


def test_trajectory_stays_inside_lumen_and_is_seeded():
    from gabl_core.sim.trajectory import LumenClearance, TrajectoryConf, sample_trajectory

    import trimesh

    mesh, tree = y_airway()
    clear = LumenClearance(mesh)
    probe = np.random.default_rng(0).uniform(mesh.bounds[0], mesh.bounds[1], (200, 3))
    assert np.allclose(clear.exact(probe), trimesh.proximity.signed_distance(mesh, probe), atol=1e-4)
    speeds = []
    for seed in (0, 1, 2):
        tr = sample_trajectory(tree, clear, 600, seed)
        speeds.append(tr.speed)
        d = clear.exact(tr.poses[:, :3, 3])  # exact signed distance, positive inside
        assert d.min() >= TrajectoryConf().min_clearance_mm, f"seed {seed}: {d.min():.2f} mm from the wall"
        assert np.abs(tr.speed).max() <= 15.0 + 1e-6
        R = tr.poses[:, :3, :3]
        assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-9)
        step = np.linalg.norm(np.diff(tr.poses[:, :3, 3], axis=0), axis=1)
        assert step.max() * 30 < 25.0, "camera jumps"  # smooth motion at 30 fps
    speeds = np.concatenate(speeds)
    assert speeds.min() < -1 and (np.abs(speeds) < 0.5).any() and speeds.max() > 10  # back, pauses, fast
    a = sample_trajectory(tree, clear, 50, 7).poses
    assert np.array_equal(a, sample_trajectory(tree, clear, 50, 7).poses)
    assert not np.allclose(a, sample_trajectory(tree, clear, 50, 8).poses)


def test_clips_that_start_later_reach_the_bronchi():
    """start_s: the clip begins seconds into the procedure (beyond the trachea), still inside the lumen."""
    from dataclasses import replace as dc_replace

    from gabl_core.sim.trajectory import LumenClearance, TrajectoryConf, sample_trajectory
    mesh, tree = y_airway()
    clear = LumenClearance(mesh)
    trachea = tree.branches[[b.parent for b in tree.branches].index(-1)].id
    late = dc_replace(TrajectoryConf(), start_s=(8.0, 20.0))
    share = []
    for conf in (TrajectoryConf(), late):
        in_trachea = []
        for seed in range(4):
            tr = sample_trajectory(tree, clear, 90, seed, conf)
            assert len(tr.poses) == len(tr.speed) == 90
            assert clear.exact(tr.poses[:, :3, 3]).min() >= conf.min_clearance_mm
            in_trachea.append(tree.nearest_branch(tr.poses[:, :3, 3]) == trachea)
        share.append(np.mean(in_trachea))
    assert share[0] > 0.9 and share[1] < 0.6, share
    # the default stream is untouched by the option's existence
    assert np.array_equal(sample_trajectory(tree, clear, 30, 5).poses,
                          sample_trajectory(tree, clear, 30, 5, dc_replace(TrajectoryConf(), start_s=(0.0, 0.0))).poses)


def test_target_inside_is_reached_and_outside_is_an_error():
    from gabl_core.sim.trajectory import LumenClearance, sample_trajectory

    mesh, tree = y_airway()
    clear = LumenClearance(mesh)
    target = tree.points[tree.branches[5].nodes[-5]]  # deep in a left lower branch
    tr = sample_trajectory(tree, clear, 1500, 3, target=target)
    assert np.linalg.norm(tr.poses[:, :3, 3] - target, axis=1).min() < 6.0
    with pytest.raises(AirwayError, match="outside the airway"):
        sample_trajectory(tree, clear, 10, 3, target=np.array([200.0, 0.0, 50.0]))


@pytest.mark.parametrize("max_faces", [100_000, 3000])  # as is, and decimated for rendering
def test_depth_matches_ray_cast(y_case, max_faces):
    import trimesh

    from gabl_core.sim.dataset import render_case
    from gabl_core.sim.scope import ScopeConf

    spec, mesh, _ = y_case
    case = render_case(spec, _conf(scope=ScopeConf(max_render_faces=max_faces)))
    assert (case["meta"]["render_tolerance_mm"] > 0) == (max_faces < len(mesh.faces))
    Kd = case["prior"].intrinsics
    assert case["depth"].shape == (FRAMES, Kd.height, Kd.width) and case["depth"].dtype == np.float16
    assert case["rgb"].shape == (FRAMES, SIZE, SIZE, 3)
    T = case["poses"][FRAMES // 2]
    rays = Kd.rays().reshape(-1, 3)[::7]
    pix = np.arange(Kd.width * Kd.height)[::7]
    origins = np.repeat(T[None, :3, 3], len(rays), 0)
    dirs = rays @ T[:3, :3].T
    loc, idx, _ = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_location(origins, dirs, multiple_hits=False)
    z_cast = np.full(len(rays), np.nan)
    z_cast[idx] = np.linalg.norm(loc - origins[idx], axis=1) * rays[idx, 2]
    z_ren = case["depth"][FRAMES // 2].reshape(-1)[pix].astype(np.float64)
    ok = np.isfinite(z_cast) & (z_ren > 0)
    assert ok.mean() > 0.9
    err = np.abs(z_ren[ok] - z_cast[ok])
    # float16 storage (~0.05 mm at 50 mm) + render decimation tolerance.
    assert np.median(err) < 0.1 and np.percentile(err, 95) < 0.5 + case["meta"]["render_tolerance_mm"], err.max()


def test_decimation_is_for_depth_only_the_wall_looks_the_same(y_case):
    """A mesh over the face budget gets a decimated depth mesh, but its colour is rendered from the whole
    surface: decimating it too changed how large CT trees look (their tracheas came out too near)."""
    from gabl_core.sim.dataset import render_case
    from gabl_core.sim.scope import ScopeConf, render_geometry

    spec, mesh, _ = y_case
    depth_mesh, colour_mesh, tol = render_geometry(mesh, ScopeConf(max_render_faces=3000))
    assert tol > 0 and len(depth_mesh.faces) <= 3000 < len(mesh.faces) <= len(colour_mesh.faces)
    assert abs(colour_mesh.area - mesh.area) < 1e-3 * mesh.area
    whole, decimated = (render_case(spec, _conf(scope=ScopeConf(max_render_faces=f))) for f in (100_000, 3000))
    np.testing.assert_array_equal(whole["rgb"], decimated["rgb"])
    assert not np.array_equal(whole["depth"], decimated["depth"])


def test_bag_pose_equals_render_pose_in_metres(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from bags.io import mcap_files, read_poses
    from gabl_core.camera import Intrinsics
    from gabl_core.geometry import look_at
    from gabl_core.sim.dataset import stamps_ns, write_bag

    rng = np.random.default_rng(0)
    poses = look_at(rng.uniform(-100, 100, (5, 3)), rng.uniform(-100, 100, (5, 3)), rng.uniform(0, 6, 5))
    rgb = rng.integers(0, 255, (5, 32, 32, 3), dtype=np.uint8)
    K = Intrinsics.snrlab().scaled(32)
    for compressed in (False, True):
        path = write_bag(tmp_path / f"bag{int(compressed)}", rgb, poses, K, 30.0, compressed)
        stamps, T = read_poses(path, "/bronchoscope/pose_gt")  # rosbags, metres -> mm
        assert np.array_equal(stamps, stamps_ns(5, 30.0)) and np.allclose(np.diff(stamps), 1e9 / 30, atol=1)
        assert np.allclose(T, poses, atol=1e-9)
        with open(mcap_files(path)[0], "rb") as f:
            msgs = {}
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                msgs.setdefault(channel.topic, []).append(msg)
        p = msgs["/bronchoscope/pose_gt"]
        xyz = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in p])
        assert np.allclose(xyz * 1000.0, poses[:, :3, 3], atol=1e-9)  # metres in the bag
        assert p[0].header.frame_id == "ct"
        img_topic = "/bronchoscope/image_raw/compressed" if compressed else "/bronchoscope/image_raw"
        assert len(msgs[img_topic]) == 5 and len(msgs["/bronchoscope/camera_info"]) == 5
        if not compressed:
            m0 = msgs[img_topic][0]
            assert m0.encoding == "rgb8" and np.array_equal(np.frombuffer(m0.data, np.uint8).reshape(32, 32, 3), rgb[0])


def test_interrupted_run_resumes_without_a_corrupt_case(tmp_path, y_case, monkeypatch):
    from gabl_core.sim import scope
    from gabl_core.sim.dataset import simulate_dataset

    spec, _, _ = y_case
    specs = [replace(spec, index=0), replace(spec, index=1, seed=2)]
    real_rgb = scope.VirtualScope.rgb
    calls = {"n": 0}

    def dying_rgb(self, poses, seed, progress=False):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("killed mid-case")
        return real_rgb(self, poses, seed, progress)

    monkeypatch.setattr(scope.VirtualScope, "rgb", dying_rgb)
    with pytest.raises(RuntimeError, match="killed"):
        simulate_dataset(specs, tmp_path / "ds", _conf(), workers=1, progress=False)
    monkeypatch.setattr(scope.VirtualScope, "rgb", real_rgb)
    names = sorted(p.name for p in (tmp_path / "ds").iterdir())
    assert names == ["case_0000"], names
    # A hard kill leaves a hidden partial folder: it must never count as a case.
    stale = tmp_path / "ds" / ".case_0001.partial-12345"
    stale.mkdir()
    (stale / "rgb.npy").write_bytes(b"junk")
    first = (tmp_path / "ds" / "case_0000" / "meta.json").stat().st_mtime_ns
    with pytest.raises(GablError, match="--resume"):
        simulate_dataset(specs, tmp_path / "ds", _conf(), workers=1, progress=False)
    done = simulate_dataset(specs, tmp_path / "ds", _conf(), workers=1, resume=True, progress=False)
    assert [p.name for p in done] == ["case_0000", "case_0001"]
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == ["case_0000", "case_0001"]
    assert (tmp_path / "ds" / "case_0000" / "meta.json").stat().st_mtime_ns == first  # kept, not redone
    meta = json.loads((tmp_path / "ds" / "case_0001" / "meta.json").read_text())
    assert meta["num_frames"] == FRAMES and np.load(tmp_path / "ds" / "case_0001" / "poses.npy").shape == (FRAMES, 4, 4)
    assert np.load(tmp_path / "ds" / "case_0001" / "branch.npy").dtype == np.int64
    # --resume with other settings would mix datasets: refused, naming what differs
    with pytest.raises(GablError, match=r"case_0000 was made with other settings: seed 1 \(now 7\), frames"):
        simulate_dataset([replace(s, seed=7, frames=FRAMES + 1) for s in specs], tmp_path / "ds", _conf(),
                         workers=1, resume=True, progress=False)
    # --overwrite replaces the dataset: a case the new one does not have is not left beside it
    simulate_dataset(specs[:1], tmp_path / "ds", _conf(), workers=1, overwrite=True, progress=False)
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == ["case_0000"]


def _cli(argv):
    from gabl_core.cli import main
    return main(["simulate", *argv])


def test_cli_errors_are_clear(tmp_path, y_case, capsys):
    import trimesh

    spec, mesh, _ = y_case
    args = ["--airway", spec.airway, "--prior", spec.prior, "--frames", "4", "--size", "32", "--quiet", "--workers", "1"]
    # Existing output refused unless --overwrite.
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "x").write_text("x")
    assert _cli([*args, "--out", str(tmp_path / "out")]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert _cli([*args, "--out", str(tmp_path / "out"), "--overwrite", "--bag"]) == 0
    assert (tmp_path / "out" / "case_0000" / "bag" / "metadata.yaml").is_file()
    capsys.readouterr()
    # Unwritable output (under a regular file).
    assert _cli([*args, "--out", str(tmp_path / "out" / "x" / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err
    # Airway and prior that do not match.
    other = mesh.copy()
    other.apply_translation([1.0, 0, 0])
    other.export(tmp_path / "other.ply")
    from gabl_core.sim.dataset import case_prior, load_case_airway
    m2, t2, src2, a2 = load_case_airway(replace(spec, airway=str(tmp_path / "other.ply")))
    with pytest.raises(BundleError, match="another airway"):
        case_prior(replace(spec, airway=str(tmp_path / "other.ply")), m2, t2, src2, a2)
    # Target outside the airway, through the CLI: one line, no traceback.
    assert _cli([*args, "--out", str(tmp_path / "t"), "--target", "300,0,0"]) == 2
    err = capsys.readouterr().err
    assert "outside the airway" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t" / "case_0000").exists()
    assert _cli([*args, "--out", str(tmp_path / "t2"), "--target", "1,2"]) == 2
    assert "not a point" in capsys.readouterr().err
    assert _cli([*args, "--out", str(tmp_path / "t3"), "--start-s", "5,1"]) == 2
    assert "--start-s" in capsys.readouterr().err
    assert _cli([*args, "--out", str(tmp_path / "t4"), "--fov", "0"]) == 2
    assert "--fov 0 degrees is out of range" in capsys.readouterr().err
    assert _cli([*args, "--out", str(tmp_path / "out" / "x")]) == 2     # a file
    assert "is a file" in capsys.readouterr().err and (tmp_path / "out" / "x").read_text() == "x"


def test_a_mesh_in_metres_simulates_with_units_m(tmp_path, y_case, capsys):
    """simulate reads airway files with the options prior build and airway use (--units, --threshold,
    --label): a mesh in metres is refused with the advice to pass --units m, and then simulated."""
    _, mesh, _ = y_case
    metres = mesh.copy()
    metres.apply_scale(0.001)
    metres.export(tmp_path / "y_m.ply")
    from gabl_core.cli import main
    assert main(["prior", "build", str(tmp_path / "y_m.ply"), "--units", "m", "--anchors", "32", "--size", "32",
                 "--out", str(tmp_path / "p.npz"), "--quiet"]) == 0
    base = ["--airway", str(tmp_path / "y_m.ply"), "--prior", str(tmp_path / "p.npz"), "--frames", "3",
            "--size", "32", "--quiet", "--workers", "1"]
    assert _cli([*base, "--out", str(tmp_path / "a")]) == 2
    assert "--units m" in capsys.readouterr().err
    assert _cli([*base, "--out", str(tmp_path / "b"), "--units", "m"]) == 0
    assert (tmp_path / "b" / "case_0000" / "meta.json").is_file()


def test_parallel_cases_match_the_serial_ones(tmp_path, y_case):
    """Two spawn workers (one renderer each) write the same cases as one process does."""
    from gabl_core.sim.dataset import simulate_dataset

    spec, _, _ = y_case
    specs = [replace(spec, index=i, seed=10 + i, frames=4) for i in range(2)]
    par = simulate_dataset(specs, tmp_path / "par", _conf(), workers=2, progress=False)
    ser = simulate_dataset(specs[:1], tmp_path / "ser", _conf(), workers=1, progress=False)
    assert [p.name for p in par] == ["case_0000", "case_0001"]
    for name in ("poses.npy", "depth.npy", "rgb.npy"):
        assert np.array_equal(np.load(par[0] / name), np.load(ser[0] / name)), name
    assert not np.array_equal(np.load(par[0] / "poses.npy"), np.load(par[1] / "poses.npy"))


def test_specialised_shader_renders_as_pyrenders_own(y_case):
    """gabl_core.render swaps pyrender's PBR mesh.frag for a point-light specialisation: same image
    (vertex colours, as pyrender's shader knows no procedural albedo)."""
    import pyrender
    from pyrender.shader_program import ShaderProgramCache

    from gabl_core.camera import Intrinsics
    from gabl_core.render.renderer import Renderer
    from gabl_core.sim.appearance import mucosa_albedo, ring_coordinates, sample_appearance
    from gabl_core.sim.trajectory import LumenClearance, sample_trajectory

    _, mesh, tree = y_case
    poses = sample_trajectory(tree, LumenClearance(mesh), 6, 3).poses
    K = Intrinsics.snrlab().scaled(SIZE)
    for seed in (0, 1):  # two appearances (roughness, metallic, light)
        a = sample_appearance(seed)
        colours = mucosa_albedo(a).albedo(mesh.vertices, ring_coordinates(mesh, tree))
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0] * 4, metallicFactor=a.metallic,
                                                      roughnessFactor=a.roughness)
        prim = pyrender.Primitive(positions=mesh.vertices.astype(np.float32),
                                  normals=-mesh.vertex_normals.astype(np.float32),
                                  color_0=colours.astype(np.float32), indices=mesh.faces[:, ::-1].astype(np.uint32),
                                  material=material)
        imgs = []
        for own in (False, True):
            with Renderer(pyrender.Mesh([prim]), K, light_intensity=a.light_intensity) as r:
                if own:
                    r._r._renderer._program_cache = ShaderProgramCache()  # pyrender's shaders
                imgs.append(np.stack([r.render(T)[0] for T in poses]).astype(int))
        assert imgs[0].mean() > 10  # lit, not black
        assert np.abs(imgs[0] - imgs[1]).max() <= 1


def test_airway_lists_resolve_relative_paths_against_their_folder(tmp_path, monkeypatch):
    from gabl_core.sim.cli import _airway_list
    (tmp_path / "lists").mkdir()
    lst = tmp_path / "lists" / "airways.txt"
    lst.write_text(f"# real and generated\n../a/one.ply\n\n{tmp_path / 'two.ply'}\n  my airways/three.ply  \n")
    monkeypatch.chdir(tmp_path)   # not where the list's paths are relative to
    assert _airway_list(str(lst)) == [str(tmp_path / "a" / "one.ply"), str(tmp_path / "two.ply"),
                                      str(tmp_path / "lists" / "my airways" / "three.ply")]
    assert _airway_list("x.ply,y.ply") == ["x.ply", "y.ply"]   # a comma list: as given
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(GablError, match="lists no airways"):
        _airway_list(str(tmp_path / "empty.txt"))


def test_the_real_airway_list_names_every_real_airway():
    """config/real_airways.txt (the real-CT test set of docs/model_card.md): the 7 airways of
    ../shared/airways in the order the published test figures were made with (it fixes each one's seed)."""
    from gabl_core.airway.bench import real_airway_paths
    from gabl_core.sim.cli import _airway_list
    repo = Path(__file__).resolve().parents[1]
    shared = repo.parent / "shared" / "airways"
    if not shared.is_dir():
        pytest.skip("../shared/airways is absent")
    listed = [Path(p).resolve() for p in _airway_list(str(repo / "config" / "real_airways.txt"))]
    assert listed == [p.resolve() for p in real_airway_paths(shared)]
    assert len(listed) == 7


def test_positions_outside_the_wall_are_brought_back_inside():
    """keep_inside: positions near the wall step away from it, positions outside the lumen step back
    through it (stepping 'away' from the nearest wall point there goes further out: procedural seed 2128
    failed so). All end at least the required distance inside."""
    from gabl_core.sim.trajectory import LumenClearance, keep_inside

    mesh, tree = y_airway()
    clear = LumenClearance(mesh)
    rng = np.random.default_rng(0)
    centre = tree.points[rng.choice(len(tree.points), 60)]
    direction = rng.normal(size=(60, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    r = tree.radii.min()
    eye = centre + direction * np.linspace(0.5 * r, 1.3 * r, 60)[:, None]   # near the wall, on it, beyond it
    before = clear.exact(eye)
    assert (before < 0).any() and (before > 1.0).any()
    moved, d = keep_inside(eye, centre, clear, 1.0, 0.5)
    assert d.min() >= 1.0
    np.testing.assert_allclose(d, clear.exact(moved))
    ok = before >= 1.0 + 1e-3
    np.testing.assert_array_equal(moved[ok], eye[ok])     # what was clear does not move


def _fake_dataset(root: Path, n: int) -> None:
    """n complete-looking cases (a meta.json each) of an older run."""
    for i in range(n):
        (root / f"case_{i:04d}").mkdir(parents=True)
        (root / f"case_{i:04d}" / "meta.json").write_text("{}")


def test_overwrite_keeps_the_old_dataset_until_the_new_one_is_written(tmp_path, y_case, monkeypatch, capsys):
    """Bad input is refused before the old dataset is touched; a run that fails later leaves the old cases
    it did not replace; the old dataset's extra cases go only once the new cases are written."""
    from gabl_core.sim import dataset

    spec, _, _ = y_case
    ow = tmp_path / "OW"
    _fake_dataset(ow, 3)
    assert _cli(["--airway", str(tmp_path / "nonexist.stl"), "--frames", "8", "--size", "64", "--out", str(ow),
                 "--overwrite", "--quiet"]) == 2
    assert "nonexist.stl does not exist" in capsys.readouterr().err
    assert sorted(p.name for p in ow.iterdir()) == ["case_0000", "case_0001", "case_0002"]
    assert _cli(["--airway", spec.airway, "--prior", str(tmp_path / "none.npz"), "--frames", "8", "--size", "64",
                 "--out", str(ow), "--overwrite", "--quiet"]) == 2
    assert "none.npz does not exist" in capsys.readouterr().err and len(list(ow.iterdir())) == 3

    def dying(*a, **kw):
        raise RuntimeError("killed mid-case")
    monkeypatch.setattr(dataset, "render_case", dying)
    with pytest.raises(RuntimeError):
        dataset.simulate_dataset([spec], ow, _conf(), workers=1, overwrite=True, progress=False)
    assert sorted(p.name for p in ow.iterdir()) == ["case_0000", "case_0001", "case_0002"]
    monkeypatch.undo()
    dataset.simulate_dataset([replace(spec, frames=2)], ow, _conf(), workers=1, overwrite=True, progress=False)
    assert sorted(p.name for p in ow.iterdir()) == ["case_0000"]
    assert json.loads((ow / "case_0000" / "meta.json").read_text())["num_frames"] == 2


def test_resume_refuses_every_other_recorded_setting(tmp_path, y_case, monkeypatch, capsys):
    """kept_case_differs compares what meta.json records (intrinsics, distortion, trajectory, target,
    fps), the bag on disk, and the airway by resolved path."""
    from gabl_core.camera import Intrinsics
    from gabl_core.sim.dataset import kept_case_differs, simulate_dataset
    from gabl_core.sim.trajectory import TrajectoryConf

    spec, _, _ = y_case
    spec = replace(spec, frames=2)
    conf = _conf(bag=True)
    (case,) = simulate_dataset([spec], tmp_path / "ds", conf, workers=1, progress=False)
    assert kept_case_differs(case, spec, conf) == ""
    airway = Path(spec.airway)
    monkeypatch.chdir(airway.parent)
    assert kept_case_differs(case, replace(spec, airway=airway.name), conf) == ""   # relative, the same airway
    assert kept_case_differs(case, replace(spec, airway=f"../{airway.parent.name}/{airway.name}"), conf) == ""
    effects = replace(conf.scope.effects, distortion_k1=-0.2)
    other = {
        "intrinsics.fx": replace(conf, intrinsics=Intrinsics.from_fov(SIZE, 60)),
        "size 64 (now 32)": replace(conf, size=32),
        "bag raw (now none)": replace(conf, bag=False),
        "bag raw (now compressed)": replace(conf, compressed=True),
        "distortion [0.0, 0.0] (now [-0.2, 0.0])": replace(conf, scope=replace(conf.scope, effects=effects)),
        "trajectory.start_s [0.0, 0.0] (now [0.0, 60.0])": replace(conf, trajectory=TrajectoryConf(start_s=(0.0, 60.0))),
        "fps 30.0 (now 25.0)": replace(conf, fps=25.0),
    }
    for want, c in other.items():
        assert want in kept_case_differs(case, spec, c), want
    assert "target None (now [1.0, 2.0, 3.0])" in kept_case_differs(case, replace(spec, target=(1, 2, 3)), conf)
    assert "airway" in kept_case_differs(case, replace(spec, airway=str(tmp_path / "other")), conf)
    assert "depth_intrinsics.width 32 (now 64)" in kept_case_differs(case, replace(spec, prior=None), conf)
    # Through the CLI: refused before any rendering, naming the setting.
    base = ["--airway", spec.airway, "--prior", spec.prior, "--frames", "2", "--size", str(SIZE), "--quiet",
            "--workers", "1", "--out", str(tmp_path / "ds"), "--resume", "--bag"]
    assert _cli([*base, "--start-s", "0,60"]) == 2
    assert "trajectory.start_s [0.0, 0.0] (now [0.0, 60.0])" in capsys.readouterr().err
    assert _cli([*base, "--distortion=-0.2"]) == 2
    assert "distortion" in capsys.readouterr().err


def test_bad_input_leaves_no_out_folder_and_memory_is_checked_up_front(tmp_path, y_case, monkeypatch, capsys):
    from gabl_core.sim import dataset

    spec, _, _ = y_case
    args = ["--airway", spec.airway, "--prior", spec.prior, "--frames", "8", "--size", "64", "--quiet", "--workers", "1"]
    assert _cli(["--airway", str(tmp_path / "nonexist.stl"), *args[2:], "--out", str(tmp_path / "s1")]) == 2
    assert _cli([*args, "--out", str(tmp_path / "s2"), "--size", "17000"]) == 2
    assert "--size 17000 is out of range" in capsys.readouterr().err
    # a target outside the airway fails in the render: the folder this run made goes again
    assert _cli([*args, "--out", str(tmp_path / "s3"), "--target", "300,0,0"]) == 2
    monkeypatch.setattr(dataset, "available_memory_bytes", lambda: 2 ** 20)   # 1 MiB available
    assert _cli([*args, "--out", str(tmp_path / "s4"), "--frames", "100"]) == 2   # 1.8 MB of video
    err = capsys.readouterr().err
    assert "would hold" in err and "pass fewer --frames per case (at most 28 here), a smaller --size" in err, err
    assert dataset.case_memory_bytes(8, _conf(), (32, 32)) == 8 * (64 * 64 * 3 + 32 * 32 * 6)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_contact_sheet_format_and_overwrite(tmp_path, y_case, capsys):
    spec, _, _ = y_case
    args = ["--airway", spec.airway, "--prior", spec.prior, "--frames", "2", "--size", "32", "--quiet", "--workers", "1"]
    assert _cli([*args, "--out", str(tmp_path / "a"), "--contact-sheet", str(tmp_path / "sheet.bmp")]) == 2
    assert "'.bmp' is not an image format" in capsys.readouterr().err and not (tmp_path / "a").exists()
    assert _cli([*args, "--out", str(tmp_path / "a"), "--contact-sheet", str(tmp_path / "sheet.jpg")]) == 0
    assert (tmp_path / "sheet.jpg").read_bytes()[:3] == b"\xff\xd8\xff"   # JPEG, not PNG data
    before = (tmp_path / "sheet.jpg").read_bytes()
    capsys.readouterr()
    assert _cli([*args, "--out", str(tmp_path / "b"), "--contact-sheet", str(tmp_path / "sheet.jpg")]) == 2
    assert "sheet.jpg exists" in capsys.readouterr().err and not (tmp_path / "b").exists()
    assert (tmp_path / "sheet.jpg").read_bytes() == before
    assert _cli([*args, "--out", str(tmp_path / "b"), "--contact-sheet", str(tmp_path / "sheet.png"), "--overwrite"]) == 0
    assert (tmp_path / "sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulated_bags_carry_the_distortion(tmp_path):
    from bags.io import read_messages
    from gabl_core.camera import Intrinsics
    from gabl_core.sim.dataset import write_bag

    rgb = np.zeros((2, 16, 16, 3), np.uint8)
    poses = np.stack([np.eye(4)] * 2)
    path = write_bag(tmp_path / "bag", rgb, poses, Intrinsics.snrlab().scaled(16), 30.0, False, distortion=(-0.2, 0.05))
    infos = [m for _, _, _, m in read_messages(path, ["/bronchoscope/camera_info"])]
    assert infos[0].distortion_model == "plumb_bob"
    np.testing.assert_allclose(infos[0].d, [-0.2, 0.05, 0, 0, 0])


def test_procedural_cases_with_the_ct_surface(tmp_path, capsys):
    """`gabl simulate --cases N --surface ct`: the same tree as the smooth airway of the seed, walls as a CT
    segmentation shows them, recorded in meta.json; a resume with the other surface is refused."""
    import json

    from gabl_core.airway.procedural import generate_airway
    from gabl_core.prior.bundle import mesh_sha256
    base = ["--cases", "1", "--frames", "2", "--size", "32", "--seed", "3", "--quiet", "--workers", "1",
            "--out", str(tmp_path / "ds")]
    assert _cli([*base, "--surface", "ct"]) == 0
    meta = json.loads((tmp_path / "ds" / "case_0000" / "meta.json").read_text())
    mesh, _ = generate_airway(3, {"surface": {"kind": "ct"}})
    assert meta["airway"] == {"name": "procedural-3-ct", "sha256": mesh_sha256(mesh.vertices, mesh.faces),
                              "kind": "procedural", "path": None, "seed": 3, "surface": "ct"}
    assert _cli([*base, "--resume"]) == 2
    assert "airway surface ct (now union)" in capsys.readouterr().err
    assert _cli(["--airway", str(tmp_path / "x.ply"), "--surface", "ct", "--out", str(tmp_path / "o")]) == 2
    assert "--surface goes with --cases" in capsys.readouterr().err
    assert _cli(["--demo", "--surface", "ct", "--out", str(tmp_path / "d")]) == 2
    assert "--surface does not go with --demo" in capsys.readouterr().err and not (tmp_path / "d").exists()
    # an airway folder of `gabl airway generate --surface ct` records its surface too
    from gabl_core.cli import main
    assert main(["airway", "generate", "--seed", "3", "--generations", "5", "--surface", "ct",
                 "--out", str(tmp_path / "air")]) == 0
    assert _cli(["--airway", str(tmp_path / "air"), "--frames", "2", "--size", "32", "--quiet", "--workers", "1",
                 "--out", str(tmp_path / "ds2")]) == 0
    assert json.loads((tmp_path / "ds2" / "case_0000" / "meta.json").read_text())["airway"]["surface"] == "ct"


def test_rebuilt_priors_of_ct_cases_are_of_the_airway_the_video_shows(tmp_path):
    """scripts/rebuild_case_priors.sh regenerates a seed-only case's airway with its recorded surface,
    and refuses where the regenerated airway is not the case's (sha256)."""
    import json
    import subprocess

    from gabl_core.prior.bundle import PriorBundle
    root = Path(__file__).resolve().parents[1]
    assert _cli(["--cases", "1", "--surface", "ct", "--frames", "2", "--size", "32", "--seed", "9", "--quiet",
                 "--workers", "1", "--out", str(tmp_path / "src")]) == 0
    run = lambda dst: subprocess.run(["bash", str(root / "scripts/rebuild_case_priors.sh"), str(tmp_path / "src"),
                                      str(tmp_path / dst)], capture_output=True, text=True)
    assert run("dst").returncode == 0
    meta = json.loads((tmp_path / "src" / "case_0000" / "meta.json").read_text())
    assert PriorBundle.load(tmp_path / "dst" / "case_0000" / "prior.npz").source["sha256"] == meta["airway"]["sha256"]
    meta["airway"]["sha256"] = "0" * 64
    (tmp_path / "src" / "case_0000" / "meta.json").write_text(json.dumps(meta))
    bad = run("dst2")
    assert bad.returncode == 2 and "no longer generates the airway its video shows" in bad.stderr


def test_rerender_renders_what_simulate_renders_and_copies_the_rest(tmp_path, y_case, capsys):
    """A dataset of an older renderer (here: its videos blanked, no "renderer" in meta.json) re-rendered
    by `gabl simulate --rerender` has the videos a fresh simulation has, and the same everything else."""
    import shutil

    from gabl_core.sim.dataset import RENDERER_VERSION, kept_case_differs, simulate_dataset

    spec, _, _ = y_case
    specs = [replace(spec, index=i, seed=20 + i, frames=4) for i in range(2)]
    conf = _conf(bag=True, compressed=True)
    fresh = simulate_dataset(specs, tmp_path / "fresh", conf, workers=1, progress=False)
    old = tmp_path / "old"
    shutil.copytree(tmp_path / "fresh", old)
    from gabl_core.camera import Intrinsics
    from gabl_core.sim.dataset import write_bag
    for c in old.iterdir():
        blank = np.zeros_like(np.load(c / "rgb.npy"))
        np.save(c / "rgb.npy", blank)
        meta = json.loads((c / "meta.json").read_text())
        write_bag(c / "bag", blank, np.load(c / "poses.npy"), Intrinsics(**meta["intrinsics"]), meta["fps"], True,
                  overwrite=True)
        assert meta.pop("renderer") == RENDERER_VERSION
        (c / "meta.json").write_text(json.dumps(meta))
    assert f"renderer 1 (now {RENDERER_VERSION}" in kept_case_differs(old / "case_0000", specs[0], conf)  # no mixing

    new = tmp_path / "new"
    assert _cli(["--rerender", str(old), "--out", str(new), "--workers", "2", "--quiet"]) == 0
    assert "2 case(s) re-rendered" in capsys.readouterr().out
    for f in fresh:
        n = new / f.name
        for name in ("rgb.npy", "depth.npy", "poses.npy", "branch.npy", "prior.npz", "airway.ply"):
            assert (n / name).read_bytes() == (f / name).read_bytes(), name
        meta = json.loads((n / "meta.json").read_text())
        assert meta["renderer"] == RENDERER_VERSION and meta["rerendered_from"] == str((old / f.name).resolve())
        assert {k: v for k, v in meta.items() if k != "rerendered_from"} == json.loads((f / "meta.json").read_text())
        for b in (f / "bag").iterdir():   # the bag too: its images are the new video's
            assert (n / "bag" / b.name).read_bytes() == b.read_bytes(), b.name
    assert not list(old.glob(".*")) and not list(new.glob(".*"))   # no partial folder left

    # A finished re-render is kept with --resume and refused without it; bad input names the fix.
    mtime = (new / "case_0000" / "rgb.npy").stat().st_mtime_ns
    assert _cli(["--rerender", str(old), "--out", str(new), "--resume", "--quiet"]) == 0
    assert (new / "case_0000" / "rgb.npy").stat().st_mtime_ns == mtime
    assert _cli(["--rerender", str(old), "--out", str(new), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert _cli(["--rerender", str(old), "--out", str(tmp_path / "x"), "--size", "32"]) == 2
    assert "--size does not go with --rerender" in capsys.readouterr().err
    assert _cli(["--rerender", str(old), "--out", str(old)]) == 2
    assert "is the dataset being re-rendered" in capsys.readouterr().err
    assert _cli(["--rerender", str(tmp_path / "fresh" / "case_0000"), "--out", str(tmp_path / "y")]) == 2
    assert "holds no complete case_*" in capsys.readouterr().err
    assert _cli(["--rerender", str(old), "--out", str(tmp_path / "fresh"), "--resume", "--quiet"]) == 2
    assert "is not a re-render of" in capsys.readouterr().err          # --resume does not mix datasets
    shutil.copytree(old, tmp_path / "partial")
    (tmp_path / "partial" / "case_0001" / "airway.ply").unlink()
    assert _cli(["--rerender", str(tmp_path / "partial"), "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert "case_0001 has no airway.ply" in capsys.readouterr().err     # refused before anything is rendered
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
    (new / "case_0009").mkdir()
    (new / "case_0009" / "meta.json").write_text("{}")
    assert _cli(["--rerender", str(old), "--out", str(new), "--overwrite", "--quiet", "--workers", "1"]) == 0
    assert sorted(p.name for p in new.iterdir()) == ["case_0000", "case_0001"]   # --overwrite replaces the dataset
