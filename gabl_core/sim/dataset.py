"""Simulated cases on disk (docs/architecture.md, "Dataset on disk"): per case a folder with
meta.json, rgb.npy, depth.npy, poses.npy, branch.npy, prior.npz, airway.ply (and optionally a
rosbag2 MCAP `bag/`). Each case is written to a hidden partial folder and renamed when complete,
so a killed run never leaves a case that looks complete; a rerun with resume skips complete cases.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import threading
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..camera import Intrinsics
from ..errors import BundleError, GablError
from ..fileio import atomic_path, check_writable
from .appearance import sample_appearance
from .scope import ScopeConf
from .trajectory import TrajectoryConf

DATASET_VERSION = 1
FIRST_STAMP_NS = 1_000_000_000  # stamps start at 1 s (0 reads as "unset" in ROS tools)


@dataclass(frozen=True)
class CaseSpec:
    """One case: an airway (file or generated folder, or procedural from airway_seed), its prior
    (built when None), the trajectory seed, frames, an optional target point (mm)."""
    index: int
    seed: int
    frames: int
    airway: str | None = None
    airway_seed: int | None = None
    prior: str | None = None
    target: tuple[float, float, float] | None = None
    read: tuple[tuple[str, object], ...] = ()   # load_airway keywords for a file (units, threshold, label)


@dataclass(frozen=True)
class SimConf:
    size: int = 256                     # rendered RGB size (square)
    fps: float = 30.0
    intrinsics: Intrinsics | None = None  # at size; None = Intrinsics.snrlab().scaled(size)
    bag: bool = False                   # also write case/bag (rosbag2 MCAP)
    compressed: bool = False            # bag images as CompressedImage jpeg
    arrays: bool = True                 # write rgb/depth/poses/branch .npy (off for a bag-only demo)
    trajectory: TrajectoryConf = field(default_factory=TrajectoryConf)
    scope: ScopeConf = field(default_factory=ScopeConf)

    def camera(self) -> Intrinsics:
        return self.intrinsics or Intrinsics.snrlab().scaled(self.size)


def case_name(index: int) -> str:
    return f"case_{index:04d}"


def is_complete(case_dir: Path) -> bool:
    return (case_dir / "meta.json").is_file()


def kept_case_differs(case_dir: Path, spec: CaseSpec, conf: SimConf) -> str:
    """What a complete case on disk has other than spec and conf would make ('' if nothing): --resume
    finishes an interrupted run of the same command, it does not mix datasets."""
    meta = json.loads((case_dir / "meta.json").read_text())
    src = meta.get("airway", {})
    diffs = {"seed": (meta.get("seed"), spec.seed), "frames": (meta.get("num_frames"), spec.frames),
             "size": (meta.get("intrinsics", {}).get("width"), conf.camera().width),
             "airway": ((src.get("path"), src.get("seed")) if spec.airway is None else src.get("path"),
                        (None, spec.airway_seed) if spec.airway is None else spec.airway)}
    return ", ".join(f"{k} {have} (now {want})" for k, (have, want) in diffs.items() if have != want)


def load_case_airway(spec: CaseSpec):
    """-> (mesh, tree or None, airway source dict, airway object for the prior builder)."""
    from ..prior.bundle import mesh_sha256

    if spec.airway is None:
        from ..airway.procedural import generate_airway
        mesh, tree = generate_airway(int(spec.airway_seed))
        sha = mesh_sha256(mesh.vertices, mesh.faces)
        return mesh, tree, {"name": f"procedural-{spec.airway_seed}", "sha256": sha, "kind": "procedural",
                            "path": None, "seed": int(spec.airway_seed)}, mesh
    path = Path(spec.airway)
    if path.is_dir():  # a folder written by `gabl airway generate`: mesh and its exact centerline
        from ..airway.procedural import load_generated
        mesh, tree, meta = load_generated(path)
        sha = mesh_sha256(mesh.vertices, mesh.faces)
        return mesh, tree, {"name": path.name, "sha256": sha, "kind": "procedural", "path": str(path),
                            "seed": meta.get("seed")}, mesh
    from ..airway.io import load_airway
    a = load_airway(path, **dict(spec.read))
    return a.mesh, None, {"name": a.name, "sha256": a.sha256, "kind": "file", "path": str(path)}, a


def case_prior(spec: CaseSpec, mesh, tree, source: dict, airway_obj, depth_size: tuple[int, int] | None = None):
    """The case's PriorBundle: loaded from spec.prior (must be of the same airway) or built."""
    from ..prior.build import PriorConf, build_prior
    from ..prior.bundle import PriorBundle

    if spec.prior is not None:
        prior = PriorBundle.load(spec.prior)
        if prior.source.get("sha256") != source["sha256"]:
            raise BundleError(
                f"prior {spec.prior} was built from another airway (source sha256 "
                f"{str(prior.source.get('sha256'))[:12]}..., airway {source['name']} is {source['sha256'][:12]}...)",
                "pass the prior built from this airway, or drop --prior to build one")
        return prior
    conf = PriorConf(progress=False) if depth_size is None else PriorConf(progress=False, depth_size=depth_size)
    return build_prior(airway_obj, conf, tree=tree, source={"name": source["name"], "sha256": source["sha256"]})


