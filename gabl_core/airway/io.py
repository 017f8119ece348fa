"""Load an airway (NIfTI segmentation mask or surface mesh) as one watertight mesh in mm, CT frame.

Masks (.nii, .nii.gz) are thresholded, reduced to their largest connected component and turned
into a surface by marching cubes in the world frame of the affine (nibabel's RAS+). Meshes (STL,
OBJ, PLY, legacy VTK POLYDATA) are read as they are; units and frame come from the file or the
caller. Every problem raises AirwayError naming the fix; recoverable ones are warnings.
"""
from __future__ import annotations

import argparse
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..errors import AirwayError
from ..prior.bundle import mesh_sha256

MASK_SUFFIXES = (".nii", ".nii.gz")
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".vtk")

default_conf = {
    "min_extent_mm": 20.0,      # an airway narrower than this in every direction is not in mm
    "max_extent_mm": 1000.0,    # ... and one longer than this is not either (a whole adult thorax is ~400)
    "auto_metres_below": 1.0,   # --units auto: an extent below this (in file units) means metres
    "max_solidity": 0.6,        # volume / convex-hull volume above this: a blob, not a tree
    "mc_step": 1,               # marching-cubes step in voxels (1 keeps 2-3 mm bronchi)
    "max_faces": 400_000,       # larger surfaces are refused with a fix (rendering cost)
}


class AirwayWarning(UserWarning):
    """Something was fixed on loading (components dropped, holes filled, units guessed)."""


@dataclass
class Airway:
    """mesh: watertight surface in mm, CT frame; mask: [X, Y, Z] bool and affine: [4, 4]
    (voxel -> world mm) when loaded from NIfTI; warnings: what was fixed on loading."""
    mesh: trimesh.Trimesh
    frame: str                     # "RAS" | "LPS" | "unknown"
    source: Path
    sha256: str
    mask: np.ndarray | None = None
    affine: np.ndarray | None = None
    components: int = 1            # connected parts in the file (the largest was kept)
    warnings: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.source.name.removesuffix(".gz").rsplit(".", 1)[0]


def _warn(msgs: list[str], msg: str) -> None:
    msgs.append(msg)
    warnings.warn(msg, AirwayWarning, stacklevel=3)


