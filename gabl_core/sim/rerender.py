"""`gabl simulate --rerender SRC --out DST`: a dataset's videos rendered again by this simulator.

When the simulator's look changes (meta.json's "renderer", RENDERER_VERSION), a dataset made before
keeps its geometry: the poses, depth, branch labels, prior and airway depend on the airway and seeds
alone. This renders each case's RGB (and its bag, if it has one) again from what the case recorded
(poses, airway.ply, the prior's centerline, appearance, intrinsics, distortion, seed) and copies the rest,
without sampling trajectories, rendering depth or building priors again. A case simulated now and its
re-render are the same arrays (tests/test_sim.py).
"""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import GablError
from ..fileio import atomic_path, check_folder_writable
from .dataset import RENDERER_VERSION, SimConf, _clean_partials, _remove_stale_cases, is_complete, run_jobs, write_bag


def _case_scope(case_dir: Path, meta: dict, conf: SimConf):
    """-> (VirtualScope, poses) for a case folder, as render_case made them."""
    import trimesh

    from ..camera import Intrinsics
    from ..prior.bundle import PriorBundle
    from .appearance import Appearance
    from .scope import VirtualScope

    mesh = trimesh.load(case_dir / "airway.ply", process=False)
    prior = PriorBundle.load(case_dir / "prior.npz")
    k1, k2 = meta.get("distortion", [0.0, 0.0])
    scope_conf = replace(conf.scope, effects=replace(conf.scope.effects, distortion_k1=k1, distortion_k2=k2))
    scope = VirtualScope(mesh, prior.tree, Intrinsics(**meta["intrinsics"]), prior.intrinsics,
                         Appearance(**meta["appearance"]), meta["fps"], scope_conf)
    return scope, np.load(case_dir / "poses.npy")


NEEDED = ("meta.json", "rgb.npy", "poses.npy", "airway.ply", "prior.npz")


def check_case(case: Path) -> None:
    """Refuse a case that cannot be re-rendered, naming what it lacks."""
    missing = [n for n in NEEDED if not (case / n).is_file()]
    if missing:
        raise GablError(f"{case} has no {', '.join(missing)}" + (" (a bag-only case)" if "rgb.npy" in missing else ""),
                        "re-render cases simulated with their arrays (the default of `gabl simulate`), whole")
    meta = json.loads((case / "meta.json").read_text())
    lacks = [k for k in ("intrinsics", "appearance", "fps", "seed") if k not in meta]
    if lacks:
        raise GablError(f"{case}/meta.json has no {', '.join(lacks)}", "simulate the case again with `gabl simulate`")


def rerender_case(src: Path, dst: Path, conf: SimConf = SimConf(), overwrite: bool = False,
                  progress: bool = False) -> Path:
    """src: a complete case folder -> dst with its rgb.npy (and bag/) rendered again, the rest copied,
    meta.json's "renderer" set to RENDERER_VERSION. Written atomically: dst is whole or absent."""
    src = Path(src).resolve()
    check_case(src)
    meta = json.loads((src / "meta.json").read_text())
    scope, poses = _case_scope(src, meta, conf)
    with scope:
        rgb = scope.rgb(poses, int(meta["seed"]), progress)
    with atomic_path(dst, overwrite=overwrite) as tmp:
        tmp.mkdir()
        for f in src.iterdir():
            if f.name not in ("rgb.npy", "bag", "meta.json"):
                (shutil.copytree if f.is_dir() else shutil.copy2)(f, tmp / f.name)
        np.save(tmp / "rgb.npy", rgb)
        if (src / "bag").is_dir():
            from ..camera import Intrinsics
            compressed = "/compressed" in (src / "bag" / "metadata.yaml").read_text()
            write_bag(tmp / "bag", rgb, poses, Intrinsics(**meta["intrinsics"]), meta["fps"], compressed,
                      max(int(meta["appearance"]["jpeg_quality"]), 80),
                      distortion=tuple(meta.get("distortion", (0.0, 0.0))))
        meta = {**meta, "renderer": RENDERER_VERSION, "rerendered_from": str(src)}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))  # last: marks the case whole
    return Path(dst)


def _worker(job: tuple[str, str, bool]) -> str:
    src, dst, overwrite = job
    return str(rerender_case(Path(src), Path(dst), overwrite=overwrite))


def rerender_dataset(src: str | Path, out: str | Path, workers: int = 2, resume: bool = False,
                     overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Every complete case_* under src, re-rendered into out (same names). Bad input is refused before out is
    made or touched; --resume keeps only out's cases re-rendered from these very cases by this renderer, and
    --overwrite replaces out (its other cases go once the new ones are written)."""
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise GablError(f"--rerender {src} is not a folder", "pass a dataset folder written by `gabl simulate`")
    cases = sorted(p for p in src.glob("case_*") if p.is_dir() and is_complete(p))
    if not cases:
        raise GablError(f"--rerender {src} holds no complete case_* folder", "pass a dataset folder written by "
                        "`gabl simulate` (a case is complete once its meta.json is written)")
    for c in cases:
        check_case(c.resolve())
    if out.resolve() == src.resolve():
        raise GablError(f"--out {out} is the dataset being re-rendered",
                        "pass another --out: the dataset stays as it was until the re-render is whole")
    if out.exists() and not out.is_dir():
        raise GablError(f"--out {out} is a file", "pass a folder for the dataset (it is created if missing)")
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise GablError(f"output {out} exists and is not empty",
                        "pass --resume to finish it (complete cases are kept), --overwrite to replace it, "
                        "or choose another --out")
    if resume and not overwrite and out.is_dir():
        for c in cases:
            d = out / c.name
            if is_complete(d) and (m := json.loads((d / "meta.json").read_text())).get("rerendered_from") != str(c.resolve()):
                raise GablError(f"{d} is not a re-render of {c} (it is from {m.get('rerendered_from') or 'a simulation'})",
                                "--resume finishes the same re-render; pass --overwrite to replace it, or another --out")
    check_folder_writable(out)
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    _clean_partials(out)

    def kept(case: Path) -> bool:
        d = out / case.name
        return (not overwrite and is_complete(d)
                and json.loads((d / "meta.json").read_text()).get("renderer") == RENDERER_VERSION)

    todo = [c for c in cases if not kept(c)]
    jobs = [(str(c), str(out / c.name), overwrite or (out / c.name).exists()) for c in todo]
    try:
        run_jobs(_worker, jobs, workers, progress)
    except BaseException:
        if made and not any(out.iterdir()):
            out.rmdir()   # nothing was written: no empty folder is left behind
        raise
    if overwrite:
        _remove_stale_cases(out, [c.name for c in cases])
    return [out / c.name for c in cases]