def render_case(spec: CaseSpec, conf: SimConf, progress: bool = False) -> dict:
    """Simulate one case in memory -> dict of arrays, the prior, the mesh, meta."""
    from .scope import VirtualScope
    from .trajectory import LumenClearance, sample_trajectory

    mesh, tree, source, airway_obj = load_case_airway(spec)
    prior = case_prior(spec, mesh, tree, source, airway_obj)
    clearance = LumenClearance(mesh, conf.trajectory.surface_spacing_mm, seed=spec.seed)
    traj = sample_trajectory(prior.tree, clearance, spec.frames, spec.seed, conf.trajectory,
                             target=None if spec.target is None else np.asarray(spec.target))
    app = sample_appearance(spec.seed, conf.scope.appearance)
    K, Kd = conf.camera(), prior.intrinsics
    with VirtualScope(mesh, prior.tree, K, Kd, app, conf.fps, conf.scope) as scope:
        depth = scope.depth(traj.poses, progress).astype(np.float16)
        rgb = scope.rgb(traj.poses, spec.seed, progress)
    n, tol = len(traj.poses), scope.tolerance_mm
    branch = prior.tree.nearest_branch(traj.poses[:, :3, 3]).astype(np.int64)
    meta = {"version": DATASET_VERSION, "intrinsics": K.to_dict(), "depth_intrinsics": Kd.to_dict(),
            "fps": conf.fps, "num_frames": n, "seed": int(spec.seed), "airway": source,
            "depth_size": [Kd.height, Kd.width], "stamps_ns": FIRST_STAMP_NS, "appearance": app.to_dict(),
            "target": None if spec.target is None else list(map(float, spec.target)),
            "distortion": [conf.scope.effects.distortion_k1, conf.scope.effects.distortion_k2],
            "min_clearance_mm": float(traj.clearance.min()), "render_tolerance_mm": float(tol),
            "trajectory": asdict(conf.trajectory)}
    return {"rgb": rgb, "depth": depth, "poses": traj.poses, "branch": branch, "prior": prior,
            "mesh": mesh, "meta": meta}


def stamps_ns(num_frames: int, fps: float, first: int = FIRST_STAMP_NS) -> np.ndarray:
    """[N] int64 header stamps at fps."""
    return first + np.round(np.arange(num_frames) * 1e9 / fps).astype(np.int64)


