"""`gabl bench simulate`: rendered frames per second (colour with camera effects + depth at the
prior's size) in one process and in N processes, and the share of camera poses >= 1 mm inside
the wall over a batch of trajectories (procedural airways, plus the real ones where present)."""
from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[3] / "shared" / "airways"


def _scene(airway: str | None, seed: int):
    """-> (mesh, tree) of a procedural airway (seed) or an airway file."""
    if airway is None:
        from ..airway.procedural import generate_airway
        return generate_airway(seed)
    from ..airway.centerline import extract_centerline
    from ..airway.io import load_airway
    a = load_airway(airway)
    return a.mesh, extract_centerline(a)


def _render_fps(job: tuple[str | None, int, int, int, object]) -> tuple[float, float, int, int]:
    """Worker: render `frames` frames; -> (start, end, frames, rendered faces) wall-clock times."""
    import warnings

    from ..camera import Intrinsics
    from .appearance import sample_appearance
    from .scope import VirtualScope
    from .trajectory import LumenClearance, sample_trajectory

    airway, seed, frames, size, barrier = job
    warnings.filterwarnings("ignore")
    mesh, tree = _scene(airway, seed)
    traj = sample_trajectory(tree, LumenClearance(mesh), frames, seed)
    scope = VirtualScope(mesh, tree, Intrinsics.snrlab().scaled(size), Intrinsics.snrlab().scaled(64),
                         sample_appearance(seed))
    with scope:
        scope.depth(traj.poses[:2])  # warm up (EGL context, shaders, framebuffers)
        scope.rgb(traj.poses[:2], seed)
        if barrier is not None:
            barrier.wait()
        t0 = time.perf_counter()
        scope.depth(traj.poses)
        scope.rgb(traj.poses, seed)
        t1 = time.perf_counter()
    return t0, t1, frames, len(scope.mesh.faces)


def render_fps(airway: str | None, frames: int, size: int, workers: int) -> dict:
    if workers == 1:
        t0, t1, n, faces = _render_fps((airway, 0, frames, size, None))
        return {"fps": n / (t1 - t0), "faces": faces}
    ctx = mp.get_context("spawn")
    with ctx.Manager() as m:
        barrier = m.Barrier(workers)
        from .dataset import _init_worker
        with ctx.Pool(workers, initializer=_init_worker) as pool:
            res = pool.map(_render_fps, [(airway, 0, frames, size, barrier)] * workers)
    start, end = min(r[0] for r in res), max(r[1] for r in res)
    return {"fps": sum(r[2] for r in res) / (end - start), "faces": res[0][3]}


def clearance_share(airway: str | None, seeds: list[int], frames: int) -> dict:
    from .trajectory import LumenClearance, TrajectoryConf, sample_trajectory

    need = TrajectoryConf().min_clearance_mm
    inside, total, worst = 0, 0, np.inf
    for s in seeds:
        mesh, tree = _scene(airway, s)
        clear = LumenClearance(mesh)
        d = clear.exact(sample_trajectory(tree, clear, frames, s).poses[:, :3, 3])
        inside += int((d >= need).sum())
        total += len(d)
        worst = min(worst, float(d.min()))
    return {"frames": total, "inside_share_pct": 100.0 * inside / total, "min_clearance_mm": worst}


def main(argv: list[str], prog: str = "gabl bench simulate") -> int:
    import warnings

    from ..report import emit, table

    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    p.add_argument("--json", action="store_true")
    p.add_argument("--frames", type=int, default=120, help="frames per process for the speed test")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--workers", type=int, default=2, help="processes for the parallel figure")
    p.add_argument("--cases", type=int, default=4, help="procedural trajectories for the lumen check")
    p.add_argument("--case-frames", type=int, default=900, help="frames per lumen-check trajectory")
    p.add_argument("--no-real", action="store_true", help="skip the real airways in ../shared/airways")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore")

    airways: list[tuple[str, str | None]] = [("procedural seed 0", None)]
    real = REAL / "med-mpd" / "patient1" / "bronchialTree.nii.gz"
    if not args.no_real and real.is_file():
        airways.append(("med-mpd patient1", str(real)))
    speed = []
    for name, path in airways:
        one = render_fps(path, args.frames, args.size, 1)
        many = render_fps(path, args.frames, args.size, args.workers)
        speed.append({"airway": name, "rendered faces": one["faces"], "size": f"{args.size}x{args.size}",
                      "fps 1 process": one["fps"], f"fps {args.workers} processes": many["fps"]})
    lumen = [{"airways": f"procedural seeds 0..{args.cases - 1}",
              **clearance_share(None, list(range(args.cases)), args.case_frames)}]
    if not args.no_real and (REAL / "med-mpd").is_dir():
        for pth in sorted((REAL / "med-mpd").glob("patient*/bronchialTree.nii.gz"))[:2]:
            lumen.append({"airways": f"med-mpd {pth.parent.name}", **clearance_share(str(pth), [0], args.case_frames)})
    elif not args.no_real:
        print(f"(real airways not found at {REAL}: skipped)")
    text = table(speed, "rendering (colour with camera effects + 64x64 depth per frame)") + "\n\n" + \
        table(lumen, "camera centre >= 1 mm inside the wall (exact signed distance)")
    emit({"speed": speed, "lumen": lumen}, text, args.json)
    return 0
