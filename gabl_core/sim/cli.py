"""`gabl simulate`: virtual bronchoscopy videos with exact poses -> dataset cases, MCAP bags, demo."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..airway.procedural import SURFACES
from ..errors import GablError

# The demo airway is held out: training uses procedural seeds 0-31, evaluation 5000-5003.
# 25 s at 30 fps. The airway's surface stays the smooth "union": in the same airway with "ct" (a CT
# segmentation's surface) the shipped runtime holds a wrong lock from frame ~300 on (41.7 mm; 17.3 without the
# wall alignment; docs/results/selection_val2.md, twenty-ninth session's second rule).
DEMO = {"airway_seed": 9001, "seed": 9001, "frames": 750, "size": 256, "surface": "union"}


def parser(prog: str) -> argparse.ArgumentParser:
    from ..airway.io import seed_arg
    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--airway", help="airway mask/mesh file, or a folder from `gabl airway generate`")
    src.add_argument("--airways", help="a text file with one airway path per line, relative ones relative to the file (or a comma-separated list)")
    src.add_argument("--cases", type=int, help="N procedural airways with seeds SEED..SEED+N-1")
    p.add_argument("--surface", choices=SURFACES, default="union",
                   help="with --cases: the procedural airways' walls, exact smooth tubes (union, default) or as a CT "
                        "segmentation shows them (ct; `gabl airway generate --surface`)")
    p.add_argument("--prior", help="the airway's prior bundle (built when not given; one --airway only)")
    from ..airway.io import add_read_args
    add_read_args(p)
    p.add_argument("--target", help="drive to this point: X,Y,Z in mm (CT frame) or a file of 3 numbers")
    p.add_argument("--frames", type=int, default=300, help="frames per case at 30 fps (default 300)")
    p.add_argument("--seed", type=seed_arg, default=0,
                   help="trajectory/appearance seed of the first case (an integer >= 0; default 0)")
    p.add_argument("--out", help="output folder (cases are OUT/case_XXXX)")
    p.add_argument("--size", type=int, default=256, help="rendered image size, 16 to 1024 (default 256); each case's "
                   "video is held in memory until written, FRAMES x SIZE x SIZE x 3 bytes")
    p.add_argument("--fov", type=float, help="horizontal field of view in degrees (default: SNRLab's scope, "
                   "Intrinsics.snrlab() scaled to --size, about 76 degrees)")
    p.add_argument("--start-s", metavar="MIN[,MAX]",
                   help="each clip starts this many seconds into the procedure (uniform; default 0: in the upper "
                        "trachea). Training data: 0,60, so the clips cover the bronchi, not only the trachea")
    p.add_argument("--distortion", metavar="K1[,K2]", help="radial distortion of the RGB frames (normalised "
                   "coordinates, r_d = r (1 + K1 r^2 + K2 r^4); depth stays pinhole; write negative values as "
                   "--distortion=-0.2,0.05); recorded in meta.json, and in the bag's camera_info as plumb_bob "
                   "D = [K1, K2, 0, 0, 0]")
    p.add_argument("--bag", action="store_true", help="also write OUT/case_XXXX/bag (rosbag2 MCAP)")
    p.add_argument("--compressed", action="store_true", help="bag images as jpeg CompressedImage")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run (complete cases are kept)")
    p.add_argument("--contact-sheet", metavar="IMAGE", help="write a grid of frames of the first case (.png, or "
                   ".jpg/.jpeg; an existing file is replaced only with --overwrite)")
    p.add_argument("--rerender", metavar="SRC", help="render the videos of dataset SRC again with this simulator "
                   "(after a change of its look, meta.json's \"renderer\") into --out: poses, depth, priors and "
                   "airways are copied, not made again; takes --workers, --resume, --overwrite, --quiet")
    p.add_argument("--demo", action="store_true",
                   help="write the bundled demo (procedural airway, prior, 25 s compressed bag) to --out "
                        "(default bags/demo)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def parse_target(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    path = Path(text)
    raw = path.read_text() if path.is_file() else text
    try:
        vals = [float(v) for v in raw.replace(",", " ").split()]
    except ValueError:
        vals = []
    if len(vals) != 3:
        raise GablError(f"--target '{text}' is not a point", "give X,Y,Z in mm or a file holding three numbers")
    return (vals[0], vals[1], vals[2])


def _airway_list(text: str) -> list[str]:
    """--airways: a file with one path per line (blank lines and '#' comments skipped; relative paths
    are relative to the file's folder, so a list works from any directory: config/real_airways.txt),
    or a comma-separated list (as given)."""
    p = Path(text)
    if p.is_file():
        lines = [ln.strip() for ln in p.read_text().splitlines()]
        items = [ln if Path(ln).is_absolute() else os.path.normpath(p.parent / ln)
                 for ln in lines if ln and not ln.startswith("#")]
    else:
        items = [t for t in text.split(",") if t]
    if not items:
        raise GablError(f"--airways {text} lists no airways", "give a file with one path per line")
    return items


SHEET_FORMATS = (".png", ".jpg", ".jpeg")


def check_sheet_path(path: str | Path, overwrite: bool) -> None:
    """--contact-sheet, checked before the simulation: an image suffix it is written as, not in the way."""
    from ..fileio import check_folder_writable

    path = Path(path)
    if path.suffix.lower() not in SHEET_FORMATS:
        raise GablError(f"--contact-sheet {path}: '{path.suffix or '(no suffix)'}' is not an image format it writes",
                        f"name it {' or '.join(SHEET_FORMATS)}")
    if path.is_dir():
        raise GablError(f"--contact-sheet {path} is a folder", "pass an image file name, e.g. sheet.png")
    if path.exists() and not overwrite:
        raise GablError(f"--contact-sheet {path} exists", "pass --overwrite to replace it, or choose another name")
    check_folder_writable(path.parent, "--contact-sheet")


def contact_sheet(rgb, path: str | Path, n: int = 16, overwrite: bool = True) -> Path:
    """rgb: [N, H, W, 3] uint8 -> a grid of n frames spread over the video, as PNG or JPEG (the suffix's)."""
    import cv2
    import numpy as np

    from ..fileio import atomic_path

    idx = np.linspace(0, len(rgb) - 1, min(n, len(rgb))).astype(int)
    cols = int(np.ceil(np.sqrt(len(idx))))
    rows = int(np.ceil(len(idx) / cols))
    H, W = rgb.shape[1:3]
    grid = np.zeros((rows * H, cols * W, 3), np.uint8)
    for k, i in enumerate(idx):
        grid[(k // cols) * H:(k // cols + 1) * H, (k % cols) * W:(k % cols + 1) * W] = rgb[i]
    path = Path(path)
    check_sheet_path(path, overwrite)
    with atomic_path(path, overwrite=overwrite) as tmp:
        ok, buf = cv2.imencode(path.suffix.lower(), grid[..., ::-1])
        tmp.write_bytes(buf.tobytes())
    return path


def make_demo(out: Path, overwrite: bool, progress: bool) -> None:
    """bags/demo: airway/ (generated), prior.npz, bag/ (25 s of jpeg frames, camera_info, pose_gt)."""
    from ..airway.procedural import generate_airway, generated_meta, merge_conf, save_generated
    from .dataset import CaseSpec, SimConf, render_case, write_bag

    for name in ("airway", "prior.npz", "bag"):
        if (out / name).exists() and not overwrite:
            raise GablError(f"{out / name} exists", "pass --overwrite to regenerate the demo")
    spec = CaseSpec(index=0, seed=DEMO["seed"], frames=DEMO["frames"], airway_seed=DEMO["airway_seed"],
                    surface=DEMO["surface"])
    conf = SimConf(size=DEMO["size"])
    case = render_case(spec, conf, progress)
    airway_conf = merge_conf({"surface": {"kind": DEMO["surface"]}})
    mesh, tree = generate_airway(DEMO["airway_seed"], airway_conf)
    save_generated(out / "airway", mesh, tree, generated_meta(DEMO["airway_seed"], airway_conf, mesh, tree),
                   overwrite=True)
    case["prior"].save(out / "prior.npz")
    write_bag(out / "bag", case["rgb"], case["poses"], conf.camera(), conf.fps, compressed=True,
              jpeg_quality=80, overwrite=True)
    print(f"demo written to {out}: airway/, prior.npz, bag/ ({len(case['rgb'])} frames)")


def rerender(args: argparse.Namespace, progress: bool) -> int:
    """--rerender SRC --out DST: refuses the options that make new cases (the source's settings stay)."""
    from .rerender import rerender_dataset

    defaults = parser("x").parse_args([])
    keep = {"rerender", "out", "workers", "resume", "overwrite", "quiet"}
    other = [k for k, v in vars(args).items() if k not in keep and v != getattr(defaults, k)]
    if other:
        raise GablError(f"--{other[0].replace('_', '-')} does not go with --rerender (a re-render keeps each case's "
                        "airway, poses, size and appearance)", "drop it, or simulate a new dataset without --rerender")
    done = rerender_dataset(args.rerender, args.out, workers=args.workers, resume=args.resume,
                            overwrite=args.overwrite, progress=progress)
    print(f"{len(done)} case(s) re-rendered in {args.out}")
    return 0


def main(argv: list[str], prog: str = "gabl simulate") -> int:
    args = parser(prog).parse_args(argv)
    progress = not args.quiet
    if args.rerender is not None:
        if args.out is None:
            raise GablError("--rerender needs --out", "pass --out DIR for the re-rendered cases")
        return rerender(args, progress)
    if args.demo and args.surface != "union":
        raise GablError("--surface does not go with --demo (the bundled demo's airway is fixed)",
                        "drop --surface, or simulate --cases N --surface ct")
    if args.demo:
        make_demo(Path(args.out or "bags/demo"), args.overwrite, progress)
        return 0
    if args.out is None:
        raise GablError("no --out given", "pass --out DIR for the simulated cases")
    from .dataset import check_size
    if args.frames < 1:
        raise GablError(f"--frames {args.frames}: a case needs at least one frame", "pass --frames 1 or more")
    check_size(args.size)
    if args.contact_sheet:
        check_sheet_path(args.contact_sheet, args.overwrite)
    target = parse_target(args.target)
    if args.cases is not None:
        if args.cases < 1:
            raise GablError("--cases must be >= 1", "pass the number of procedural cases")
        airways = [None] * args.cases
    elif getattr(args, "surface", "union") != "union":
        raise GablError("--surface goes with --cases (procedural airways made here)",
                        "for airways of your own, make them with `gabl airway generate --surface ct` and pass "
                        "--airway/--airways, or drop --surface")
    elif args.airways:
        airways = _airway_list(args.airways)
    elif args.airway:
        airways = [args.airway]
    else:
        raise GablError("no airway given", "pass --airway FILE, --airways LIST or --cases N")
    if args.prior and len(airways) != 1:
        raise GablError("--prior goes with one --airway", "drop --prior (priors are built per case)")

    from .dataset import CaseSpec, SimConf, simulate_dataset

    from ..airway.io import read_args
    read = tuple(read_args(args).items())
    specs = [CaseSpec(index=i, seed=args.seed + i, frames=args.frames, airway=a,
                      airway_seed=args.seed + i if a is None else None, prior=args.prior, target=target, read=read,
                      surface=getattr(args, "surface", "union"))
             for i, a in enumerate(airways)]
    from dataclasses import replace

    from ..camera import Intrinsics
    conf = SimConf(size=args.size, bag=args.bag or args.compressed, compressed=args.compressed,
                   intrinsics=None if args.fov is None else Intrinsics.from_fov(args.size, args.fov))
    if args.start_s:
        try:
            lo, hi = ([float(v) for v in args.start_s.split(",")] * 2)[:2]
        except ValueError:
            lo = hi = float("nan")
        if not (0 <= lo <= hi < float("inf")):
            raise GablError(f"--start-s '{args.start_s}' is not MIN[,MAX] seconds with 0 <= MIN <= MAX",
                            "pass e.g. --start-s 0,60")
        conf = replace(conf, trajectory=replace(conf.trajectory, start_s=(lo, hi)))
    if args.distortion:
        try:
            k = [float(v) for v in args.distortion.split(",")] + [0.0]
        except ValueError:
            raise GablError(f"--distortion '{args.distortion}' is not K1[,K2]", "pass e.g. --distortion=-0.2,0.05") from None
        effects = replace(conf.scope.effects, distortion_k1=k[0], distortion_k2=k[1])
        conf = replace(conf, scope=replace(conf.scope, effects=effects))
    done = simulate_dataset(specs, args.out, conf, workers=args.workers, resume=args.resume,
                            overwrite=args.overwrite, progress=progress)
    print(f"{len(done)} case(s) in {args.out}")
    if args.contact_sheet:
        import numpy as np
        sheet = contact_sheet(np.load(done[0] / "rgb.npy", mmap_mode="r"), args.contact_sheet, overwrite=args.overwrite)
        print(f"contact sheet: {sheet}")
    return 0
