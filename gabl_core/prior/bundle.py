"""The prior bundle: one self-describing, versioned file per patient (numpy .npz, no pickle).

Loadable without torch. Holds the centerline tree, the K anchors (positions, 4x4 poses T_ct_cam,
roll, tree adjacency), the K anchor depth maps (mm, 0 where no surface is hit), the intrinsics they
were rendered with, the canonical airway frame, optional anchor embeddings cached per model hash, and the
airway's surface (points and normals, for the wall alignment; a bundle made before it has none and still loads,
in the same version: `gabl prior add-surface` gives it one).
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..airway.tree import CenterlineTree
from ..camera import Intrinsics
from ..errors import BundleError
from ..fileio import atomic_path

BUNDLE_FORMAT = "gabl-prior"
BUNDLE_VERSION = 1


@dataclass
class PriorBundle:
    """anchor_positions: [K, 3] mm; anchor_poses: [K, 4, 4] T_ct_cam (REP-103 optical);
    anchor_roll: [K] rad; anchor_node: [K] index of the anchor's centerline node;
    anchor_edges: [K-1, 2] (parent, child) anchor indices, a tree rooted at the trachea;
    anchor_depths: [K, h, w] float32 mm; canonical_from_ct: [4, 4] rigid transform to the
    patient-independent airway frame the network sees (origin at the carina, see docs/architecture.md).
    view_sets V (AnchorConf.views; 1: the paper's anchors): the K anchors are V sets of K / V, set v the
    same centres seen along tilted axes (anchors v K/V .. (v+1) K/V - 1), and anchor_edges holds one copy
    of the anchor tree per set, V (K/V - 1) edges."""
    tree: CenterlineTree
    anchor_positions: np.ndarray
    anchor_poses: np.ndarray
    anchor_roll: np.ndarray
    anchor_node: np.ndarray
    anchor_edges: np.ndarray
    anchor_depths: np.ndarray
    intrinsics: Intrinsics
    canonical_from_ct: np.ndarray
    source: dict = field(default_factory=dict)   # {"name", "sha256" (of the mesh), "frame": RAS|LPS|unknown, "units": "mm"}
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)  # model hash -> [K, d]
    version: int = BUNDLE_VERSION
    view_sets: int = 1
    surface_points: np.ndarray | None = None    # [P, 3] float32 mm: points on the airway's surface, by area (wall alignment)
    surface_normals: np.ndarray | None = None   # [P, 3] float32: their unit normals (None: a prior built before them)

    def __post_init__(self):
        K, V = len(self.anchor_positions), self.view_sets
        if V < 1 or K % V or len(self.anchor_edges) != K - V:
            raise BundleError(f"prior bundle has {K} anchors in {V} view sets with {len(self.anchor_edges)} edges, "
                              f"expected a multiple of {V} anchors and one tree ({K // max(V, 1) - 1} edges) per set",
                              "rebuild it with `gabl prior build`")
        if (self.surface_points is None) != (self.surface_normals is None) or (
                self.surface_points is not None and (self.surface_points.ndim != 2 or self.surface_points.shape[1] != 3
                                                     or self.surface_points.shape != self.surface_normals.shape)):
            raise BundleError("prior bundle's surface points and normals do not match "
                              f"({None if self.surface_points is None else list(self.surface_points.shape)} and "
                              f"{None if self.surface_normals is None else list(self.surface_normals.shape)})",
                              "rebuild it with `gabl prior build`")
        if self.surface_points is not None and (len(self.surface_points) == 0 or not (
                np.all(np.isfinite(self.surface_points)) and np.all(np.isfinite(self.surface_normals)))):
            raise BundleError(f"prior bundle's surface has {len(self.surface_points)} points, or non-finite ones",
                              "add it again with `gabl prior add-surface`, or rebuild the prior with `gabl prior build`")

    @property
    def has_surface(self) -> bool:
        """Whether the bundle holds the airway's surface (priors built before the wall alignment do not)."""
        return self.surface_points is not None

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_positions)

    @property
    def anchors_per_view(self) -> int:
        """K / V: anchors in one view set (all of them without view sets)."""
        return self.num_anchors // self.view_sets

    def view_set(self, v: int) -> slice:
        """The anchor indices of view set v (0: the paper's look-at anchors)."""
        k = self.anchors_per_view
        return slice(v * k, (v + 1) * k)

    def filter_edges(self) -> np.ndarray:
        """[E, 2] the anchor tree of every view set plus a link from each anchor to its other views (zero
        length: the same centre), the graph the anchor filter moves along (runtime/anchor_filter.py)."""
        k = np.arange(self.anchors_per_view)
        links = [np.stack([k, k + v * len(k)], 1) for v in range(1, self.view_sets)]
        return np.concatenate([self.anchor_edges.astype(np.int64).reshape(-1, 2)] + links)

    def anchor_adjacency(self, view_set: int | None = None) -> np.ndarray:
        """[K, K] symmetric 0/1 adjacency of the anchor trees (no self loops; block diagonal over the view
        sets), or [K/V, K/V] that of view set `view_set`'s tree, in its own indices."""
        K = self.num_anchors if view_set is None else self.anchors_per_view
        e = (self.anchor_edges if view_set is None else
             self.anchor_edges[view_set * (K - 1):(view_set + 1) * (K - 1)] - view_set * K)
        A = np.zeros((K, K), dtype=np.float32)
        A[e[:, 0], e[:, 1]] = 1
        A[e[:, 1], e[:, 0]] = 1
        return A

    # --- file io ------------------------------------------------------------------
    def save(self, path: str | Path, overwrite: bool = True) -> Path:
        path = Path(path)
        meta = {"format": BUNDLE_FORMAT, "version": self.version, "view_sets": self.view_sets, "source": self.source,
                "intrinsics": self.intrinsics.to_dict(), "tree": self.tree.meta(),
                "embeddings": sorted(self.embeddings)}
        arrays = dict(self.tree.to_arrays())
        arrays.update(anchor_positions=self.anchor_positions.astype(np.float64),
                      anchor_poses=self.anchor_poses.astype(np.float64),
                      anchor_roll=self.anchor_roll.astype(np.float64),
                      anchor_node=self.anchor_node.astype(np.int64),
                      anchor_edges=self.anchor_edges.astype(np.int64),
                      anchor_depths=self.anchor_depths.astype(np.float32),
                      canonical_from_ct=self.canonical_from_ct.astype(np.float64))
        if self.has_surface:
            arrays.update(surface_points=self.surface_points.astype(np.float32),
                          surface_normals=self.surface_normals.astype(np.float32))
        for i, key in enumerate(sorted(self.embeddings)):
            arrays[f"embedding_{i}"] = self.embeddings[key].astype(np.float32)
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with atomic_path(path, overwrite=overwrite) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PriorBundle":
        path = Path(path)
        if path.is_dir():   # a case folder or `gabl simulate --demo`'s: the bundle is a file inside it
            inside = sorted(path.glob("*.npz"))
            raise BundleError(f"prior bundle {path} is a folder; a prior bundle is an .npz file",
                              f"pass {inside[0]}" if len(inside) == 1 else
                              "pass the .npz file `gabl prior build AIRWAY --out FILE.npz` wrote")
        if not path.is_file():
            raise BundleError(f"prior bundle {path} does not exist",
                              "build one with `gabl prior build AIRWAY --out FILE`")
        if not zipfile.is_zipfile(path):   # else np.load suggests unpickling it (never for a bundle)
            raise BundleError(f"{path} is not a readable prior bundle (not an .npz archive)",
                              "rebuild it with `gabl prior build`")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(arrays.pop("meta").tobytes().decode())
        except Exception as e:  # noqa: BLE001 - any decoding failure means the same thing
            raise BundleError(f"{path} is not a readable prior bundle ({type(e).__name__}: {e})",
                              "rebuild it with `gabl prior build`") from None
        if meta.get("format") != BUNDLE_FORMAT:
            raise BundleError(f"{path} is not a GABL prior bundle", "build one with `gabl prior build`")
        if meta.get("version") != BUNDLE_VERSION:
            raise BundleError(f"{path} is prior bundle version {meta.get('version')}, this gabl reads "
                              f"version {BUNDLE_VERSION}", "rebuild it with this version's `gabl prior build`")
        return cls(tree=CenterlineTree.from_arrays(arrays, meta["tree"]), view_sets=int(meta.get("view_sets", 1)),
                   anchor_positions=arrays["anchor_positions"], anchor_poses=arrays["anchor_poses"],
                   anchor_roll=arrays["anchor_roll"], anchor_node=arrays["anchor_node"],
                   anchor_edges=arrays["anchor_edges"], anchor_depths=arrays["anchor_depths"],
                   intrinsics=Intrinsics.from_dict(meta["intrinsics"]),
                   canonical_from_ct=arrays["canonical_from_ct"], source=meta["source"],
                   embeddings={k: arrays[f"embedding_{i}"] for i, k in enumerate(meta["embeddings"])},
                   version=meta["version"], surface_points=arrays.get("surface_points"),
                   surface_normals=arrays.get("surface_normals"))

    def check_compatible(self, depth_size: tuple[int, int], intrinsics: Intrinsics, what: str = "the model") -> None:
        """Raise BundleError unless the anchor depth maps have the size and intrinsics `what` expects."""
        h, w = self.anchor_depths.shape[1:]
        if (h, w) != tuple(depth_size) or not self.intrinsics.close_to(intrinsics):
            raise BundleError(
                f"prior bundle depth maps are {w}x{h} with {self.intrinsics}, but {what} expects "
                f"{depth_size[1]}x{depth_size[0]} with {intrinsics}",
                "rebuild the prior for this model: `gabl prior build AIRWAY --model MODEL_DIR --out FILE --overwrite`")


def mesh_sha256(vertices: np.ndarray, faces: np.ndarray) -> str:
    """A content hash of a mesh, to tie priors and datasets to the airway they came from."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.round(vertices, 4), dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return h.hexdigest()
