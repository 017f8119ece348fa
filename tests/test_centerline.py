"""Centerline extraction: exact-geometry Y airways, the canonical frame, and the real VMTK reference."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from gabl_core.airway.canonical import canonical_from_ct
from gabl_core.airway.centerline import (CenterlineConf, centerline_accuracy, extract_centerline, lumen_share,
                                         points_inside, voxelize)
from gabl_core.airway.io import Airway, AirwayWarning, load_airway, read_polylines_obj
from gabl_core.errors import AirwayError

from test_airway_io import save_nifti, tube_mask

AIRWAYS = Path(__file__).resolve().parents[2] / "shared" / "airways"
SILICON = AIRWAYS / "siliconmodel3"
needs_airways = pytest.mark.skipif(not AIRWAYS.is_dir(), reason=f"real airways not found at {AIRWAYS} "
                                   "(../shared/airways beside the repo)")


def as_airway(mesh: trimesh.Trimesh, frame: str) -> Airway:
    return Airway(mesh=mesh, frame=frame, source=Path("synthetic.ply"), sha256="")


def test_voxelize_matches_volume_and_contains():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    occ, origin = voxelize(sphere, pitch=0.5)
    assert abs(occ.sum() * 0.125 - sphere.volume) / sphere.volume < 0.01
    rng = np.random.default_rng(0)
    pts = rng.uniform(-12, 12, size=(2000, 3))
    assert np.array_equal(points_inside(sphere, pts), sphere.contains(pts))
    ijk = np.round((pts - origin) / 0.5).astype(int)
    ijk = ijk[((ijk >= 0) & (ijk < occ.shape)).all(axis=1)]
    grid_pts = origin + 0.5 * ijk  # voxel centres: the grid agrees with the point test
    assert np.array_equal(occ[tuple(ijk.T)], points_inside(sphere, grid_pts))


def test_y_mesh_tree_against_exact_centerline(y_airway):
    mesh, exact = y_airway  # right main bronchus towards -x, as in an LPS CT
    tree = extract_centerline(as_airway(mesh, "LPS"))
    assert len(tree.branches) == 3 and len(tree.tips()) == 2
    assert [b.generation for b in tree.branches] == [0, 1, 1]
    assert tree.points[tree.root][2] > 90, "rooted at the trachea's open (top) end"
    assert tree.edges[:, 0].tolist().count(tree.root) == 1
    acc = centerline_accuracy(tree, [exact.points[[0, exact.branches[0].nodes[-1]]]] +
                              [exact.points[[exact.branches[0].nodes[-1]] + b.nodes] for b in exact.branches[1:]])
    assert acc["mean_mm"] < 0.5 and acc["coverage"] > 0.85, acc  # the skeleton stops ~r short of each cap
    assert lumen_share(tree, mesh) == 1.0
    names = {b.name: b for b in tree.branches}
    assert set(names) == {"trachea", "right main bronchus", "left main bronchus"}
    assert tree.points[names["right main bronchus"].nodes[-1]][0] < -15
    trachea_r = np.median(tree.radii[names["trachea"].nodes])
    assert abs(trachea_r - 8.0) < 0.5
    # an unknown frame falls back to anatomy: the tubes are symmetric, so just two distinct names
    tree_u = extract_centerline(as_airway(mesh, "unknown"))
    assert {b.name for b in tree_u.branches} == set(names)


def test_canonical_frame(y_airway):
    mesh, _ = y_airway
    tree = extract_centerline(as_airway(mesh, "LPS"))
    T = canonical_from_ct(tree)
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    names = {b.name: b for b in tree.branches}
    carina = tree.points[names["trachea"].nodes[-1]]
    c = lambda p: (T @ np.r_[p, 1.0])[:3]  # noqa: E731
    assert np.allclose(c(carina), 0, atol=1e-9)
    assert c(tree.points[tree.root])[2] < -40, "+z points distally: the root lies at negative z"
    assert c(tree.points[names["right main bronchus"].nodes[-1]])[0] > 10
    assert c(tree.points[names["left main bronchus"].nodes[-1]])[0] < -10
    assert np.allclose(c(carina + [0, 0, -10.0]), [0, 0, 10.0], atol=1.0)  # distal = -z of this CT


def test_y_mask_route_and_spur_pruning(tmp_path):
    mask, affine = tube_mask()
    mask[35, 25, 70:72] = 0  # a notch...
    bump = np.zeros_like(mask)
    bump[40:43, 24:27, 60:63] = 1  # ...and a bump on the trachea wall: no spur may survive
    with pytest.warns(AirwayWarning, match="2 separate components"):  # the notch is a cavity inside
        airway = load_airway(save_nifti(tmp_path / "y.nii.gz", mask | bump, affine))
    tree = extract_centerline(airway)
    assert len(tree.tips()) == 2 and len(tree.branches) == 3
    assert tree.points[tree.root][2] > 80  # the top end (tips are near z 20)
    right = next(b for b in tree.branches if b.name == "right main bronchus")
    assert tree.points[right.nodes[-1]][0] > 50  # RAS: right is +x
    assert lumen_share(tree, airway.mesh) == 1.0


def test_no_tree_is_an_error():
    tube = trimesh.creation.cylinder(radius=5.0, height=80.0, sections=48)
    with pytest.raises(AirwayError, match="no airway tree"):
        extract_centerline(as_airway(tube, "unknown"))


def test_conf_is_data():
    conf = CenterlineConf(pitch=0.75)
    assert conf.pitch == 0.75 and CenterlineConf().pitch == 0.5


@needs_airways
def test_real_centerline_against_vmtk():
    airway = load_airway(SILICON / "AirwayModel_Peach_siliconmodel3.vtk")
    tree = extract_centerline(airway)
    refs = [read_polylines_obj(p)[0] for p in sorted((SILICON / "centerlines").glob("*.obj"))]
    acc = centerline_accuracy(tree, refs)
    assert acc["mean_mm"] <= 0.6 and acc["coverage"] >= 0.95, acc
    assert lumen_share(tree, airway.mesh) >= 0.99
    names = {b.name: b for b in tree.branches if b.name}
    assert {"trachea", "right main bronchus", "left main bronchus", "right upper lobe bronchus",
            "bronchus intermedius", "left upper lobe bronchus", "left lower lobe bronchus"} <= set(names)
    # LPS: the right main bronchus heads to -x; the trachea root is its top (+z superior)
    carina = tree.points[names["trachea"].nodes[-1]]
    assert tree.points[names["right main bronchus"].nodes[-1]][0] < carina[0]
    assert tree.points[tree.root][2] > carina[2] + 50
    assert 40 <= len(tree.tips()) <= 80


def test_procedural_airway_matches_its_exact_tree():
    from gabl_core.airway.procedural import generate_airway

    mesh, exact = generate_airway(1)
    tree = extract_centerline(as_airway(mesh, "unknown"))
    parent = exact.parent_of()
    lines = [exact.points[([parent[b.nodes[0]]] if parent[b.nodes[0]] >= 0 else []) + b.nodes]
             for b in exact.branches]
    acc = centerline_accuracy(tree, lines)
    assert acc["mean_mm"] < 0.4 and acc["coverage"] > 0.97, acc
    assert abs(len(tree.tips()) - len(exact.tips())) <= 0.1 * len(exact.tips())
    gen = {b.id: b.generation for b in tree.branches}
    gen_exact = {b.id: b.generation for b in exact.branches}
    ours = np.array([gen[tree.node_branch[t]] for t in tree.tips()])
    truth = np.array([gen_exact[exact.node_branch[exact.nearest_node(tree.points[t])[0]]] for t in tree.tips()])
    assert (ours == truth).mean() >= 0.85, "generations follow the true bifurcations (loops cut at contacts)"


def test_cli_info_and_centerline(tmp_path, capsys):
    import json

    from gabl_core.airway.tree import CenterlineTree
    from gabl_core.cli import main as gabl_main

    mask, affine = tube_mask()
    path = save_nifti(tmp_path / "y.nii.gz", mask, affine)
    assert gabl_main(["airway", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "2 tips" in out and "watertight True" in out and "right main bronchus" in out
    assert gabl_main(["airway", "check", str(path)]) == 0
    npz = tmp_path / "tree.npz"
    assert gabl_main(["airway", "centerline", str(path), "--out", str(npz)]) == 0
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    tree = CenterlineTree.from_arrays(arrays, json.loads(str(arrays.pop("tree_meta"))))
    assert len(tree.branches) == 3 and tree.root == 0


def test_a_grid_too_large_for_memory_is_a_clear_error():
    """A fine --pitch on a large airway: named before numpy tries to allocate billions of voxels."""
    from gabl_core.airway.centerline import voxelize
    with pytest.raises(AirwayError, match=r"at --pitch 0.05 mm the airway's 6005x4005x6005 voxel grid"):
        voxelize(trimesh.creation.box(extents=(300, 200, 300)), 0.05)
