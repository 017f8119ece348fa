"""Simulated cases on disk (docs/architecture.md, "Dataset on disk"): per case a folder with
meta.json, rgb.npy, depth.npy, poses.npy, branch.npy, prior.npz, airway.ply (and optionally a
rosbag2 MCAP `bag/`). Each case is written to a hidden partial folder and renamed when complete,
so a killed run never leaves a case that looks complete; a rerun with resume skips complete cases.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from ..camera import Intrinsics
from ..errors import AirwayError, BundleError, GablError
from ..fileio import atomic_path, check_folder_writable
from .appearance import sample_appearance
from .scope import ScopeConf
from .trajectory import TrajectoryConf

if TYPE_CHECKING:
    from ..prior.bundle import PriorBundle

DATASET_VERSION = 1
# How the video looks, recorded as meta.json's "renderer" (absent = 1). 1: wall colours per vertex (their
# detail followed the mesh's vertex spacing) and Taubin-smoothed normals; 2 (2026-12-18, 10:17-10:38 UTC, no
# dataset kept): the albedo per fragment (gabl_core/render/albedo.py); 3: and normals smoothed in mm, rings
# continuous along the wall (appearance.smooth_normals, ring_coordinates); 4 (2026-12-22): the rings laid
# along a centreline smoothed over 5 mm (appearance.ring_axis), not along a CT skeleton's voxel wiggle; a
# procedural airway's video is as at 3 (its branches are straight).
# `gabl simulate --rerender` brings a dataset's videos to this one.
RENDERER_VERSION = 4
FIRST_STAMP_NS = 1_000_000_000  # stamps start at 1 s (0 reads as "unset" in ROS tools)
# Rendered image size. Above 1024 the pixels are only cost: the models take 128 (shipped) or 256 (paper)
# and the runtime resizes every frame to that; llvmpipe's render time and the video held in memory grow
# with the pixels (3 MiB a frame at 1024, so 300 frames are 0.9 GiB).
MIN_SIZE, MAX_SIZE = 16, 1024
MEMORY_SHARE = 0.5   # of the available memory, for the videos rendered at once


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
    surface: str = "union"      # a procedural airway's surface (airway/procedural.py: "union" or "ct")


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


def _as_json(value):
    """`value` as meta.json holds it (tuples are lists), so that recorded and wanted settings compare."""
    return json.loads(json.dumps(value))


def _differences(name: str, have, want) -> list[str]:
    """'name have (now want)' for each difference; dicts name the keys that differ (trajectory.start_s)."""
    if isinstance(have, dict) and isinstance(want, dict):
        return [d for k in sorted(set(have) | set(want)) for d in _differences(f"{name}.{k}", have.get(k), want.get(k))]
    return [] if have == want else [f"{name} {have} (now {want})"]


def _same_path(a: str | None, b: str | None) -> bool:
    return a == b or (a is not None and b is not None and Path(a).resolve() == Path(b).resolve())


def kept_case_differs(case_dir: Path, spec: CaseSpec, conf: SimConf) -> str:
    """What a complete case on disk has other than spec and conf would make ('' if nothing): --resume
    finishes an interrupted run of the same command, it does not mix datasets. Every setting meta.json
    records is compared (a key an older meta.json lacks is not), the airway by its resolved path, and the
    outputs beside meta.json (the bag, its image kind, the arrays) by what is on disk."""
    meta = json.loads((case_dir / "meta.json").read_text())
    K = conf.camera()
    effects = conf.scope.effects
    want = {"seed": spec.seed, "num_frames": spec.frames, "fps": conf.fps, "intrinsics": K.to_dict(),
            "distortion": [effects.distortion_k1, effects.distortion_k2],
            "target": None if spec.target is None else list(map(float, spec.target)),
            "trajectory": asdict(conf.trajectory), "depth_intrinsics": _depth_intrinsics(spec)}
    names = {"num_frames": "frames"}
    diffs: list[str] = []
    for key, value in _as_json(want).items():
        if key not in meta:
            continue
        if key == "intrinsics" and (meta[key].get("width"), meta[key].get("height")) != (K.width, K.height):
            diffs.append(f"size {meta[key].get('width')} (now {K.width})")
        else:
            diffs += _differences(names.get(key, key), meta[key], value)
    if meta.get("renderer", 1) != RENDERER_VERSION:
        diffs.append(f"renderer {meta.get('renderer', 1)} (now {RENDERER_VERSION}; `gabl simulate --rerender` "
                     "renders its videos again)")
    src = meta.get("airway", {})
    if spec.airway is None:
        if (src.get("path"), src.get("seed")) != (None, spec.airway_seed):
            diffs.append(f"airway {src.get('path') or 'procedural seed ' + str(src.get('seed'))} "
                         f"(now procedural seed {spec.airway_seed})")
        elif src.get("surface", "union") != spec.surface:
            diffs.append(f"airway surface {src.get('surface', 'union')} (now {spec.surface})")
    elif not _same_path(src.get("path"), spec.airway):
        diffs.append(f"airway {src.get('path') or 'procedural seed ' + str(src.get('seed'))} (now {spec.airway})")
    bag = case_dir / "bag"
    have_bag = None if not bag.is_dir() else (
        "compressed" if "/bronchoscope/image_raw/compressed" in _read_text(bag / "metadata.yaml") else "raw")
    want_bag = None if not conf.bag else "compressed" if conf.compressed else "raw"
    if have_bag != want_bag:
        diffs.append(f"bag {have_bag or 'none'} (now {want_bag or 'none'})")
    if (case_dir / "rgb.npy").is_file() != conf.arrays:
        diffs.append("no rgb/depth arrays (now written)" if conf.arrays else "rgb/depth arrays (now none)")
    return ", ".join(diffs)


def _depth_intrinsics(spec: CaseSpec) -> dict:
    """The depth camera a case of spec is rendered with: its prior's (read from the bundle's meta alone,
    not its depth maps), else that of the prior render_case builds."""
    if spec.prior is None:
        from ..prior.build import PriorConf
        return PriorConf().camera().to_dict()
    with np.load(spec.prior, allow_pickle=False) as z:
        return json.loads(z["meta"].tobytes().decode())["intrinsics"]


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def load_case_airway(spec: CaseSpec):
    """-> (mesh, tree or None, airway source dict, airway object for the prior builder)."""
    from ..prior.bundle import mesh_sha256

    if spec.airway is None:
        from ..airway.procedural import generate_airway
        mesh, tree = generate_airway(int(spec.airway_seed), {"surface": {"kind": spec.surface}})
        sha = mesh_sha256(mesh.vertices, mesh.faces)
        source = {"name": f"procedural-{spec.airway_seed}", "sha256": sha, "kind": "procedural",
                  "path": None, "seed": int(spec.airway_seed)}
        if spec.surface != "union":   # the smooth surface's cases keep the meta they always had
            source.update(name=f"procedural-{spec.airway_seed}-{spec.surface}", surface=spec.surface)
        return mesh, tree, source, mesh
    path = Path(spec.airway)
    if path.is_dir():  # a folder written by `gabl airway generate`: mesh and its exact centerline
        from ..airway.procedural import load_generated
        mesh, tree, meta = load_generated(path)
        sha = mesh_sha256(mesh.vertices, mesh.faces)
        source = {"name": path.name, "sha256": sha, "kind": "procedural", "path": str(path.absolute()),
                  "seed": meta.get("seed")}
        surface = meta.get("conf", {}).get("surface", {}).get("kind", "union")
        if surface != "union":
            source["surface"] = surface
        return mesh, tree, source, mesh
    from ..airway.io import load_airway
    a = load_airway(path, **dict(spec.read))
    return a.mesh, None, {"name": a.name, "sha256": a.sha256, "kind": "file", "path": str(path.absolute())}, a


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
    meta = {"version": DATASET_VERSION, "renderer": RENDERER_VERSION, "intrinsics": K.to_dict(), "depth_intrinsics": Kd.to_dict(),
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
              compressed: bool, jpeg_quality: int = 90, overwrite: bool = False,
              distortion: tuple[float, float] = (0.0, 0.0)) -> Path:
    """rgb: [N, H, W, 3] uint8, poses: [N, 4, 4] mm -> rosbag2 MCAP at `path` (topics of docs/architecture.md).
    distortion: the frames' radial (k1, k2); camera_effects' r_d = r (1 + k1 r^2 + k2 r^4) on the undistorted
    normalised radius is plumb_bob's radial part, so camera_info carries D = [k1, k2, 0, 0, 0]."""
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
            bag.write_camera_info("/bronchoscope/camera_info", int(t), intrinsics, "camera", distortion)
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
                      max(int(m["appearance"]["jpeg_quality"]), 80), distortion=tuple(m["distortion"]))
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


