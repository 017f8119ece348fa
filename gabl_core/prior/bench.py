"""`gabl bench priors`: a full prior per real airway (../shared/airways): stage times, tree
statistics, centerline inside the lumen, and centerline accuracy against VMTK (siliconmodel3)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..report import emit, table

AIRWAYS = Path(__file__).resolve().parents[3] / "shared" / "airways"
CASES = {  # name -> file under AIRWAYS (SOURCES.md there says what each is)
    **{f"patient{i}": f"med-mpd/patient{i}/bronchialTree.nii.gz" for i in range(1, 6)},
    "bronchipy": "bronchipy/fixed_lumen_segmentation.nii.gz",
    "siliconmodel3": "siliconmodel3/AirwayModel_Peach_siliconmodel3.vtk",
}
REFERENCE = {"siliconmodel3": "siliconmodel3/centerlines"}  # VMTK root-to-tip paths, path_NN.obj
TARGETS = {"total_s": 60.0, "lumen": 0.99, "mean_mm": 0.6, "coverage": 0.95}  # issue 2


def bench_one(name: str, root: Path, conf) -> dict:
    import warnings

    from ..airway.centerline import centerline_accuracy, lumen_share
    from ..airway.io import load_airway, read_polylines_obj
    from .build import build_prior

    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # what loading fixed is reported by `gabl airway`, not here
        airway = load_airway(root / CASES[name])
    load_s = time.perf_counter() - t
    timings: dict[str, float] = {}
    bundle = build_prior(airway, conf, timings=timings)
    tree = bundle.tree
    row = {"airway": name, "faces": len(airway.mesh.faces), "load_s": load_s,
           "centerline_s": timings["centerline"], "anchors_s": timings["anchors"], "render_s": timings["render"],
           "total_s": load_s + timings["total"], "tips": len(tree.tips()), "generations": tree.max_generation(),
           "lumen": lumen_share(tree, airway.mesh)}
    if name in REFERENCE:
        refs = [line for p in sorted((root / REFERENCE[name]).glob("*.obj")) for line in read_polylines_obj(p)]
        acc = centerline_accuracy(tree, refs)
        row.update(mean_mm=acc["mean_mm"], coverage=acc["coverage"])
    row["ok"] = (row["total_s"] <= TARGETS["total_s"] and row["lumen"] >= TARGETS["lumen"]
                 and row.get("mean_mm", 0.0) <= TARGETS["mean_mm"] and row.get("coverage", 1.0) >= TARGETS["coverage"])
    return row


def main(argv: list[str], prog: str = "gabl bench priors") -> int:
    from .anchors import AnchorConf
    from .build import DEFAULT_DEPTH_SIZE, PriorConf

    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    p.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    p.add_argument("--anchors", type=int, default=512, help="anchors per prior (default 512)")
    p.add_argument("--size", type=int, default=DEFAULT_DEPTH_SIZE, help="depth map size (default 64)")
    p.add_argument("--only", nargs="+", choices=list(CASES), help="bench these airways only")
    p.add_argument("--airways", type=Path, default=AIRWAYS, help=f"the real airways folder (default {AIRWAYS})")
    args = p.parse_args(argv)
    if not args.airways.is_dir():
        print(f"{prog}: skipped: {args.airways} is absent (the real airways of ../shared/airways; "
              "see its SOURCES.md), nothing to measure")
        emit({"skipped": f"{args.airways} is absent", "rows": []}, "", args.json)
        return 0
    conf = PriorConf(anchors=AnchorConf(num_anchors=args.anchors), depth_size=(args.size, args.size),
                     progress=False)
    rows = []
    for name in args.only or CASES:
        if not (args.airways / CASES[name]).is_file():
            print(f"{prog}: {name}: {args.airways / CASES[name]} is absent, skipped")
            continue
        rows.append(bench_one(name, args.airways, conf))
        print(f"{name}: {rows[-1]['total_s']:.1f} s", flush=True)
    title = (f"prior build per real airway: {args.anchors} anchors, depth {args.size}x{args.size}; targets: "
             f"total <= {TARGETS['total_s']:.0f} s, lumen >= {TARGETS['lumen']:.0%}, centerline vs VMTK mean "
             f"<= {TARGETS['mean_mm']} mm and coverage (ref within 2 mm) >= {TARGETS['coverage']:.0%}")
    emit({"anchors": args.anchors, "depth_size": args.size, "targets": TARGETS, "rows": rows,
          "all_ok": all(r["ok"] for r in rows)}, table(rows, title), args.json)
    return 0
