"""`gabl bench airways`: procedural airway statistics beside the real CT airways.

The same morphometry code (gabl_core/airway/stats.py) runs on the generator's exact trees and on the
centerlines extracted from the real airways in ../shared/airways/. Per-generation figures pool the
branches of all trees (mean ± sd over branches); whole-tree figures are mean ± sd over trees.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..report import emit, table
from . import stats

REAL_DIR = Path(__file__).resolve().parents[3] / "shared" / "airways"
TREE_KEYS = ["trachea_length_mm", "trachea_diameter_mm", "right_main_angle_deg", "left_main_angle_deg",
             "right_main_length_mm", "left_main_length_mm", "right_main_diameter_mm", "left_main_diameter_mm",
             "tips", "max_generation", "branches"]


def collect(trees: list, max_generation: int) -> dict:
    """trees: CenterlineTrees -> {metric: [values]} (per-tree and per-generation pooled)."""
    out: dict[str, list[float]] = {k: [] for k in TREE_KEYS}
    for g in range(max_generation + 1):
        out[f"diameter g{g} mm"], out[f"length g{g} mm"] = [], []
        if g:
            out[f"angle g{g} deg"] = []
    for tree in trees:
        s = stats.tree_summary(tree)
        for k in TREE_KEYS:
            if s[k] is not None:
                out[k].append(s[k])
        recs = stats.branch_records(tree)
        for key, label, unit in (("diameter_mm", "diameter", "mm"), ("length_mm", "length", "mm"),
                                 ("angle_deg", "angle", "deg")):
            for g, vals in enumerate(stats.per_generation(recs, key, max_generation)):
                if f"{label} g{g} {unit}" in out:
                    out[f"{label} g{g} {unit}"] += vals
    return out


def _cell(values: list[float]) -> str:
    m, sd, n = stats.mean_sd(values)
    return "-" if n == 0 else f"{m:.1f} ± {sd:.1f} ({n})"


def real_airway_paths(root: Path) -> list[Path]:
    return sorted(list(root.glob("**/*.nii.gz")) + list(root.glob("**/*.vtk")))


def main(argv: list[str], prog: str = "gabl bench airways") -> int:
    from .procedural import default_conf, generate_airway, merge_conf

    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="procedural airways to generate (seeds 0..N-1)")
    ap.add_argument("--real", default=str(REAL_DIR), help="folder of real airways (NIfTI masks, VTK meshes)")
    ap.add_argument("--no-real", action="store_true", help="generator statistics only")
    ap.add_argument("--max-real", type=int, default=None, help="use at most this many real airways")
    ap.add_argument("--generations", type=int, default=default_conf["max_generation"],
                    help="report generations 0..G (also the generator's deepest generation)")
    ap.add_argument("--json", action="store_true", help="also print the result as one JSON line, last")
    args = ap.parse_args(argv)
    G = args.generations
    conf = merge_conf({"max_generation": G})

    trees, gen_s, faces, watertight = [], [], [], []
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        mesh, tree = generate_airway(seed, conf)
        gen_s.append(time.perf_counter() - t0)
        faces.append(len(mesh.faces))
        watertight.append(bool(mesh.is_watertight and mesh.body_count == 1))
        trees.append(tree)
    proc = collect(trees, G)
    proc["generation time s"], proc["faces"] = gen_s, faces

    real, real_names, note = None, [], ""
    root = Path(args.real)
    if not args.no_real:
        paths = real_airway_paths(root) if root.is_dir() else []
        paths = paths[:args.max_real] if args.max_real is not None else paths
        if not paths:
            note = f"(no real airways: {root} is absent or empty; pass --real DIR)"
        else:
            from .centerline import extract_centerline
            from .io import load_airway
            real_trees = []
            for p in paths:
                real_trees.append(extract_centerline(load_airway(p)))
                real_names.append(str(p.relative_to(root)))
            real = collect(real_trees, G)

    ref = {f"diameter g{g} mm": v for g, v in enumerate(conf["horsfield_diameter_mm"][:G + 1])}
    ref.update({f"length g{g} mm": v for g, v in enumerate(conf["horsfield_length_mm"][:G + 1])})
    ref.update({f"angle g{g} deg": v for g, v in enumerate(conf["horsfield_angle_deg"][:G], start=1)})
    ref.update({"right_main_angle_deg": conf["right_main"]["angle_deg"], "left_main_angle_deg": conf["left_main"]["angle_deg"]})

    rows = []
    for k in proc:
        rows.append({"metric": k, f"procedural ({args.seeds} seeds)": _cell(proc[k]),
                     f"real ({len(real_names)})": _cell(real[k]) if real and k in real else "-",
                     "Horsfield / anatomy": f"{ref[k]:.1f}" if k in ref else ""})
    title = (f"procedural airways vs real CT airways (mean ± sd (n); per generation: pooled branches) {note}\n"
             f"watertight single-component meshes: {sum(watertight)}/{len(watertight)}")
    result = {"seeds": args.seeds, "generations": G, "real_airways": real_names, "watertight": sum(watertight),
              "procedural": {k: stats.mean_sd(v) for k, v in proc.items()},
              "real": {k: stats.mean_sd(v) for k, v in real.items()} if real else None, "reference": ref}
    emit(result, table(rows, title=title), args.json)
    return 0