def validate(specs: list[CaseSpec], conf: SimConf) -> dict[str, PriorBundle]:
    """Refuse bad input before anything on disk is touched: seeds, frames, size, that each airway is
    there, that each --prior loads. -> the loaded priors by path."""
    from ..prior.bundle import PriorBundle

    check_size(conf.size)
    priors: dict[str, PriorBundle] = {}
    for s in specs:
        if s.seed < 0 or (s.airway_seed is not None and s.airway_seed < 0):
            raise GablError(f"case {s.index}: seed {min(s.seed, s.airway_seed or 0)} is negative", "use seeds >= 0")
        if s.frames < 1:
            raise GablError(f"--frames {s.frames}: a case needs at least one frame", "pass --frames 1 or more")
        if s.airway is None and s.airway_seed is None:
            raise GablError(f"case {s.index} has no airway", "give it an airway path or a procedural airway seed")
        if s.airway is not None and not Path(s.airway).exists():
            raise AirwayError(f"airway {s.airway} does not exist",
                              "check the path: a mask (.nii, .nii.gz), a mesh (.stl, .obj, .ply, .vtk) or a "
                              "`gabl airway generate` folder")
        if s.prior is not None and s.prior not in priors:
            priors[s.prior] = PriorBundle.load(s.prior)   # missing, corrupt, of another version: said now
    return priors


