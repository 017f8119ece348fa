"""`gabl airway …`: load, check and inspect airways; `generate` comes from procedural.py.

Each subcommand is a subparser with `func(args) -> int`. Bad input raises AirwayError, which the
`gabl` dispatcher prints as one line (exit code 2).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings


def _load(args):
    from .io import AirwayWarning, load_airway, read_args

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AirwayWarning)  # printed below, once, without a source line
        airway = load_airway(args.airway, **read_args(args))
    for msg in airway.warnings:
        print(f"warning: {msg}", file=sys.stderr)
    return airway


def _centerline(airway, args):
    from .centerline import CenterlineConf, extract_centerline

    timings: dict = {}
    tree = extract_centerline(airway, CenterlineConf(pitch=args.pitch), timings=timings)
    return tree, timings


def cmd_info(args) -> int:
    from .centerline import lumen_share
    from .stats import tree_summary

    t0 = time.perf_counter()
    airway = _load(args)
    t_load = time.perf_counter() - t0
    m = airway.mesh
    lo, hi = m.bounds
    print(f"airway      {airway.source}  ({airway.frame} frame, sha256 {airway.sha256[:12]})")
    print(f"surface     {len(m.vertices)} vertices, {len(m.faces)} faces, watertight {m.is_watertight}, "
          f"components in file {airway.components}, volume {m.volume / 1000:.1f} ml")
    print(f"bbox (mm)   [{lo[0]:.1f}, {lo[1]:.1f}, {lo[2]:.1f}] .. [{hi[0]:.1f}, {hi[1]:.1f}, {hi[2]:.1f}]  "
          f"size {hi[0] - lo[0]:.1f} x {hi[1] - lo[1]:.1f} x {hi[2] - lo[2]:.1f}")
    tree, timings = _centerline(airway, args)
    s = tree_summary(tree)
    print(f"centerline  {len(tree.points)} nodes, {s['branches']} branches, {s['tips']} tips, "
          f"{s['max_generation']} generations, {tree.total_length():.0f} mm, "
          f"{lumen_share(tree, m):.2%} of points inside the lumen")
    print(f"trachea     {s['trachea_length_mm']:.1f} mm long, {s['trachea_diameter_mm']:.1f} mm wide")
    print("named       " + ", ".join(b.name for b in tree.branches if b.name))
    print(f"time        load {t_load:.1f} s, " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return 0


def cmd_check(args) -> int:
    airway = _load(args)
    tree, _ = _centerline(airway, args)
    named = sum(bool(b.name) for b in tree.branches)
    print(f"ok: {airway.source.name}: {len(airway.mesh.faces)} faces, watertight, {len(tree.tips())} tips, "
          f"{tree.max_generation()} generations, {named} named branches")
    return 0


def cmd_centerline(args) -> int:
    import numpy as np

    from ..fileio import atomic_path

    airway = _load(args)
    tree, _ = _centerline(airway, args)
    out = args.out if args.out.endswith(".npz") else args.out + ".npz"
    with atomic_path(out, overwrite=args.overwrite) as tmp:
        with open(tmp, "wb") as f:  # same layout as `gabl airway generate`'s centerline.npz
            np.savez_compressed(f, **tree.to_arrays(), tree_meta=np.array(json.dumps(tree.meta())))
    print(f"wrote {out}: {len(tree.points)} nodes, {len(tree.tips())} tips")
    return 0


def _add_airway_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("airway", help="NIfTI mask (.nii, .nii.gz), mesh (.stl, .obj, .ply, .vtk) or a "
                                  "`gabl airway generate` folder")
    from .io import add_read_args
    add_read_args(p)
    p.add_argument("--pitch", type=float, default=0.5, help="centerline voxel size in mm (default 0.5)")


def main(argv: list[str], prog: str = "gabl airway") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="load, check and generate airways")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="surface and centerline figures of an airway")
    _add_airway_args(p)
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("check", help="exit 0 if the airway loads and has a centerline tree, else 2")
    _add_airway_args(p)
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("centerline", help="write the centerline tree to an .npz")
    _add_airway_args(p)
    p.add_argument("--out", required=True, help="output FILE.npz")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=cmd_centerline)
    from .procedural import add_generate_parser  # `generate` and its options live with the generator

    add_generate_parser(sub)
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)
