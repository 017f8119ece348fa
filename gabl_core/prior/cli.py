"""`gabl prior build|add-surface|info|show`: build a prior bundle from an airway, give an older one the airway's
surface, describe it, draw it."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import GablError


def load_source(path: str | Path, read: dict | None = None):
    """AIRWAY argument -> (Airway or mesh, exact CenterlineTree or None, source overrides).

    A folder is a procedural airway (as `gabl airway generate --out DIR` writes it), with its exact
    centerline; anything else is a mask or mesh file for `load_airway`.
    """
    path = Path(path)
    if path.is_dir():
        from ..airway.procedural import load_generated
        mesh, tree, meta = load_generated(path)
        return mesh, tree, {"name": path.name, "kind": "procedural", "frame": meta.get("frame", "unknown"),
                            "seed": meta.get("seed")}
    from ..airway.io import load_airway
    return load_airway(path, **(read or {})), None, {"kind": "file", "path": str(path)}


def parse_views(text: str) -> tuple[tuple[float, int], ...]:
    """'12x4,24x6' -> ((12.0, 4), (24.0, 6)) (AnchorConf.views); '' -> () (the paper's anchors only)."""
    from .anchors import view_rotations

    rings = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        tilt, _, count = part.partition("x")
        try:
            ring = (float(tilt), int(count))
            view_rotations((ring,))          # the ring's bounds live there
        except (ValueError, GablError):
            raise GablError(f"--views: '{part}' is not a ring TILTxCOUNT",
                            "pass rings like 12x4,24x6: COUNT views tilted by TILT degrees (0 < TILT < 90)") from None
        rings.append(ring)
    return tuple(rings)


def _build(args: argparse.Namespace) -> int:
    from .anchors import AnchorConf
    from .build import DEFAULT_DEPTH_SIZE, PriorConf, build_prior, depth_camera_from_model

    out = Path(args.out)
    if out.exists() and not args.overwrite:  # before minutes of work, not after
        raise GablError(f"{out} exists", "pass --overwrite to replace it, or choose another --out")
    if out.is_dir():
        raise GablError(f"{out} is a folder", "pass a file name for the prior bundle, e.g. patient.npz")
    from ..fileio import check_writable
    check_writable(out)
    if args.model:
        size, intr = depth_camera_from_model(args.model)
        if args.size is not None and (args.size, args.size) != size:
            raise GablError(f"--size {args.size} differs from the model's depth size {size[1]}x{size[0]}",
                            "leave out --size when passing --model")
    else:
        s = DEFAULT_DEPTH_SIZE if args.size is None else args.size
        if not 8 <= s <= 1024:
            raise GablError(f"--size {s} is out of range", "use a depth size between 8 and 1024 pixels")
        size, intr = (s, s), None
    if args.anchors < 2:
        raise GablError(f"--anchors {args.anchors} is too few", "use at least 2 anchors (the paper uses 512)")
    if not (args.max_spacing_mm >= 0):
        raise GablError(f"--max-spacing-mm {args.max_spacing_mm} is negative", "pass a spacing in mm, or 0 for exactly --anchors")
    conf = PriorConf(anchors=AnchorConf(num_anchors=args.anchors, seed=args.seed,
                                        max_spacing_mm=args.max_spacing_mm or None, views=parse_views(args.views)),
                     depth_size=size, intrinsics=intr, progress=not args.quiet)
    from ..airway.io import read_args
    airway, tree, source = load_source(args.airway, read_args(args))
    timings: dict[str, float] = {}
    bundle = build_prior(airway, conf, tree=tree, timings=timings, source=source)
    bundle.save(out, overwrite=args.overwrite)
    print(f"wrote {out}: {bundle.num_anchors} anchors ({bundle.view_sets} view set{'s' * (bundle.view_sets > 1)}), depth {size[1]}x{size[0]}, "
          f"{len(bundle.tree.points)} centerline nodes, {len(bundle.tree.tips())} tips; "
          + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return 0


def _add_surface(args: argparse.Namespace) -> int:
    from ..airway.io import read_args
    from .build import surface_samples
    from .bundle import PriorBundle, mesh_sha256

    path = Path(args.file)
    bundle = PriorBundle.load(path)
    if args.airway is None:
        if not bundle.source.get("path"):
            raise GablError(f"{path} does not record the file it was built from",
                            "pass the airway: `gabl prior add-surface PRIOR AIRWAY`")
        args.airway = bundle.source["path"]
    airway, _, _ = load_source(args.airway, read_args(args))
    mesh = getattr(airway, "mesh", airway)
    sha = getattr(airway, "sha256", None) or mesh_sha256(mesh.vertices, mesh.faces)
    if sha != bundle.source.get("sha256"):
        raise GablError(f"{args.airway} is not the airway {path} was built from (mesh sha256 {sha[:16]}…, the "
                        f"prior's {str(bundle.source.get('sha256'))[:16]}…)",
                        "pass the airway the prior was built from"
                        + (f" ({bundle.source['path']})" if bundle.source.get("path") else "")
                        + " with the same reading options, or rebuild the prior with `gabl prior build`")
    bundle.surface_points, bundle.surface_normals = surface_samples(mesh)
    bundle.save(path, overwrite=True)   # atomic: the old file stays whole until the new one is
    print(f"wrote {path}: surface of {len(bundle.surface_points)} points added")
    return 0


def describe(bundle) -> dict:
    """The facts `gabl prior info` prints, as a JSON-able dict."""
    tree, d = bundle.tree, bundle.anchor_depths
    hit = d > 0
    return {
        "version": bundle.version, "source": bundle.source,
        "tree": {"nodes": len(tree.points), "branches": len(tree.branches), "tips": len(tree.tips()),
                 "generations": tree.max_generation(), "length_mm": round(tree.total_length(), 1),
                 "named": [b.name for b in tree.branches if b.name]},
        "anchors": {"count": bundle.num_anchors, "edges": len(bundle.anchor_edges), "view_sets": bundle.view_sets},
        "depth": {"size": list(d.shape[1:]), "hit_share": round(float(hit.mean()), 4),
                  "median_mm": round(float(np.median(d[hit])), 2) if hit.any() else None},
        "intrinsics": bundle.intrinsics.to_dict(),
        "canonical_from_ct": np.round(bundle.canonical_from_ct, 4).tolist(),
        "embeddings": {k: list(v.shape) for k, v in bundle.embeddings.items()},
        "surface_points": None if bundle.surface_points is None else len(bundle.surface_points),
    }


def _info(args: argparse.Namespace) -> int:
    from .bundle import PriorBundle

    info = describe(PriorBundle.load(args.file))
    if args.json:
        print(json.dumps(info))
        return 0
    t, a, d = info["tree"], info["anchors"], info["depth"]
    src = info["source"]
    print(f"{args.file}: prior bundle version {info['version']}")
    print(f"  source      {src.get('name', '?')}  sha256 {str(src.get('sha256', '?'))[:16]}…  "
          f"frame {src.get('frame', '?')}  units {src.get('units', '?')}")
    print(f"  tree        {t['nodes']} nodes, {t['branches']} branches, {t['tips']} tips, "
          f"{t['generations']} generations, {t['length_mm']} mm")
    print(f"  named       {', '.join(t['named']) or '(none)'}")
    print(f"  anchors     {a['count']} ({a['edges']} tree edges)")
    print(f"  depth maps  {d['size'][1]}x{d['size'][0]}, {100 * d['hit_share']:.1f}% pixels hit, "
          f"median {d['median_mm']} mm")
    print(f"  intrinsics  {info['intrinsics']}")
    print(f"  surface     " + (f"{info['surface_points']} points" if info["surface_points"] is not None else
                                "(none: built before the wall alignment; `gabl prior add-surface` adds it)"))
    print(f"  embeddings  {', '.join(f'{k} {v}' for k, v in info['embeddings'].items()) or '(none cached)'}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from .bundle import PriorBundle
    from .show import check_num_depths, figure_format, save_figure

    check_num_depths(args.depths)   # before the bundle is read
    figure_format(args.out)
    save_figure(PriorBundle.load(args.file), args.out, num_depths=args.depths, overwrite=args.overwrite)
    print(f"wrote {args.out}")
    return 0


def main(argv: list[str], prog: str = "gabl prior") -> int:
    from ..airway.io import seed_arg
    from .anchors import AnchorConf
    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a prior bundle (centerline, anchors, depth maps) from an airway")
    b.add_argument("airway", help="a mask (NIfTI) or mesh (STL/OBJ/PLY/VTK) file, or a `gabl airway generate` folder")
    b.add_argument("--out", required=True, help="the bundle file to write (.npz)")
    b.add_argument("--anchors", type=int, default=512, help="number of anchors K, the least (default 512, the paper's)")
    b.add_argument("--max-spacing-mm", type=float, default=0.0,
                   help="more anchors on a long tree: at most this much centerline per anchor, within "
                        f"{AnchorConf.max_anchors} (2 is the shipped model's training density; default 0: exactly --anchors)")
    b.add_argument("--views", default="",
                   help="extra view sets, rings TILTxCOUNT (e.g. 12x4,24x6: 10 more sets; default none, the "
                        "paper's look-at anchors; docs/model.md, 'View sets')")
    b.add_argument("--size", type=int, default=None, help="depth map size in pixels (default 64, or the model's)")
    b.add_argument("--seed", type=seed_arg, default=0, help="seed of the anchor roll angles (an integer >= 0; default 0)")
    b.add_argument("--model", help="a model folder: take depth size and intrinsics from its anchor_encoder.onnx")
    from ..airway.io import add_read_args
    add_read_args(b)
    b.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    s = sub.add_parser("add-surface", help="add the airway's surface (for the wall alignment) to a prior built "
                                           "before it, in place, without rendering again")
    s.add_argument("file", help="the prior bundle (.npz), rewritten whole")
    s.add_argument("airway", nargs="?", default=None,
                   help="the airway it was built from, as `gabl prior build` took it (default: the file the prior "
                        "records, if it was built from a file)")
    add_read_args(s)
    i = sub.add_parser("info", help="describe a prior bundle")
    i.add_argument("file")
    i.add_argument("--json", action="store_true", help="one JSON object instead of text")
    s = sub.add_parser("show", help="draw the tree, branch names, anchors and anchor depth maps to an image")
    s.add_argument("file")
    s.add_argument("--out", required=True, help="the image to write, in the format its suffix names (.png; also "
                                                 ".jpg, .pdf, .svg, ...)")
    s.add_argument("--depths", type=int, default=32, help="anchor depth maps in the grid (1 to 256; default 32)")
    s.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = p.parse_args(argv)
    return {"build": _build, "add-surface": _add_surface, "info": _info, "show": _show}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