def suffix_of(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def seed_arg(text: str) -> int:
    """argparse type of every --seed: a non-negative int (numpy's generators refuse negative seeds
    with a bare ValueError, minutes into a run)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative: seeds are integers >= 0")
    return value


def add_read_args(p) -> None:
    """How to read an airway file: the options of every command that takes one (airway, prior, simulate)."""
    p.add_argument("--units", choices=("mm", "m", "auto"), default="mm",
                   help="units of a mesh's coordinates (default mm; auto: metres if under 1 unit across)")
    p.add_argument("--threshold", type=float, default=0.5, help="mask threshold for soft masks (default 0.5)")
    p.add_argument("--label", type=int, default=None,
                   help="the airway's value in a multi-label mask (refused without it; default: a binary mask)")


def read_args(args) -> dict:
    """add_read_args' values -> load_airway keywords."""
    return {"units": args.units, "threshold": args.threshold, "label": args.label}


def load_airway(path: str | Path, units: str = "mm", threshold: float = 0.5, conf: dict | None = None,
                label: int | None = None) -> Airway:
    """Load a mask or mesh. units: "mm" | "m" | "auto" (of a mesh; masks carry mm in their affine);
    label: the airway's value in a multi-label mask (None: a binary or soft mask, cut at threshold)."""
    conf = {**default_conf, **(conf or {})}
    path = Path(path)
    if path.is_dir() and (path / "airway.ply").is_file():  # a `gabl airway generate` folder
        path = path / "airway.ply"
    if units not in ("mm", "m", "auto"):
        raise AirwayError(f"unknown units '{units}'", "use --units mm, m or auto")
    if not path.is_file():
        raise AirwayError(f"airway file {path} does not exist", "check the path (a .nii/.nii.gz mask or an "
                          "STL/OBJ/PLY/VTK mesh)")
    suffix = suffix_of(path)
    msgs: list[str] = []
    mask = affine = None
    parts = 1
    if suffix in MASK_SUFFIXES:
        mask, affine, parts = read_mask(path, threshold, msgs, label)
        vertices, faces, zoom = mask_surface_capped(mask, affine, conf["mc_step"], conf["max_faces"])
        if zoom < 1.0:
            _warn(msgs, f"{path.name}: the surface would exceed {conf['max_faces']} faces; made it from "
                        f"coarser voxels ({len(faces)} faces)")
        frame = "RAS"  # nibabel's affine maps voxels to RAS+ world coordinates
    elif suffix in MESH_SUFFIXES:
        vertices, faces, frame = read_mesh(path)
    else:
        raise AirwayError(f"{path.name}: unknown airway format '{suffix or path.name}'",
                          "give a NIfTI mask (.nii, .nii.gz) or a mesh (.stl, .obj, .ply, .vtk)")
    if len(faces) == 0:
        raise AirwayError(f"{path.name} has no surface triangles", "check that the file holds a surface mesh")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise AirwayError(f"{path.name} has {bad} vertices with NaN or infinite coordinates",
                          "re-export the mesh from its source (the file is corrupt)")
    vertices = _to_mm(vertices, units, path.name, conf, msgs)
    mesh, surface_parts = _clean_mesh(trimesh.Trimesh(vertices, faces, process=True), path.name, msgs)
    if len(mesh.faces) > conf["max_faces"]:
        raise AirwayError(f"{path.name} has {len(mesh.faces)} faces (more than {conf['max_faces']})",
                          "decimate the mesh (e.g. MeshLab quadric edge collapse) to fewer faces")
    _check_not_blob(mesh, path.name, conf)
    return Airway(mesh=mesh, frame=frame, source=path, sha256=mesh_sha256(mesh.vertices, mesh.faces),
                  mask=mask, affine=affine, components=max(parts, surface_parts), warnings=msgs)


# --- masks -----------------------------------------------------------------------------
def _label_counts(data: np.ndarray, most: int = 64) -> dict[int, int] | None:
    """Voxels per non-zero value of an integer-valued image with 2..most such values (a multi-label
    segmentation), else None (a binary mask, or a soft one whose values are not whole numbers)."""
    nz = data[data != 0]   # the labelled voxels: a small share of a CT volume
    if not np.issubdtype(nz.dtype, np.integer):
        nz = nz[np.isfinite(nz)]
        if not np.array_equal(nz, np.round(nz)):
            return None
    values, counts = np.unique(nz, return_counts=True)
    if not 2 <= len(values) <= most:
        return None
    return {int(v): int(c) for v, c in zip(values, counts)}


def read_mask(path: Path, threshold: float, msgs: list[str], label: int | None = None
              ) -> tuple[np.ndarray, np.ndarray, int]:
    """-> mask: [X, Y, Z] bool (largest 26-connected component), affine: [4, 4] voxel -> RAS mm,
    number of components found."""
    import nibabel as nib
    from scipy import ndimage

    try:
        img = nib.load(str(path))
        data = np.asarray(img.dataobj)
    except Exception as e:  # noqa: BLE001 - nibabel raises many types for a bad file
        raise AirwayError(f"{path.name} is not a readable NIfTI file ({type(e).__name__}: {e})",
                          "re-export the segmentation as .nii.gz") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise AirwayError(f"{path.name} is a {data.ndim}-D image, not a 3-D mask", "give a 3-D airway mask")
    if label is not None:
        mask = data == label
        if not mask.any():
            present = np.unique(data[data != 0])[:10]
            raise AirwayError(f"{path.name} has no voxel of label {label}",
                              "pass the airway's label; the file holds "
                              + (", ".join(f"{v:g}" for v in present) or "no non-zero voxel"))
    elif (labels := _label_counts(data)) is not None:
        # Thresholding would merge the airway with whatever else is labelled (vessels, lobes).
        listed = ", ".join(f"{v} ({c} voxels)" for v, c in list(labels.items())[:8])
        raise AirwayError(f"{path.name} is a multi-label segmentation (labels {listed})",
                          "pass --label N, the airway's label")
    else:
        with np.errstate(invalid="ignore"):
            mask = data > threshold  # NaN compares False
    if not mask.any():
        raise AirwayError(f"{path.name}: the mask is empty (no voxel above {threshold}, max "
                          f"{float(np.nanmax(data)) if data.size else 0:g})",
                          "check the file is the airway segmentation, or lower --threshold")
    box = bbox_slices(mask)  # label only the occupied box (speed)
    labels, n = ndimage.label(mask[box], structure=np.ones((3, 3, 3)))
    if n > 1:
        sizes = np.bincount(labels.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        mask = np.zeros_like(mask)
        mask[box] = labels == keep
        _warn(msgs, f"{path.name}: the mask has {n} connected components; kept the largest "
                    f"({sizes[keep - 1]} voxels), dropped {n - 1} ({int(sizes.sum() - sizes[keep - 1])} voxels)")
    return mask, np.asarray(img.affine, dtype=np.float64), n


def bbox_slices(mask: np.ndarray) -> tuple[slice, ...]:
    """The smallest box holding every True voxel of a non-empty [X, Y, Z] mask."""
    out = []
    for axis in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)


def mask_surface(mask: np.ndarray, affine: np.ndarray, step: int = 1,
                 zoom: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes on the cropped, zero-padded mask (resampled by `zoom` < 1 for fewer faces;
    step sizes > 1 leave holes) -> vertices: [V, 3] world mm, faces: [F, 3]."""
    from scipy import ndimage
    from skimage import measure

    box = bbox_slices(mask)
    crop = np.pad(mask[box], 1).astype(np.float32)
    scale = np.ones(3)
    if zoom < 1.0:
        n = np.array(crop.shape)
        n_new = np.maximum(np.round(n * zoom).astype(int), 3)
        crop = ndimage.zoom(crop, (n_new - 1) / (n - 1), order=1)  # output i' samples input i' * scale
        scale = (n - 1) / (np.array(crop.shape) - 1)
    verts, faces, _, _ = measure.marching_cubes(crop, 0.5, step_size=step, allow_degenerate=False)
    ijk = verts * scale + np.array([s.start for s in box]) - 1
    xyz = ijk @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:  # a mirroring affine flips the winding
        faces = faces[:, ::-1]
    return xyz, faces.astype(np.int64)


def mask_surface_capped(mask: np.ndarray, affine: np.ndarray, step: int, max_faces: int
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """mask_surface, from coarser voxels where it would exceed max_faces -> (vertices, faces, zoom used)."""
    vertices, faces = mask_surface(mask, affine, step)
    if len(faces) <= max_faces:
        return vertices, faces, 1.0
    zoom = 0.95 * np.sqrt(max_faces / len(faces))  # faces scale with voxel area
    return (*mask_surface(mask, affine, step, zoom=zoom), zoom)


# --- meshes ----------------------------------------------------------------------------
_SPACE = re.compile(rb"SPACE\s*=\s*(RAS|LPS)", re.IGNORECASE)


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """-> vertices: [V, 3] (file units), faces: [F, 3], frame from a 3D Slicer 'SPACE=' header."""
    with open(path, "rb") as f:
        head = f.read(512)
    m = _SPACE.search(head)
    frame = m.group(1).decode().upper() if m else "unknown"
    try:
        if suffix_of(path) == ".vtk":
            vertices, faces = read_vtk_polydata(path)
        else:
            loaded = trimesh.load(str(path), process=False, force="mesh")
            vertices, faces = np.asarray(loaded.vertices, float), np.asarray(loaded.faces, np.int64)
    except AirwayError:
        raise
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for a bad file
        raise AirwayError(f"{path.name} is not a readable mesh ({type(e).__name__}: {e})",
                          "re-export it as binary STL or PLY") from None
    return vertices, faces.reshape(-1, 3), frame


_VTK_DTYPES = {"float": "f4", "double": "f8", "int": "i4", "unsigned_int": "u4", "long": "i8",
               "unsigned_long": "u8", "vtktypeint64": "i8", "vtktypeint32": "i4", "short": "i2",
               "unsigned_short": "u2", "char": "i1", "unsigned_char": "u1"}


class _VtkReader:
    """A cursor over a legacy VTK file: header lines as text, data blocks ASCII or big-endian binary."""

    def __init__(self, data: bytes, binary: bool, pos: int):
        self.data, self.binary, self.pos = data, binary, pos

    def line(self) -> str | None:
        while self.pos < len(self.data):
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            text = self.data[self.pos:end].decode("latin-1").strip()
            self.pos = end + 1
            if text:
                return text
        return None

    def array(self, n: int, dtype: str) -> np.ndarray:
        code = _VTK_DTYPES.get(dtype.lower())
        if code is None:
            raise ValueError(f"unsupported VTK data type '{dtype}'")
        if self.binary:
            size = n * np.dtype(code).itemsize
            out = np.frombuffer(self.data, dtype=">" + code, count=n, offset=self.pos)
            self.pos += size
            return out.astype(code)
        # ASCII: numbers may span lines; read tokens until n are found
        values: list[bytes] = []
        while len(values) < n:
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            values += self.data[self.pos:end].split()
            self.pos = end + 1
            if self.pos > len(self.data) and len(values) < n:
                raise ValueError("file ends inside a data block")
        return np.array(values[:n], dtype=code)


def read_vtk_polydata(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Legacy VTK POLYDATA (ASCII or BINARY; file versions < 5 with counted cells and >= 5 with
    OFFSETS/CONNECTIVITY) -> vertices: [V, 3], faces: [F, 3] (polygons fan-triangulated, strips split)."""
    data = path.read_bytes()
    lines = data.split(b"\n", 4)
    if not lines[0].startswith(b"# vtk DataFile") or len(lines) < 5:
        raise AirwayError(f"{path.name} is not a legacy VTK file", "export the surface as legacy .vtk, STL or PLY")
    fmt, dataset = lines[2].strip().upper(), lines[3].strip().upper().split()
    if dataset[-1:] != [b"POLYDATA"]:
        raise AirwayError(f"{path.name} is a VTK {b' '.join(dataset[1:]).decode()} dataset, not POLYDATA",
                          "export the airway surface (a model, not a volume) as .vtk, STL or PLY")
    r = _VtkReader(data, fmt == b"BINARY", sum(len(x) + 1 for x in lines[:4]))
    points, faces = None, []
    while (text := r.line()) is not None:
        key, *args = text.split()
        key = key.upper()
        if key == "POINTS":
            points = r.array(3 * int(args[0]), args[1]).reshape(-1, 3).astype(np.float64)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS", "LINES", "VERTICES"):
            cells = _read_cells(r, int(args[0]), int(args[1]))
            if key == "POLYGONS":
                faces += [c[[0, i, i + 1]] for c in cells for i in range(1, len(c) - 1)]
            elif key == "TRIANGLE_STRIPS":
                faces += [c[[i, i + 1, i + 2]] if i % 2 == 0 else c[[i + 1, i, i + 2]]
                          for c in cells for i in range(len(c) - 2)]
        elif key in ("POINT_DATA", "CELL_DATA", "METADATA"):
            break  # attributes follow: the geometry is complete
    if points is None:
        raise AirwayError(f"{path.name} has no POINTS", "export the airway surface again")
    return points, np.array(faces, dtype=np.int64).reshape(-1, 3)


def _read_cells(r: _VtkReader, n: int, size: int) -> list[np.ndarray]:
    if r.data[r.pos:r.pos + 64].lstrip().upper().startswith(b"OFFSETS"):  # version 5: offsets + connectivity
        offsets = r.array(n, r.line().split()[1]).astype(np.int64)
        conn = r.array(size, r.line().split()[1]).astype(np.int64)
        return [conn[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
    flat = r.array(size, "int").astype(np.int64)
    if len(flat) and (flat[0] == 3) and len(flat) == 4 * n and (flat[::4] == 3).all():
        return list(flat.reshape(n, 4)[:, 1:])  # all triangles: fast path
    cells, i = [], 0
    for _ in range(n):
        k = flat[i]
        cells.append(flat[i + 1:i + 1 + k])
        i += k + 1
    return cells


# --- checks ----------------------------------------------------------------------------
def _to_mm(vertices: np.ndarray, units: str, name: str, conf: dict, msgs: list[str]) -> np.ndarray:
    extent = float(np.ptp(vertices, axis=0).max())
    if units == "m" or (units == "auto" and extent < conf["auto_metres_below"]):
        if units == "auto":
            _warn(msgs, f"{name}: {extent:.3g} units across, taken as metres (scaled by 1000)")
        vertices = vertices * 1000.0
    elif extent < conf["min_extent_mm"]:
        raise AirwayError(f"{name} is only {extent:.3g} mm across: a trachea alone is ~100 mm long, so "
                          "the mesh is probably in metres", "pass --units m (or --units auto)")
    extent = float(np.ptp(vertices, axis=0).max())
    if extent > conf["max_extent_mm"]:   # else the centerline's voxel grid alone would fill the memory
        raise AirwayError(f"{name} is {extent:.3g} mm across, larger than a thorax: its units are not mm",
                          "re-export it in mm (a mask: check its voxel spacing; a mesh in metres: --units m)")
    return vertices


def _clean_mesh(mesh: trimesh.Trimesh, name: str, msgs: list[str]) -> tuple[trimesh.Trimesh, int]:
    """Keep the largest component; repair small holes; orient outwards. Raise if still open.
    -> (mesh, number of components found)."""
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        areas = np.array([p.area for p in parts])
        mesh = parts[int(np.argmax(areas))]
        _warn(msgs, f"{name}: the surface has {len(parts)} separate components; kept the largest "
                    f"({len(mesh.faces)} faces), dropped {len(parts) - 1}")
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
            raise AirwayError(f"{name} is not watertight ({open_edges} open edges after hole filling)",
                              "close the surface (e.g. 3D Slicer 'Surface toolbox' fill holes, MeshLab "
                              "'close holes'), or give the segmentation mask instead")
        _warn(msgs, f"{name}: the surface had holes; filled them")
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return mesh, len(parts)


def _check_not_blob(mesh: trimesh.Trimesh, name: str, conf: dict) -> None:
    solidity = mesh.volume / max(mesh.convex_hull.volume, 1e-9)
    if solidity > conf["max_solidity"]:
        raise AirwayError(f"{name} is a blob, not an airway tree (it fills {solidity:.0%} of its convex hull; "
                          "a bronchial tree fills well under half)",
                          "give the airway lumen segmentation (trachea and bronchi), not a lung or body mask")


def read_polylines_obj(path: str | Path) -> list[np.ndarray]:
    """Polylines of an OBJ file ('v' points and 'l' lines; all points in order if no 'l') -> [[M, 3]]."""
    verts, lines = [], []
    for text in Path(path).read_text().splitlines():
        if text.startswith("v "):
            verts.append([float(x) for x in text.split()[1:4]])
        elif text.startswith("l "):
            lines.append([int(x.split("/")[0]) - 1 for x in text.split()[1:]])
    verts = np.array(verts, dtype=np.float64)
    return [verts[idx] for idx in lines] if lines else [verts]
