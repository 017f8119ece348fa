"""Airway loading: every bad input gives its AirwayError (problem + fix); good masks and meshes load."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from gabl_core.airway.io import AirwayWarning, load_airway, read_vtk_polydata
from gabl_core.cli import main as gabl_main
from gabl_core.errors import AirwayError

AIRWAYS = Path(__file__).resolve().parents[2] / "shared" / "airways"
needs_airways = pytest.mark.skipif(not AIRWAYS.is_dir(), reason=f"real airways not found at {AIRWAYS} "
                                   "(../shared/airways beside the repo)")


def tube_mask(shape=(70, 50, 90), spacing=1.0, extra_blob=False) -> tuple[np.ndarray, np.ndarray]:
    """A Y of tubes (trachea r 6 mm down -z, bronchi r 4 mm to +-x) as a [X, Y, Z] uint8 mask, 1 mm voxels."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) * spacing for n in shape], indexing="ij"), -1)
    carina = np.array([35.0, 25.0, 45.0])
    segs = [(np.array([35.0, 25.0, 95.0]), carina, 6.0),
            (carina, np.array([8.0, 25.0, 20.0]), 4.0), (carina, np.array([62.0, 25.0, 20.0]), 4.0)]
    mask = np.zeros(shape, bool)
    for a, b, r in segs:
        t = np.clip(((ijk - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        mask |= np.linalg.norm(ijk - (a + t[..., None] * (b - a)), axis=-1) <= r
    if extra_blob:
        mask |= np.linalg.norm(ijk - [8.0, 25.0, 80.0], axis=-1) <= 3
    return mask.astype(np.uint8), np.diag([spacing, spacing, spacing, 1.0])


def save_nifti(path: Path, data: np.ndarray, affine: np.ndarray) -> Path:
    import nibabel as nib

    nib.save(nib.Nifti1Image(data, affine), str(path))
    return path


def raises(path, match, **kw):
    with pytest.raises(AirwayError, match=match) as e:
        load_airway(path, **kw)
    assert e.value.fix, "every airway error names a fix"
    return e.value


def test_missing_and_unknown(tmp_path):
    raises(tmp_path / "nope.nii.gz", "does not exist")
    (tmp_path / "cloud.xyz").write_text("0 0 0\n")
    raises(tmp_path / "cloud.xyz", "unknown airway format")
    (tmp_path / "junk.stl").write_bytes(b"\x00\x01garbage")
    with pytest.raises(AirwayError):
        load_airway(tmp_path / "junk.stl")


def test_empty_and_blob_masks(tmp_path):
    raises(save_nifti(tmp_path / "empty.nii.gz", np.zeros((20, 20, 20), np.uint8), np.eye(4)), "empty")
    ijk = np.stack(np.meshgrid(*[np.arange(40)] * 3, indexing="ij"), -1)
    ball = (np.linalg.norm(ijk - 20, axis=-1) < 15).astype(np.uint8)
    raises(save_nifti(tmp_path / "ball.nii.gz", ball, np.eye(4)), "blob")


def test_y_mask_loads_watertight_in_world_frame(tmp_path):
    mask, affine = tube_mask()
    affine[:3, 3] = [-100.0, 50.0, 1000.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", AirwayWarning)  # one component: no warning
        a = load_airway(save_nifti(tmp_path / "y.nii.gz", mask, affine))
    assert a.mesh.is_watertight and a.frame == "RAS" and a.components == 1 and a.mask is not None
    assert np.allclose(a.mesh.bounds[0], [-100 + 4, 50 + 19, 1000 + 16], atol=1.0)
    assert a.mesh.volume > 0 and len(a.sha256) == 64


def test_soft_mask_threshold_and_components(tmp_path):
    mask, affine = tube_mask(extra_blob=True)
    soft = mask.astype(np.float32) * 0.8
    path = save_nifti(tmp_path / "soft.nii.gz", soft, affine)
    with pytest.warns(AirwayWarning, match="2 connected components; kept the largest"):
        a = load_airway(path)
    assert a.components == 2 and a.mesh.bounds[1][2] < 97  # the blob at x 8, z 80 was dropped
    assert a.mesh.bounds[0][0] > 3
    raises(path, "empty", threshold=0.9)


def test_multi_label_masks_need_the_airways_label(tmp_path, capsys):
    """A segmentation with the airway as 1 and, say, vessels as 2: thresholding would merge them, so it is
    refused without --label; with it, the airway alone is read."""
    from gabl_core.cli import main
    mask, affine = tube_mask()
    labelled = mask.astype(np.int16)
    labelled[:6, :6, :6] = 2                      # a "vessel" in a corner
    path = save_nifti(tmp_path / "labels.nii.gz", labelled, affine)
    err = raises(path, r"multi-label segmentation \(labels 1 \(\d+ voxels\), 2 \(216 voxels\)\)")
    assert "--label N" in err.fix
    a = load_airway(path, label=1)
    assert np.allclose(a.mesh.bounds, load_airway(save_nifti(tmp_path / "y.nii.gz", mask, affine)).mesh.bounds)
    err = raises(path, "has no voxel of label 7", label=7)
    assert "holds 1, 2" in err.fix
    assert main(["airway", "check", str(path)]) == 2
    assert "pass --label N" in capsys.readouterr().err
    assert main(["airway", "check", str(path), "--label", "1"]) == 0
    # a binary mask stored as 0/255 and a soft one are not label maps
    load_airway(save_nifti(tmp_path / "b255.nii.gz", mask * 255, affine))
    assert main(["airway", "info", str(path), "--label", "1", "--pitch", "0"]) == 2
    assert "--pitch 0 mm is out of range" in capsys.readouterr().err


def y_mesh(tmp_path) -> trimesh.Trimesh:
    mask, affine = tube_mask()
    return load_airway(save_nifti(tmp_path / "y.nii.gz", mask, affine)).mesh


def test_mesh_in_metres(tmp_path):
    mesh = y_mesh(tmp_path).copy()
    mesh.apply_scale(0.001)
    mesh.export(tmp_path / "y_m.stl")
    err = raises(tmp_path / "y_m.stl", "metres")
    assert "--units m" in err.fix
    a = load_airway(tmp_path / "y_m.stl", units="m")
    assert np.ptp(a.mesh.bounds, axis=0).max() > 50
    with pytest.warns(AirwayWarning, match="taken as metres"):
        load_airway(tmp_path / "y_m.stl", units="auto")
    mesh.apply_scale(1e6)                    # now in micrometres
    mesh.export(tmp_path / "y_um.stl")
    err = raises(tmp_path / "y_um.stl", "larger than a thorax: its units are not mm")
    assert "re-export it in mm" in err.fix


def test_nan_vertices(tmp_path):
    (tmp_path / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    raises(tmp_path / "nan.obj", "NaN")


def test_open_mesh(tmp_path):
    cyl = trimesh.creation.cylinder(radius=5, height=60, sections=32)
    tube = trimesh.Trimesh(cyl.vertices, cyl.faces[np.abs(cyl.face_normals[:, 2]) < 0.9])  # no caps
    tube.export(tmp_path / "open.ply")
    raises(tmp_path / "open.ply", "not watertight")
    small_hole = trimesh.Trimesh(cyl.vertices, cyl.faces[1:])  # one triangle missing: repaired
    small_hole.export(tmp_path / "hole.ply")
    with pytest.warns(AirwayWarning, match="holes"):
        with pytest.raises(AirwayError, match="blob"):  # repaired, then refused: a cylinder is no tree
            load_airway(tmp_path / "hole.ply")


def _vtk_text(mesh: trimesh.Trimesh, version5: bool) -> str:
    v, f = mesh.vertices, mesh.faces
    head = (f"# vtk DataFile Version {'5.1' if version5 else '4.2'}\n3D Slicer output. SPACE=LPS\n"
            "ASCII\nDATASET POLYDATA\n")
    pts = f"POINTS {len(v)} float\n" + "\n".join(" ".join(f"{x:.6f}" for x in p) for p in v) + "\n"
    if version5:
        cells = (f"POLYGONS {len(f) + 1} {f.size}\nOFFSETS vtktypeint64\n" + " ".join(map(str, range(0, f.size + 1, 3)))
                 + "\nCONNECTIVITY vtktypeint64\n" + " ".join(map(str, f.ravel())) + "\n")
    else:
        cells = f"POLYGONS {len(f)} {4 * len(f)}\n" + "\n".join("3 " + " ".join(map(str, t)) for t in f) + "\n"
    return head + pts + cells + f"CELL_DATA {len(f)}\n"


def _vtk_binary(mesh: trimesh.Trimesh) -> bytes:
    f = mesh.faces
    cells = np.concatenate([np.full((len(f), 1), 3), f], axis=1).astype(">i4")
    return (b"# vtk DataFile Version 4.2\nbinary\nBINARY\nDATASET POLYDATA\n"
            + f"POINTS {len(mesh.vertices)} float\n".encode() + mesh.vertices.astype(">f4").tobytes()
            + f"\nPOLYGONS {len(f)} {cells.size}\n".encode() + cells.tobytes() + b"\nCELL_DATA 1\n")


@pytest.mark.parametrize("kind", ["ascii4", "ascii5", "binary"])
def test_vtk_reader(tmp_path, kind):
    box = trimesh.creation.box(extents=[30, 20, 10])
    path = tmp_path / f"{kind}.vtk"
    if kind == "binary":
        path.write_bytes(_vtk_binary(box))
    else:
        path.write_text(_vtk_text(box, version5=kind == "ascii5"))
    v, f = read_vtk_polydata(path)
    assert np.allclose(v, box.vertices, atol=1e-5) and np.array_equal(f, box.faces)
    (tmp_path / "image.vtk").write_text("# vtk DataFile Version 4.2\nx\nASCII\nDATASET STRUCTURED_POINTS\n")
    raises(tmp_path / "image.vtk", "not POLYDATA")


def test_cli_errors_are_one_line(tmp_path, capsys):
    cases = [tmp_path / "missing.stl", tmp_path / "cloud.xyz"]
    cases[1].write_text("1 2 3\n")
    for path in cases:
        assert gabl_main(["airway", "check", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gabl airway: error:") and "Fix:" in err[0]


@needs_airways
def test_real_vtk_mesh_loads():
    a = load_airway(AIRWAYS / "siliconmodel3" / "AirwayModel_Peach_siliconmodel3.vtk")
    assert a.frame == "LPS" and a.mesh.is_watertight and len(a.mesh.faces) == 74584
    size = np.ptp(a.mesh.bounds, axis=0)
    assert 100 < size.max() < 300


@needs_airways
def test_real_mask_loads():
    a = load_airway(AIRWAYS / "med-mpd" / "patient1" / "bronchialTree.nii.gz")
    assert a.frame == "RAS" and a.mesh.is_watertight and a.components == 1
    assert 100_000 < len(a.mesh.faces) < 400_000
    assert 150 < np.ptp(a.mesh.bounds, axis=0).max() < 300


def test_fine_mask_is_meshed_coarser(tmp_path):
    mask, affine = tube_mask()
    path = save_nifti(tmp_path / "y.nii.gz", mask, affine)
    full = load_airway(path)
    with pytest.warns(AirwayWarning, match="coarser voxels"):
        small = load_airway(path, conf={"max_faces": len(full.mesh.faces) // 3})
    assert small.mesh.is_watertight and len(small.mesh.faces) <= len(full.mesh.faces) // 3
    assert np.allclose(small.mesh.bounds, full.mesh.bounds, atol=1.0)  # same place in the world
    assert abs(small.mesh.volume - full.mesh.volume) < 0.05 * full.mesh.volume
