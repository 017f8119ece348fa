"""Loading the two exported ONNX graphs (docs/architecture.md, "ONNX split") and their metadata.

Needs onnxruntime and numpy only (no torch): this is what the ROS node loads.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..camera import Intrinsics
from ..errors import ModelError

if TYPE_CHECKING:
    import onnxruntime as ort

ANCHOR_ENCODER = "anchor_encoder.onnx"
FRAME_STEP = "frame_step.onnx"
DEPTH_NET = "depth_net.onnx"     # optional: the depth match's network (gabl_core/model/depth_net.py)
DEPTH_FIX = (f"train one with `gabl train-depth` and put it in with `gabl export --depth OUT/{DEPTH_NET}`, or "
             f"remove {DEPTH_NET} from the model folder, or turn off what reads it (the node's depth_match_tau:=0 "
             "and wall_align:=false; gabl evaluate --depth-tau 0 --no-wall-align)")
DEPTH_CAMERA_KEY = "gabl_depth_camera"   # the depth network's training camera (json of CAMERA_KEYS)
CAMERA_KEYS = ("intrinsics", "depth_intrinsics")
REQUIRED_META = ("gabl_version", "preset", "input_size", "depth_size", "intrinsics", "depth_intrinsics",
                 "embed_dim", "window", "num_layers", "kv_heads", "head_dim", "model_hash", "pose_scale")
ANCHOR_INPUTS = ("anchor_depth", "anchor_pose", "adjacency")
FRAME_INPUTS = ("rgb", "anchor_embedding", "past_key", "past_value", "position")
FRAME_OUTPUTS = ("anchor_logits", "anchor_index", "fine_pose", "fine_logvar", "track_pose", "track_logvar",
                 "present_key", "present_value")
EXPORT_FIX = "export one with `gabl export CHECKPOINT --out MODEL_DIR` (or pass --model with the folder of both graphs)"


def default_model_dir() -> Path:
    """The shipped real-time model, gabl_core/models/realtime/."""
    return Path(__file__).resolve().parents[1] / "models" / "realtime"


@dataclass(frozen=True)
class ModelInfo:
    """The metadata both graphs carry. Sizes are (h, w) px; pose scales are mm per unit."""
    gabl_version: str
    preset: str
    input_size: tuple[int, int]
    depth_size: tuple[int, int]
    intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    embed_dim: int
    window: int
    num_layers: int
    kv_heads: int
    head_dim: int
    model_hash: str
    anchor_scale_mm: float
    fine_scale_mm: float
    track_scale_mm: float
    fine_frame: str = "anchor"   # "reference" | "anchor" (exports before the key existed: "anchor")

    @property
    def kv_shape(self) -> tuple[int, int, int, int]:
        """[L, Hkv, W, dh] of past_key / past_value."""
        return (self.num_layers, self.kv_heads, self.window, self.head_dim)

    @classmethod
    def from_meta(cls, meta: dict[str, str], where: str) -> "ModelInfo":
        missing = [k for k in REQUIRED_META if k not in meta]
        if missing:
            raise ModelError(f"{where} lacks the metadata {', '.join(missing)} (not a gabl export?)", EXPORT_FIX)
        try:
            hw = lambda s: tuple(int(v) for v in s.split(","))  # noqa: E731
            scale = json.loads(meta["pose_scale"])
            if meta.get("fine_frame", "anchor") not in ("reference", "anchor"):
                raise ValueError(f"fine_frame '{meta['fine_frame']}' is neither 'reference' nor 'anchor'")
            return cls(gabl_version=meta["gabl_version"], preset=meta["preset"], input_size=hw(meta["input_size"]),
                       depth_size=hw(meta["depth_size"]),
                       intrinsics=Intrinsics.from_dict(json.loads(meta["intrinsics"])),
                       depth_intrinsics=Intrinsics.from_dict(json.loads(meta["depth_intrinsics"])),
                       embed_dim=int(meta["embed_dim"]), window=int(meta["window"]),
                       num_layers=int(meta["num_layers"]), kv_heads=int(meta["kv_heads"]),
                       head_dim=int(meta["head_dim"]), model_hash=meta["model_hash"],
                       anchor_scale_mm=float(scale["pose_input_mm"]), fine_scale_mm=float(scale["fine_mm"]),
                       track_scale_mm=float(scale["track_mm"]), fine_frame=meta.get("fine_frame", "anchor"))
        except (ValueError, KeyError, TypeError) as e:
            raise ModelError(f"{where} has unreadable metadata ({type(e).__name__}: {e})", EXPORT_FIX) from None


def open_session(path: Path, threads: int = 2) -> "ort.InferenceSession":
    """An onnxruntime session: `threads` intra-op threads, one inter-op, sequential (batch 1, low latency)."""
    import onnxruntime as ort
    if not path.is_file():
        raise ModelError(f"model graph {path} does not exist", EXPORT_FIX)
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # No spinning: by default the intra-op threads busy-wait after each run, and take the cores from the numpy
    # work that follows in the step (the matches, the wall alignment). A scratch timing on the demo prior, 2 cores:
    # a Localizer step 26.7 -> 19.2 ms p50, the process's CPU 199% -> 133% (2026-12-22); `gabl bench ros` in the README.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several types for a bad file
        raise ModelError(f"{path} is not a loadable ONNX graph ({type(e).__name__}: {str(e).splitlines()[0][:200]})",
                         EXPORT_FIX) from None


def _check_io(sess, path: Path, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> None:
    have_in = {i.name for i in sess.get_inputs()}
    have_out = {o.name for o in sess.get_outputs()}
    missing = [n for n in inputs if n not in have_in] + [n for n in outputs if n not in have_out]
    if missing:
        raise ModelError(f"{path} lacks the inputs/outputs {', '.join(missing)} of the gabl contract "
                         "(docs/architecture.md)", EXPORT_FIX)


def load_model(model_dir: str | Path | None, threads: int = 2
               ) -> tuple["ort.InferenceSession", "ort.InferenceSession", ModelInfo]:
    """model_dir (None: the shipped model) -> (anchor session, frame session, ModelInfo).

    Raises ModelError naming the problem when a graph is missing or corrupt, lacks the contract's
    names or metadata, or when the two graphs come from different exports.
    """
    model_dir = default_model_dir() if model_dir is None else Path(model_dir)
    if not model_dir.is_dir():
        hint = " (the shipped model is not in this checkout yet)" if model_dir == default_model_dir() else ""
        what = "is a file, not a folder of the two graphs" if model_dir.exists() else "does not exist"
        raise ModelError(f"model folder {model_dir} {what}{hint}", EXPORT_FIX)
    anchor = open_session(model_dir / ANCHOR_ENCODER, threads)
    frame = open_session(model_dir / FRAME_STEP, threads)
    _check_io(anchor, model_dir / ANCHOR_ENCODER, ANCHOR_INPUTS, ("anchor_embedding",))
    _check_io(frame, model_dir / FRAME_STEP, FRAME_INPUTS, FRAME_OUTPUTS)
    info_a = ModelInfo.from_meta(anchor.get_modelmeta().custom_metadata_map, str(model_dir / ANCHOR_ENCODER))
    info = ModelInfo.from_meta(frame.get_modelmeta().custom_metadata_map, str(model_dir / FRAME_STEP))
    if info_a.model_hash != info.model_hash:
        raise ModelError(f"{model_dir}: {ANCHOR_ENCODER} (model {info_a.model_hash}) and {FRAME_STEP} "
                         f"(model {info.model_hash}) come from different exports", "export both again into one folder")
    return anchor, frame, info


def camera_mismatch(a: dict, b: dict, rtol: float = 1e-3) -> str:
    """Two {"intrinsics", "depth_intrinsics"} dicts of Intrinsics.to_dict() -> "" where they agree,
    else what differs ("intrinsics fx 81.28 / 60.1")."""
    out = []
    for key in CAMERA_KEYS:
        x, y = Intrinsics.from_dict(a[key]), Intrinsics.from_dict(b[key])
        if not x.close_to(y, rtol):   # the one closeness rule for cameras (the prior bundle's check too)
            out += [f"{key} {k} {u} / {v}" for k, u, v in zip(x.to_dict(), x.to_dict().values(),
                                                              y.to_dict().values()) if u != v]
    return ", ".join(out)


def load_depth_net(model_dir: str | Path | None, input_size: tuple[int, int], depth_size: tuple[int, int],
                   threads: int = 2, camera: dict | None = None):
    """model_dir's depth_net.onnx (or model_dir itself, where it is a file) -> (session, DepthNetConf), or
    None where the folder has none.
    input_size, depth_size: (h, w) of the model's frames and of its priors' depth maps (ModelInfo's);
    camera: the model's {"intrinsics", "depth_intrinsics"} (dicts), compared with the network's training
    camera where its file records one (files of `gabl train-depth` before 2026-12-18 do not).
    Raises ModelError when it is corrupt, lacks its names or metadata, or was made for other sizes or
    another camera."""
    from ..model.depth_conf import DepthNetConf
    path = default_model_dir() if model_dir is None else Path(model_dir)
    path = path if path.is_file() else path / DEPTH_NET
    if not path.exists():
        return None
    fix = DEPTH_FIX
    try:
        sess = open_session(path, threads)
        _check_io(sess, path, ("rgb",), ("log_depth",))
    except ModelError as e:   # their fix names the two main graphs' export
        raise ModelError(e.problem, fix) from None
    try:
        conf = DepthNetConf(**json.loads(sess.get_modelmeta().custom_metadata_map["gabl_depth_net"]))
    except (KeyError, ValueError, TypeError) as e:
        raise ModelError(f"{path} has no readable gabl_depth_net metadata ({type(e).__name__}: {e})", fix) from None
    if (conf.input_size,) * 2 != tuple(input_size) or (conf.depth_size,) * 2 != tuple(depth_size):
        raise ModelError(f"{path} takes {conf.input_size} px frames and gives {conf.depth_size} px depth maps, but the "
                         f"model takes {list(input_size)} and its priors hold {list(depth_size)}", fix)
    trained = sess.get_modelmeta().custom_metadata_map.get(DEPTH_CAMERA_KEY)
    if trained is not None and camera is not None:
        try:
            bad = camera_mismatch(json.loads(trained), camera)
        except (KeyError, ValueError, TypeError, AttributeError) as e:
            raise ModelError(f"{path} has unreadable {DEPTH_CAMERA_KEY} metadata ({type(e).__name__}: {e})", fix) from None
        if bad:
            raise ModelError(f"{path} was trained on frames of another camera than the model's (network / model: {bad})",
                             "train it on cases simulated with the model's camera (`gabl simulate --size "
                             f"{input_size[1]}`, the default --fov), or " + fix)
    return sess, conf


def zeros_state(info: ModelInfo) -> tuple[np.ndarray, np.ndarray]:
    """Empty KV cache: (past_key, past_value), each [L, Hkv, W, dh] float32."""
    return np.zeros(info.kv_shape, np.float32), np.zeros(info.kv_shape, np.float32)