def write_bag(path: Path, rgb: np.ndarray, poses: np.ndarray, intrinsics: Intrinsics, fps: float,
              compressed: bool, jpeg_quality: int = 90, overwrite: bool = False) -> Path:
    """rgb: [N, H, W, 3] uint8, poses: [N, 4, 4] mm -> rosbag2 MCAP at `path` (topics of docs/architecture.md)."""
    import cv2

    from bags.io import BagWriter

    stamps = stamps_ns(len(rgb), fps)
    with BagWriter(path, overwrite=overwrite) as bag:
        for i, t in enumerate(stamps):
            if compressed:
                ok, buf = cv2.imencode(".jpg", rgb[i][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                bag.write_compressed("/bronchoscope/image_raw/compressed", int(t), buf.tobytes(), "camera")
            else:
                bag.write_image("/bronchoscope/image_raw", int(t), rgb[i], "camera")
            bag.write_camera_info("/bronchoscope/camera_info", int(t), intrinsics, "camera")
            bag.write_pose("/bronchoscope/pose_gt", int(t), poses[i], "ct")
    return Path(path)


def write_case(case: dict, case_dir: Path, conf: SimConf, overwrite: bool = False) -> Path:
    """Write one rendered case atomically to case_dir."""
    with atomic_path(case_dir, overwrite=overwrite) as tmp:
        tmp.mkdir()
        if conf.arrays:
            np.save(tmp / "rgb.npy", case["rgb"])
            np.save(tmp / "depth.npy", case["depth"])
            np.save(tmp / "poses.npy", case["poses"])
            np.save(tmp / "branch.npy", case["branch"])
        case["prior"].save(tmp / "prior.npz")
        case["mesh"].export(tmp / "airway.ply")
        if conf.bag:
            m = case["meta"]
            write_bag(tmp / "bag", case["rgb"], case["poses"], conf.camera(), conf.fps, conf.compressed,
                      max(int(m["appearance"]["jpeg_quality"]), 80))
        (tmp / "meta.json").write_text(json.dumps(case["meta"], indent=1))  # last: marks the case whole
    return case_dir


def simulate_case(spec: CaseSpec, out: Path, conf: SimConf, overwrite: bool = False, progress: bool = False) -> Path:
    case_dir = Path(out) / case_name(spec.index)
    return write_case(render_case(spec, conf, progress), case_dir, conf, overwrite)


def _worker(job: tuple[CaseSpec, str, SimConf, bool]) -> str:
    spec, out, conf, overwrite = job
    return str(simulate_case(spec, Path(out), conf, overwrite))


def _init_worker() -> None:
    tqdm.set_lock(threading.RLock())


def _clean_partials(out: Path) -> None:
    """Remove what killed runs left behind (hidden partial folders never look complete)."""
    for p in out.glob(".case_*.partial*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def simulate_dataset(specs: list[CaseSpec], out: str | Path, conf: SimConf, workers: int = 2,
                     resume: bool = False, overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Write every case of specs under out; complete cases are skipped with resume.
    workers > 1: a spawn-context process pool (one renderer per worker process)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise GablError(f"--out {out} is a file", "pass a folder for the dataset (it is created if missing)")
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise GablError(f"output {out} exists and is not empty",
                        "pass --resume to finish it (complete cases are kept), --overwrite to replace it, "
                        "or choose another --out")
    check_writable(out / "case")   # makes out, or names why it cannot
    _clean_partials(out)
    if overwrite:   # replace it: no case of the old dataset stays beside the new ones
        wanted = {case_name(s.index) for s in specs}
        for old in out.glob("case_*"):
            if old.is_dir() and old.name not in wanted:
                shutil.rmtree(old)
    else:
        for s in specs:
            case_dir = out / case_name(s.index)
            if is_complete(case_dir) and (why := kept_case_differs(case_dir, s, conf)):
                raise GablError(f"{case_dir} was made with other settings: {why}",
                                "--resume finishes the same command; pass --overwrite to remake the dataset, "
                                "or choose another --out")
    todo = [s for s in specs if overwrite or not is_complete(out / case_name(s.index))]
    done = [out / case_name(s.index) for s in specs if s not in todo]
    if len(todo) <= 1 or workers <= 1:
        for s in tqdm(todo, desc="cases", unit="case", disable=not progress or len(todo) <= 1):
            done.append(simulate_case(s, out, conf, overwrite, progress=progress and len(todo) == 1))
        return sorted(done)
    jobs = [(s, str(out), conf, overwrite) for s in todo]
    # A thread lock keeps tqdm from creating a process semaphore (terminated workers leak it).
    tqdm.set_lock(threading.RLock())
    with mp.get_context("spawn").Pool(min(workers, len(todo)), initializer=_init_worker) as pool:
        for p in tqdm(pool.imap_unordered(_worker, jobs), total=len(jobs), desc="cases", unit="case",
                      disable=not progress):
            done.append(Path(p))
    return sorted(done)


