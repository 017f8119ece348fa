"""The airway centerline tree: nodes with radii, directed edges from the trachea, branches."""
from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Branch:
    """One airway segment between two bifurcations (or a bifurcation and a tip)."""
    id: int
    parent: int            # parent branch id, -1 for the trachea
    generation: int        # 0 = trachea, 1 = main bronchi, ...
    nodes: list[int]       # node indices, proximal -> distal
    name: str = ""         # anatomical name where known ("trachea", "right main bronchus", ...)


@dataclass
class CenterlineTree:
    """points: [N, 3] mm (CT frame); radii: [N] mm; edges: [E, 2] (parent, child) node indices,
    directed away from `root` (the open end of the trachea); node_branch: [N] branch id per node."""
    points: np.ndarray
    radii: np.ndarray
    edges: np.ndarray
    root: int
    node_branch: np.ndarray
    branches: list[Branch] = field(default_factory=list)

    # --- derived views -------------------------------------------------------------
    def digraph(self) -> nx.DiGraph:
        g = nx.DiGraph()
        g.add_nodes_from(range(len(self.points)))
        g.add_edges_from(map(tuple, self.edges.tolist()))
        return g

    def parent_of(self) -> np.ndarray:
        """[N] parent node index, -1 at the root."""
        parent = np.full(len(self.points), -1, dtype=np.int64)
        parent[self.edges[:, 1]] = self.edges[:, 0]
        return parent

    def tips(self) -> np.ndarray:
        deg_out = np.bincount(self.edges[:, 0], minlength=len(self.points))
        return np.flatnonzero(deg_out == 0)

    def total_length(self) -> float:
        return float(np.linalg.norm(self.points[self.edges[:, 0]] - self.points[self.edges[:, 1]], axis=1).sum())

    def max_generation(self) -> int:
        return max(b.generation for b in self.branches) if self.branches else 0

    def branch_names(self) -> list[str]:
        return [b.name or f"branch {b.id} (generation {b.generation})" for b in self.branches]

    def nearest_node(self, xyz: np.ndarray) -> np.ndarray:
        """xyz: [M, 3] -> [M] index of the nearest centerline node."""
        return cKDTree(self.points).query(np.atleast_2d(xyz))[1]

    def nearest_branch(self, xyz: np.ndarray) -> np.ndarray:
        """xyz: [M, 3] -> [M] branch id of the nearest centerline node."""
        return self.node_branch[self.nearest_node(xyz)]

    # --- serialisation (numpy arrays + json-able meta, no pickle) -------------------
    def to_arrays(self, prefix: str = "tree_") -> dict[str, np.ndarray]:
        return {
            prefix + "points": self.points.astype(np.float64),
            prefix + "radii": self.radii.astype(np.float64),
            prefix + "edges": self.edges.astype(np.int64),
            prefix + "node_branch": self.node_branch.astype(np.int64),
        }

    def meta(self) -> dict:
        return {"root": int(self.root),
                "branches": [{"id": b.id, "parent": b.parent, "generation": b.generation,
                              "nodes": [int(n) for n in b.nodes], "name": b.name} for b in self.branches]}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict, prefix: str = "tree_") -> "CenterlineTree":
        return cls(points=np.asarray(arrays[prefix + "points"]), radii=np.asarray(arrays[prefix + "radii"]),
                   edges=np.asarray(arrays[prefix + "edges"]), root=int(meta["root"]),
                   node_branch=np.asarray(arrays[prefix + "node_branch"]),
                   branches=[Branch(**b) for b in meta["branches"]])
