"""`gabl bench model`: per-frame onnxruntime latency of the exported frame step (batch 1, the KV
state carried from frame to frame, as the node runs it) for the presets, the anchor encoder's
once-per-patient time, and the image preparation of a 1280x720 frame.

Untrained exports into a temporary folder are enough: latency does not depend on the weights.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError


@dataclass(frozen=True)
class BenchConf:
    frames: int = 200          # timed frame steps per preset (the paper preset uses paper_frames)
    paper_frames: int = 30     # the paper preset is ~10x slower; enough for a stable median
    warmup: int = 20           # untimed steps first (allocation, thread pool spin-up)
    anchors: int = 512         # K, as in the paper
    anchor_runs: int = 3       # the anchor encoder is timed this many times (median reported)
    threads: int = 2
    target_ms: float = 20.0    # the real-time preset's per-frame budget (issue 4)


def _export(preset: str, out: Path) -> Path:
    import torch

    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.export import export_model
    torch.manual_seed(0)
    return export_model(GABL(get_preset(preset)), out)


def bench_dir(model_dir: Path, label: str, frames: int, conf: BenchConf) -> dict:
    """Time one exported model folder -> a row (ms)."""
    from gabl_core.runtime.onnx_model import load_model, zeros_state
    anchor, step, info = load_model(model_dir, conf.threads)
    rng = np.random.default_rng(0)
    K, (h, w) = conf.anchors, info.depth_size
    adj = np.zeros((K, K), np.float32)
    adj[np.arange(K - 1), np.arange(1, K)] = 1
    feeds_a = {"anchor_depth": rng.uniform(1, 60, (K, 1, h, w)).astype(np.float32),
               "anchor_pose": rng.normal(size=(K, 9)).astype(np.float32), "adjacency": adj + adj.T}
    anchor_ms = []
    for _ in range(conf.anchor_runs):
        t0 = time.perf_counter()
        emb = anchor.run(["anchor_embedding"], feeds_a)[0]
        anchor_ms.append(1e3 * (time.perf_counter() - t0))
    key, value = zeros_state(info)
    rgb = rng.uniform(0, 1, (1, 3, *info.input_size)).astype(np.float32)
    names = [o.name for o in step.get_outputs()]
    ik, iv = names.index("present_key"), names.index("present_value")
    lat = []
    for i in range(conf.warmup + frames):
        t0 = time.perf_counter()
        out = step.run(None, {"rgb": rgb, "anchor_embedding": emb, "past_key": key, "past_value": value,
                              "position": np.array([i], np.int64)})
        dt = time.perf_counter() - t0
        key, value = out[ik], out[iv]
        if i >= conf.warmup:
            lat.append(1e3 * dt)
    lat = np.asarray(lat)
    size = sum(f.stat().st_size for f in model_dir.glob("*.onnx")) / 1e6
    return {"model": label, "preset": info.preset, "input": f"{info.input_size[1]}x{info.input_size[0]}",
            "depth": f"{w}x{h}",
            "frames": len(lat), "step_mean_ms": float(lat.mean()), "step_p50_ms": float(np.percentile(lat, 50)),
            "step_p99_ms": float(np.percentile(lat, 99)), "fps_p50": 1e3 / float(np.percentile(lat, 50)),
            "anchor_encoder_ms": float(np.median(anchor_ms)), "onnx_MB": size}


def time_call(label: str, f, n: int) -> dict:
    """f() once untimed, then n times -> {"step": label, "p50_ms", "p99_ms"}."""
    f()
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        t.append(1e3 * (time.perf_counter() - t0))
    return {"step": label, "p50_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}


def bench_prepare(input_size: tuple[int, int], n: int = 100) -> dict:
    """prepare_image of a 1280x720 RGB frame (crop, INTER_AREA resize, FoV mask)."""
    from gabl_core.runtime.preprocess import prepare_image
    img = np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    return time_call(f"prepare_image 1280x720 -> {input_size[1]}x{input_size[0]}", lambda: prepare_image(img, input_size), n)


def bench_photometric(input_size: tuple[int, int], depth_size: tuple[int, int], anchors: int, n: int = 200) -> dict:
    """The runtime's photometric match (gabl_core/runtime/photometric.py) of one frame against K anchors."""
    from gabl_core.camera import Intrinsics
    from gabl_core.runtime.photometric import PhotometricMatch
    rng = np.random.default_rng(0)
    (H, W), (h, w) = input_size, depth_size
    cam = Intrinsics.snrlab()
    match = PhotometricMatch(rng.uniform(1, 60, (anchors, h, w)).astype(np.float32), cam.scaled(w, h))
    img, intr = rng.integers(0, 256, (H, W, 3), dtype=np.uint8), cam.scaled(W, H)
    return time_call(f"photometric match {W}x{H} vs K={anchors} anchors at {w}x{h}", lambda: match.scores(img, intr), n)