def check_size(size: int) -> None:
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise GablError(f"--size {size} is out of range",
                        f"use {MIN_SIZE} to {MAX_SIZE} pixels (the models take 128 or 256; the runtime resizes any "
                        "frame to the model's input)")


def case_memory_bytes(frames: int, conf: SimConf, depth_hw: tuple[int, int]) -> int:
    """What render_case holds at once for a case: the whole RGB video [N, H, W, 3] uint8 and the depth
    video as float32 and its float16 copy (scope.py renders the video before anything is written)."""
    K = conf.camera()
    return frames * (K.width * K.height * 3 + depth_hw[0] * depth_hw[1] * (4 + 2))


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), else free physical pages; None when neither is known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(specs: list[CaseSpec], conf: SimConf, workers: int, depth_hw: tuple[int, int]) -> None:
    """GablError when the cases rendered at once (one per worker) would hold more than MEMORY_SHARE of the
    available memory: refused up front, not as an allocation error or the OOM killer minutes in."""
    if not specs:
        return
    at_once = min(max(workers, 1), len(specs))
    frames = max(s.frames for s in specs)
    need = at_once * case_memory_bytes(frames, conf, depth_hw)
    avail = available_memory_bytes()
    if avail is None or need <= MEMORY_SHARE * avail:
        return
    per_frame = case_memory_bytes(1, conf, depth_hw)
    fit = int(MEMORY_SHARE * avail // (at_once * per_frame))
    gib = 2 ** 30
    raise GablError(f"{at_once} case(s) of {frames} frames at {conf.size}x{conf.size} would hold "
                    f"{need / gib:.1f} GiB in memory (each video is kept whole until its case is written), more "
                    f"than {MEMORY_SHARE:.0%} of the {avail / gib:.1f} GiB available",
                    f"pass fewer --frames per case (at most {fit} here), a smaller --size"
                    + (", or fewer --workers" if at_once > 1 else ""))


def _remove_stale_cases(out: Path, names: list[str]) -> None:
    """--overwrite replaces the dataset: no case of the old one stays beside the new ones (`names`). Called
    once the new cases are written, so a failed run leaves the old dataset's other cases as they were."""
    wanted = set(names)
    for old in out.glob("case_*"):
        if old.is_dir() and old.name not in wanted:
            shutil.rmtree(old)


def simulate_dataset(specs: list[CaseSpec], out: str | Path, conf: SimConf, workers: int = 2,
                     resume: bool = False, overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Write every case of specs under out; complete cases are skipped with resume.
    workers > 1: a spawn-context process pool (one renderer per worker process).
    Bad input is refused before out is made or touched; an out this call made is removed again when
    the run fails before its first case."""
    from ..prior.build import DEFAULT_DEPTH_SIZE

    out = Path(out)
    priors = validate(specs, conf)
    if out.exists() and not out.is_dir():
        raise GablError(f"--out {out} is a file", "pass a folder for the dataset (it is created if missing)")
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise GablError(f"output {out} exists and is not empty",
                        "pass --resume to finish it (complete cases are kept), --overwrite to replace it, "
                        "or choose another --out")
    check_folder_writable(out)   # makes nothing
    depth_hw = max((tuple(b.anchor_depths.shape[1:]) for b in priors.values()),
                   default=(DEFAULT_DEPTH_SIZE, DEFAULT_DEPTH_SIZE), key=lambda hw: hw[0] * hw[1])
    # only what will be rendered: cases --resume keeps cost nothing
    check_memory([sp for sp in specs if overwrite or not is_complete(out / case_name(sp.index))], conf, workers,
                 depth_hw)
    if not overwrite and out.is_dir():
        for s in specs:
            case_dir = out / case_name(s.index)
            if is_complete(case_dir) and (why := kept_case_differs(case_dir, s, conf)):
                raise GablError(f"{case_dir} was made with other settings: {why}",
                                "--resume finishes the same command; pass --overwrite to remake the dataset, "
                                "or choose another --out")
    made = not out.exists()
    try:
        done = _simulate_cases(specs, out, conf, workers, overwrite, progress)
    except BaseException:
        if made and out.is_dir() and not any(out.iterdir()):
            out.rmdir()   # nothing was written: no empty folder is left behind
        raise
    if overwrite:
        _remove_stale_cases(out, [case_name(s.index) for s in specs])
    return done


def _simulate_cases(specs: list[CaseSpec], out: Path, conf: SimConf, workers: int, overwrite: bool,
                    progress: bool) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    _clean_partials(out)
    todo = [s for s in specs if overwrite or not is_complete(out / case_name(s.index))]
    done = [out / case_name(s.index) for s in specs if s not in todo]
    if len(todo) <= 1 or workers <= 1:
        for s in tqdm(todo, desc="cases", unit="case", disable=not progress or len(todo) <= 1):
            done.append(simulate_case(s, out, conf, overwrite, progress=progress and len(todo) == 1))
        return sorted(done)
    jobs = [(s, str(out), conf, overwrite) for s in todo]
    return sorted(done + [Path(p) for p in run_jobs(_worker, jobs, workers, progress)])


def run_jobs(worker, jobs: list, workers: int, progress: bool) -> list:
    """worker(job) for each job, in this process (one job, or workers <= 1) or in a spawn-context pool of
    `workers` processes (one renderer each) -> results (in completion order)."""
    if len(jobs) <= 1 or workers <= 1:
        return [worker(j) for j in tqdm(jobs, desc="cases", unit="case", disable=not progress or len(jobs) <= 1)]
    # A thread lock keeps tqdm from creating a process semaphore (terminated workers leak it).
    tqdm.set_lock(threading.RLock())
    with mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_init_worker) as pool:
        return list(tqdm(pool.imap_unordered(worker, jobs), total=len(jobs), desc="cases", unit="case",
                         disable=not progress))
