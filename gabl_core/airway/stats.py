"""Morphometry of a CenterlineTree, the same code for procedural and real (extracted) airways.

Per branch: diameter = 2 * median node radius; length = arc length from the bifurcation (the
parent's last node) to the branch's last node; branching angle = angle between the parent's
direction over its distal half and the child's direction over its proximal half.
"""
from __future__ import annotations

import numpy as np

from .tree import CenterlineTree

default_conf = {
    "direction_fraction": 0.5,  # share of a branch's arc used for its direction at a bifurcation
}


def _polyline(tree: CenterlineTree, parent: np.ndarray, nodes: list[int]) -> np.ndarray:
    """[M, 3] points of a branch, starting at its bifurcation node where it has one."""
    idx = list(nodes)
    if parent[idx[0]] >= 0:
        idx = [int(parent[idx[0]])] + idx
    return tree.points[idx]


def _direction(line: np.ndarray, distal: bool, fraction: float) -> np.ndarray | None:
    """Unit direction of the proximal (or distal) `fraction` of a polyline's arc; None if degenerate."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-9:
        return None
    lo, hi = (s[-1] * (1 - fraction), s[-1]) if distal else (0.0, s[-1] * fraction)
    pa, pb = (np.array([np.interp(x, s, line[:, k]) for k in range(3)]) for x in (lo, hi))
    v = pb - pa
    n = np.linalg.norm(v)
    return None if n < 1e-9 else v / n


def branch_records(tree: CenterlineTree, conf: dict | None = None) -> list[dict]:
    """-> one dict per branch: id, parent, generation, name, diameter_mm, length_mm, angle_deg
    (to the parent; None for the trachea or a degenerate branch)."""
    conf = {**default_conf, **(conf or {})}
    parent = tree.parent_of()
    by_id = {b.id: b for b in tree.branches}
    lines = {b.id: _polyline(tree, parent, b.nodes) for b in tree.branches}
    out = []
    for b in tree.branches:
        line = lines[b.id]
        rec = {"id": b.id, "parent": b.parent, "generation": b.generation, "name": b.name,
               "diameter_mm": float(2 * np.median(tree.radii[b.nodes])),
               "length_mm": float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum()), "angle_deg": None}
        if b.parent in by_id:
            dp = _direction(lines[b.parent], True, conf["direction_fraction"])
            dc = _direction(line, False, conf["direction_fraction"])
            if dp is not None and dc is not None:
                rec["angle_deg"] = float(np.degrees(np.arccos(np.clip(dp @ dc, -1.0, 1.0))))
        out.append(rec)
    return out


def tree_summary(tree: CenterlineTree, conf: dict | None = None) -> dict:
    """Whole-tree figures: tips, max_generation, branches, trachea length/diameter, main bronchi
    angles from the tracheal axis (where the branches are named), per-generation means."""
    recs = branch_records(tree, conf)
    named = {r["name"]: r for r in recs if r["name"]}
    trachea = named.get("trachea") or next(r for r in recs if r["generation"] == 0)
    out = {"tips": int(len(tree.tips())), "max_generation": int(tree.max_generation()), "branches": len(recs),
           "trachea_length_mm": trachea["length_mm"], "trachea_diameter_mm": trachea["diameter_mm"]}
    for side in ("right", "left"):
        r = named.get(f"{side} main bronchus")
        out[f"{side}_main_angle_deg"] = r["angle_deg"] if r else None
        out[f"{side}_main_length_mm"] = r["length_mm"] if r else None
        out[f"{side}_main_diameter_mm"] = r["diameter_mm"] if r else None
    return out


def per_generation(records: list[dict], key: str, max_generation: int) -> list[list[float]]:
    """-> [G + 1] lists of `key` values per generation (None values skipped)."""
    vals: list[list[float]] = [[] for _ in range(max_generation + 1)]
    for r in records:
        if r["generation"] <= max_generation and r[key] is not None:
            vals[r["generation"]].append(r[key])
    return vals


def mean_sd(values) -> tuple[float, float, int]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)