def bench_depth(input_size: tuple[int, int], depth_size: tuple[int, int], anchors: int, threads: int,
                n: int = 200) -> list[dict]:
    """The depth match's two parts per frame: the depth network (untrained, onnxruntime, `threads` threads) and
    the match of its depth map against K anchors (gabl_core/runtime/depth_match.py, numpy)."""
    import torch

    from gabl_core.camera import Intrinsics
    from gabl_core.model.depth_conf import DepthNetConf
    from gabl_core.model.depth_net import DepthNet
    from gabl_core.runtime.depth_match import DepthMatch
    from gabl_core.runtime.onnx_model import DEPTH_NET, open_session

    from .train_depth import export_depth
    (H, W), (h, w) = input_size, depth_size
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory(prefix="gabl-bench-depth-") as tmp:
        sess = open_session(export_depth(DepthNet(DepthNetConf(input_size=H, depth_size=h)), Path(tmp) / DEPTH_NET), threads)
    match = DepthMatch(rng.uniform(1, 60, (anchors, h, w)).astype(np.float32), Intrinsics.snrlab().scaled(w, h))
    x, log_depth = rng.random((1, 3, H, W), np.float32), rng.uniform(0.1, 2.0, (h, w)).astype(np.float32)
    return [time_call(f"depth network {W}x{H} -> {w}x{h} (onnxruntime, {threads} threads)",
                      lambda: sess.run(None, {"rgb": x}), n),
            time_call(f"depth match vs K={anchors} anchors at {w}x{h}", lambda: match.scores(log_depth), n)]


def bench_wall(n: int = 100) -> list[dict]:
    """The wall alignment (gabl_core/runtime/wall_align.py) on the bundled demo airway: the exact depth of its
    prior's anchors, the tracked pose 1 mm off (one fit: a re-detection near it), and also a re-detection 6 mm off
    (two fits, the most a frame costs)."""
    from gabl_core.airway.procedural import load_generated
    from gabl_core.prior.build import surface_samples
    from gabl_core.prior.bundle import PriorBundle
    from gabl_core.runtime.wall_align import WallAlign, WallAlignConfig, WallTracker
    demo = Path(__file__).resolve().parents[1] / "bags" / "demo"
    bundle, (mesh, _, _) = PriorBundle.load(demo / "prior.npz"), load_generated(demo / "airway")
    wall = WallAlign(*surface_samples(mesh), bundle.intrinsics)
    tracker, rng = WallTracker(wall), np.random.default_rng(0)
    ks = rng.choice(bundle.num_anchors, n + 1)

    def moved(T, mm):
        T = T.copy()
        T[:3, 3] += mm * rng.normal(size=3) / np.sqrt(3)
        return T

    def frame(far: bool):
        k = int(rng.choice(ks))
        tracker.previous = moved(bundle.anchor_poses[k], 1.0)
        tracker.update(moved(bundle.anchor_poses[k], 6.0 if far else 1.0), bundle.anchor_depths[k])
    c = WallAlignConfig()
    label = f"wall alignment, stride {c.stride} (~{len(wall._rays)} px), {len(wall.V)} surface points"
    return [time_call(f"{label}: one fit", lambda: frame(False), n),
            time_call(f"{label}: two fits", lambda: frame(True), n)]


def main(argv: list[str], prog: str = "gabl bench model") -> int:
    d = BenchConf()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default="realtime,paper", help="comma-separated presets to export untrained and time")
    p.add_argument("--model", type=Path, action="append", default=[], help="also time this exported model folder")
    p.add_argument("--frames", type=int, default=d.frames, help=f"timed frames per preset (default {d.frames})")
    p.add_argument("--paper-frames", type=int, default=d.paper_frames)
    p.add_argument("--warmup", type=int, default=d.warmup)
    p.add_argument("--anchors", type=int, default=d.anchors, help=f"K for the anchor encoder (default {d.anchors})")
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if min(a.frames, a.paper_frames, a.anchors, a.threads) < 1 or a.warmup < 0:
        raise GablError("--frames, --paper-frames, --anchors and --threads must be >= 1", "pass positive numbers")
    conf = BenchConf(frames=a.frames, paper_frames=a.paper_frames, warmup=a.warmup, anchors=a.anchors,
                     threads=a.threads)
    from gabl_core.model.presets import PRESETS
    presets = [s for s in a.presets.split(",") if s]
    if unknown := [s for s in presets if s not in PRESETS]:
        raise GablError(f"unknown preset(s) {', '.join(unknown)}", f"choose from {', '.join(PRESETS)}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="gabl-bench-") as tmp:
        for preset in presets:
            t0 = time.perf_counter()
            model_dir = _export(preset, Path(tmp) / preset)
            print(f"exported untrained '{preset}' in {time.perf_counter() - t0:.1f} s", flush=True)
            rows.append(bench_dir(model_dir, f"{preset} (untrained)", conf.paper_frames if preset == "paper" else conf.frames, conf))
    for m in a.model:
        rows.append(bench_dir(m, str(m), conf.frames, conf))
    rt = next((r for r in rows if r["preset"] == "realtime"), None)
    first = rt or (rows[0] if rows else None)
    size = (lambda key: tuple(int(v) for v in first[key].split("x"))[::-1] if first else None)   # noqa: E731
    prep = bench_prepare(size("input") or (128, 128))
    match = bench_photometric(size("input") or (128, 128), size("depth") or (64, 64), conf.anchors)
    depth = bench_depth(size("input") or (128, 128), size("depth") or (64, 64), conf.anchors, conf.threads)
    wall = bench_wall()
    from gabl_core.report import emit, table
    text = table(rows, title=f"frame step, onnxruntime, {conf.threads} threads, batch 1, KV state carried "
                              f"(anchor encoder: K={conf.anchors}, once per patient)")
    text += "\n\n" + table([prep, match, *depth, *wall], title="per frame, beside the model (numpy, one thread, unless said)")
    if rt:
        ok = rt["step_p50_ms"] <= conf.target_ms
        text += f"\n\nrealtime target <= {conf.target_ms:g} ms per frame: p50 {rt['step_p50_ms']:.1f} ms -> {'met' if ok else 'NOT met'}"
    emit({"conf": asdict(conf), "rows": rows, "prepare": prep, "photometric": match, "depth": depth, "wall": wall}, text, a.json)
    return 0
