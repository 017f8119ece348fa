"""Prior bundle: rendered depth vs ray casting, file round trip and version check, model
compatibility, and the `gabl prior` command (on the hand-built Y airway of conftest)."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gabl_core.camera import Intrinsics
from gabl_core.cli import main as gabl
from gabl_core.errors import BundleError, GablError, ModelError
from gabl_core.prior.anchors import AnchorConf, make_anchors
from gabl_core.prior.build import depth_camera_from_model, render_depths
from gabl_core.prior.bundle import PriorBundle, mesh_sha256


@pytest.fixture(scope="module")
def y_bundle(y_airway):
    mesh, tree = y_airway
    intr = Intrinsics.snrlab().scaled(32)
    nodes, edges, poses, roll = make_anchors(tree, AnchorConf(num_anchors=24, seed=1))
    return PriorBundle(tree=tree, anchor_positions=tree.points[nodes], anchor_poses=poses, anchor_roll=roll,
                       anchor_node=nodes, anchor_edges=edges,
                       anchor_depths=render_depths(mesh, poses, intr, progress=False), intrinsics=intr,
                       canonical_from_ct=np.eye(4), source={"name": "Y", "sha256": mesh_sha256(mesh.vertices, mesh.faces),
                                                            "frame": "unknown", "units": "mm"},
                       embeddings={"abc123": np.arange(24 * 4, dtype=np.float32).reshape(24, 4)})


def test_depth_pixels_match_ray_casting(y_airway):
    mesh, tree = y_airway
    intr = Intrinsics.snrlab().scaled(64)
    _, _, poses, _ = make_anchors(tree, AnchorConf(num_anchors=12, seed=2))
    depths = render_depths(mesh, poses, intr, progress=False)
    rays = intr.rays()  # [H, W, 3] unit, camera frame
    rng = np.random.default_rng(0)
    errs = []
    for T, d in zip(poses, depths):
        v, u = rng.integers(0, 64, 40), rng.integers(0, 64, 40)
        dirs = rays[v, u] @ T[:3, :3].T
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        loc, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        dist = np.full(len(dirs), np.inf)
        np.minimum.at(dist, ray_idx, np.linalg.norm(loc - origins[ray_idx], axis=1))
        assert np.all(np.isfinite(dist)), "every ray from inside the closed tube hits its wall"
        errs.append(np.abs(d[v, u] - dist * rays[v, u, 2]))
    errs = np.concatenate(errs)
    assert np.all(depths > 0), "inside a closed airway every pixel sees the wall"
    assert errs.max() <= 0.5, f"depth differs from ray casting by up to {errs.max():.3f} mm"


def test_bundle_round_trip(tmp_path, y_bundle):
    path = y_bundle.save(tmp_path / "p.npz")
    b = PriorBundle.load(path)
    for key in ("anchor_positions", "anchor_poses", "anchor_roll", "anchor_node", "anchor_edges",
                "anchor_depths", "canonical_from_ct"):
        np.testing.assert_array_equal(getattr(b, key), getattr(y_bundle, key), err_msg=key)
    for key in ("points", "radii", "edges", "node_branch"):
        np.testing.assert_array_equal(getattr(b.tree, key), getattr(y_bundle.tree, key))
    assert b.tree.branches == y_bundle.tree.branches and b.tree.root == y_bundle.tree.root
    assert b.intrinsics == y_bundle.intrinsics and b.source == y_bundle.source
    np.testing.assert_array_equal(b.embeddings["abc123"], y_bundle.embeddings["abc123"])
    A = b.anchor_adjacency()
    assert (A == A.T).all() and A.sum() == 2 * (b.num_anchors - 1)


def test_bundle_of_another_version_names_the_fix(tmp_path, y_bundle):
    path = replace(y_bundle, version=99).save(tmp_path / "old.npz")
    with pytest.raises(BundleError, match=r"version 99.*Fix: rebuild it"):
        PriorBundle.load(path)
    (tmp_path / "junk.npz").write_bytes(b"not a bundle")
    with pytest.raises(BundleError, match="not a readable prior bundle"):
        PriorBundle.load(tmp_path / "junk.npz")
    with pytest.raises(BundleError, match="does not exist"):
        PriorBundle.load(tmp_path / "missing.npz")


def test_check_compatible(y_bundle):
    y_bundle.check_compatible((32, 32), Intrinsics.snrlab().scaled(32))
    with pytest.raises(BundleError, match="--model"):
        y_bundle.check_compatible((64, 64), Intrinsics.snrlab().scaled(64))
    with pytest.raises(BundleError, match="rebuild the prior"):
        y_bundle.check_compatible((32, 32), Intrinsics.from_fov(32, 80.0))


def _write_onnx_with_metadata(path, props: dict) -> None:
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    model = helper.make_model(graph)
    helper.set_model_props(model, props)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))


def test_depth_camera_from_model_metadata(tmp_path):
    intr = Intrinsics.snrlab().scaled(48, 40)
    _write_onnx_with_metadata(tmp_path / "m" / "anchor_encoder.onnx",
                              {"depth_size": "40,48", "depth_intrinsics": json.dumps(intr.to_dict())})
    assert depth_camera_from_model(tmp_path / "m") == ((40, 48), intr)
    _write_onnx_with_metadata(tmp_path / "bad" / "anchor_encoder.onnx", {"preset": "rt"})
    with pytest.raises(ModelError, match="depth_size"):
        depth_camera_from_model(tmp_path / "bad")
    with pytest.raises(ModelError, match="does not exist"):
        depth_camera_from_model(tmp_path / "nowhere")


def test_prior_cli_build_info_show(tmp_path, y_airway, capsys):
    from gabl_core.airway.procedural import save_generated

    mesh, tree = y_airway
    folder = save_generated(tmp_path / "y", mesh, tree, {"seed": 0})
    out = tmp_path / "prior.npz"
    intr = Intrinsics.snrlab().scaled(24)
    _write_onnx_with_metadata(tmp_path / "model" / "anchor_encoder.onnx",
                              {"depth_size": "24,24", "depth_intrinsics": json.dumps(intr.to_dict())})
    args = ["prior", "build", str(folder), "--out", str(out), "--anchors", "16", "--quiet"]
    assert gabl(args + ["--model", str(tmp_path / "model")]) == 0
    b = PriorBundle.load(out)
    assert b.anchor_depths.shape == (16, 24, 24) and b.intrinsics == intr and (b.anchor_depths > 0).all()
    b.check_compatible((24, 24), intr)
    assert b.anchor_node[0] == tree.root and b.source["name"] == "y"
    np.testing.assert_allclose(b.canonical_from_ct[:3, :3] @ b.canonical_from_ct[:3, :3].T, np.eye(3), atol=1e-9)

    # An existing --out is refused (and left as it was) unless --overwrite.
    before = out.read_bytes()
    capsys.readouterr()
    assert gabl(args) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_bytes() == before
    assert gabl(args + ["--size", "16", "--overwrite"]) == 0
    assert PriorBundle.load(out).anchor_depths.shape == (16, 16, 16)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no partial files left behind"
    # With --max-spacing-mm a long tree gets more anchors than --anchors: at most 2 mm of centerline each.
    dense = ["prior", "build", str(folder), "--out", str(tmp_path / "dense.npz"), "--anchors", "16", "--quiet"]
    assert gabl(dense + ["--max-spacing-mm", "2"]) == 0
    assert PriorBundle.load(tmp_path / "dense.npz").num_anchors == int(np.ceil(tree.total_length() / 2.0)) > 16
    assert gabl(dense + ["--max-spacing-mm", "-1", "--overwrite"]) == 2
    assert gabl(dense + ["--overwrite"]) == 0 and PriorBundle.load(tmp_path / "dense.npz").num_anchors == 16
    assert "--max-spacing-mm -1.0 is negative" in capsys.readouterr().err

    capsys.readouterr()
    assert gabl(["prior", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["anchors"]["count"] == 16 and info["tree"]["tips"] == 2 and info["depth"]["size"] == [16, 16]
    assert gabl(["prior", "show", str(out), "--out", str(tmp_path / "p.png"), "--depths", "8"]) == 0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_prior_cli_bad_input(tmp_path, capsys):
    assert gabl(["prior", "build", str(tmp_path / "none.stl"), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert "none.stl does not exist" in err and "Fix:" in err and "Traceback" not in err, err
    assert gabl(["prior", "info", str(tmp_path / "none.npz")]) == 2
    err = capsys.readouterr().err
    assert "none.npz does not exist" in err and "gabl prior build" in err, err
    assert not (tmp_path / "o.npz").exists()


def test_prior_build_refuses_an_unusable_out_before_the_work(tmp_path, capsys):
    """Checked before the airway is even read (the centerline and rendering take minutes on a real CT
    airway), not at the save: the airway here does not exist, and the error is about --out."""
    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("x")
    for out, msg in ((tmp_path / "folder", "is a folder"), (tmp_path / "file" / "p.npz", "cannot write")):
        assert gabl(["prior", "build", str(tmp_path / "none.stl"), "--out", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert msg in err and "does not exist" not in err and "Traceback" not in err, err


def test_prior_show_depths_format_seed_and_folder_errors_are_clear(tmp_path, y_bundle, capsys):
    """--depths out of range and an --out suffix that is no image format are refused before the bundle is
    read; .jpg is written as JPEG (not PNG data under a .jpg name); a negative --seed is refused by the
    argument parser; a folder passed as a bundle is named a folder."""
    bundle = y_bundle.save(tmp_path / "b.npz")
    show = ["prior", "show", str(bundle), "--depths"]
    for depths in ("0", "-3", "257"):
        assert gabl([*show, depths, "--out", str(tmp_path / "s.png")]) == 2
        err = capsys.readouterr().err
        assert f"--depths {depths} is out of range" in err and "Traceback" not in err, err
    assert gabl([*show, "4", "--out", str(tmp_path / "s.bmp")]) == 2
    assert "'.bmp' is not an image format" in capsys.readouterr().err and not (tmp_path / "s.bmp").exists()
    assert gabl([*show, "4", "--out", str(tmp_path / "s.jpg")]) == 0
    assert (tmp_path / "s.jpg").read_bytes()[:3] == b"\xff\xd8\xff"    # JPEG's magic, not PNG's
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        gabl(["prior", "build", str(tmp_path / "none.stl"), "--out", str(tmp_path / "o.npz"), "--seed", "-1"])
    assert e.value.code == 2 and "argument --seed: -1 is negative" in capsys.readouterr().err
    assert gabl(["prior", "info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is a folder; a prior bundle is an .npz file" in err and f"pass {bundle}" in err, err
