"""`gabl export`: a checkpoint (or an untrained preset) -> MODEL_DIR with the two ONNX graphs of
docs/architecture.md ("ONNX split"): anchor_encoder.onnx (once per patient) and frame_step.onnx
(per frame, sliding-window KV cache as inputs/outputs), each with the contract's metadata_props.
The anchor encoder stores its weights as float16 by default (onnx_weights.py). The folder is written atomically.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from gabl_core.errors import GablError
from gabl_core.runtime.onnx_model import DEPTH_NET

from .onnx_weights import WEIGHT_TYPES, check_weight_type, half_weights, storage_hash

GABL_VERSION = "0.1.0"
ANCHOR_INPUTS = ["anchor_depth", "anchor_pose", "adjacency"]
ANCHOR_OUTPUTS = ["anchor_embedding"]
STEP_INPUTS = ["rgb", "anchor_embedding", "past_key", "past_value", "position"]
STEP_OUTPUTS = ["anchor_logits", "anchor_index", "fine_pose", "fine_logvar", "track_pose", "track_logvar",
                "present_key", "present_value"]


def is_model_file(path: Path) -> bool:
    """A file that export writes into MODEL_DIR (the graphs, model.json)."""
    return path.is_file() and (path.suffix == ".onnx" or path.name == "model.json")


def check_model_out(out: Path) -> None:
    """GablError unless `out` is new, empty, or a model folder (only files export writes): the export
    replaces the whole folder, so a run folder or a dataset named by mistake is refused before the work."""
    from gabl_core.fileio import check_folder_writable
    out = Path(out)
    check_folder_writable(out)
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if not is_model_file(p))
        if other:
            raise GablError(f"--out {out} is a folder that is not a model folder (it holds "
                            f"{', '.join(other[:4])}{' …' if len(other) > 4 else ''}), and the export replaces "
                            "the whole folder", "choose a new folder, or one written by `gabl export`, for --out")


def model_hash(model) -> str:
    """sha256 of the configuration and weights (16 hex): ties cached anchor embeddings to a model."""
    h = hashlib.sha256(json.dumps(model.conf.to_dict(), sort_keys=True).encode())
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def model_camera(conf) -> dict[str, dict]:
    """The model's cameras: its frames' and its priors' depth maps' (SNRLab's scope at its sizes)."""
    from gabl_core.camera import Intrinsics
    return {"intrinsics": Intrinsics.snrlab().scaled(conf.input_size).to_dict(),
            "depth_intrinsics": Intrinsics.snrlab().scaled(conf.depth_size).to_dict()}


def metadata(model, anchor_weights: str = "float16") -> dict[str, str]:
    """The contract's metadata_props of both graphs (anchor_weights: how the anchor encoder stores its weights)."""
    c, t = model.conf, model.conf.transformer
    cam = model_camera(c)
    return {"gabl_version": GABL_VERSION, "preset": c.preset, "input_size": f"{c.input_size},{c.input_size}",
            "depth_size": f"{c.depth_size},{c.depth_size}",
            "intrinsics": json.dumps(cam["intrinsics"]), "depth_intrinsics": json.dumps(cam["depth_intrinsics"]),
            "embed_dim": str(c.embed_dim), "window": str(t.window), "num_layers": str(t.num_layers),
            "kv_heads": str(t.kv_heads), "head_dim": str(t.head_dim),
            "model_hash": storage_hash(model_hash(model), anchor_weights),
            "pose_scale": json.dumps({"fine_mm": c.fine_scale_mm, "track_mm": c.track_scale_mm,
                                      "pose_input_mm": c.translation_scale_mm}),
            "fine_frame": c.fine_frame, "anchor_weights": anchor_weights, "model_conf": json.dumps(c.to_dict())}


def check_depth_net(path: Path, conf) -> None:
    """GablError (ModelError) unless `path` is a depth network for this model's frame and depth sizes."""
    from gabl_core.runtime.onnx_model import load_depth_net
    if not path.is_file() or path.suffix != ".onnx":
        raise GablError(f"--depth {path} is not an ONNX file", f"pass OUT/{DEPTH_NET} of `gabl train-depth` "
                        "(any name ending in .onnx; it is copied in as " + DEPTH_NET + ")")
    load_depth_net(path, (conf.input_size,) * 2, (conf.depth_size,) * 2, threads=1, camera=model_camera(conf))


def export_model(model, out_dir: Path, opset: int = 17, num_anchors: int = 8, depth: Path | None = None,
                 anchor_weights: str = "float16") -> Path:
    """model: a GABL in any mode (exported in eval) -> out_dir with the two graphs (and depth: a
    `gabl train-depth` depth_net.onnx, copied in as the depth match's network, checked first);
    anchor_weights: "float16" (half the anchor encoder's file; the embedding moves by float16 rounding) or "float32"."""
    import shutil

    import onnx
    import torch

    from gabl_core.fileio import atomic_path

    check_weight_type(anchor_weights)   # before any work
    check_model_out(out_dir)
    if depth is not None:
        check_depth_net(Path(depth), model.conf)
    was_training = model.training
    model = model.eval().cpu()
    c = model.conf

    class AnchorEncoder(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, anchor_depth, anchor_pose, adjacency):
            return self.m.encode_anchors(anchor_depth, anchor_pose, adjacency)

    class FrameStep(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, rgb, anchor_embedding, past_key, past_value, position):
            return self.m.step(rgb, anchor_embedding, past_key, past_value, position)

    K, h = num_anchors, c.depth_size
    adj = torch.zeros(K, K)
    adj[torch.arange(K - 1), torch.arange(1, K)] = 1
    adj = adj + adj.T
    anchor_args = (torch.rand(K, 1, h, h) * 40, torch.randn(K, 9), adj)
    cache = torch.zeros(model.transformer.cache_shape())
    step_args = (torch.rand(1, 3, c.input_size, c.input_size), torch.randn(K, c.embed_dim), cache, cache.clone(),
                 torch.zeros(1, dtype=torch.int64))
    meta = metadata(model, anchor_weights)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        for name, module, args, ins, outs, dyn in (
                ("anchor_encoder.onnx", AnchorEncoder(model).eval(), anchor_args, ANCHOR_INPUTS, ANCHOR_OUTPUTS,
                 {"anchor_depth": {0: "K"}, "anchor_pose": {0: "K"}, "adjacency": {0: "K", 1: "K"},
                  "anchor_embedding": {0: "K"}}),
                ("frame_step.onnx", FrameStep(model).eval(), step_args, STEP_INPUTS, STEP_OUTPUTS,
                 {"anchor_embedding": {0: "K"}, "anchor_logits": {0: "K"}})):
            path = tmp / name
            with torch.no_grad():
                torch.onnx.export(module, args, str(path), input_names=ins, output_names=outs, dynamic_axes=dyn,
                                  opset_version=opset, dynamo=False, do_constant_folding=True)
            proto = onnx.load(str(path))
            if name == "anchor_encoder.onnx" and anchor_weights == "float16":
                half_weights(proto)
            del proto.metadata_props[:]
            for k, v in meta.items():
                proto.metadata_props.add(key=k, value=v)
            onnx.checker.check_model(proto)
            onnx.save(proto, str(path))
        if depth is not None:
            shutil.copyfile(depth, tmp / DEPTH_NET)
        (tmp / "model.json").write_text(json.dumps({k: (json.loads(v) if k in ("model_conf", "pose_scale",
                                                     "intrinsics", "depth_intrinsics") else v)
                                                    for k, v in meta.items()}, indent=1))
    model.train(was_training)  # torch.onnx.export restores the wrappers' mode; keep the caller's
    return Path(out_dir)


def main(argv: list[str], prog: str = "gabl export") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", nargs="?", type=Path, help="RUN_DIR/checkpoint.pt from `gabl train`")
    p.add_argument("--out", required=True, type=Path, help="MODEL_DIR to write (new, empty, or a model folder: replaced atomically)")
    p.add_argument("--preset", default="realtime", help="with --untrained: the preset to export")
    p.add_argument("--untrained", action="store_true", help="export randomly initialised weights (seeded)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--depth", type=Path, default=None,
                   help=f"a {DEPTH_NET} of `gabl train-depth` to include (the runtime's depth match; without it the "
                        "folder has none, and the match is off)")
    p.add_argument("--anchor-weights", choices=WEIGHT_TYPES, default="float16",
                   help="how anchor_encoder.onnx stores its weights (float16: half the file, float32 arithmetic; "
                        "it runs once per patient)")
    args = p.parse_args(argv)
    import torch

    from gabl_core.model.gabl import GABL, parameter_counts
    from gabl_core.model.presets import get_preset

    from .train import load_trained
    if args.opset < 17:
        raise GablError(f"opset {args.opset} is too old", "pass --opset 17 or newer")
    if args.untrained == (args.checkpoint is not None):
        raise GablError("pass either a CHECKPOINT or --untrained", "e.g. `gabl export RUN_DIR/checkpoint.pt --out MODEL_DIR`")
    check_model_out(args.out)
    if args.untrained:
        torch.manual_seed(args.seed)
        model = GABL(get_preset(args.preset))
    else:
        model, _ = load_trained(args.checkpoint, ", or pass --untrained to export a preset's fresh weights")
    counts = parameter_counts(model)
    dropped = args.depth is None and (Path(args.out) / DEPTH_NET).is_file()
    out = export_model(model, args.out, args.opset, depth=args.depth, anchor_weights=args.anchor_weights)
    sizes = ", ".join(f"{f.name} {f.stat().st_size / 1e6:.1f} MB" for f in sorted(out.glob("*.onnx")))
    print(f"exported '{model.conf.preset}' ({counts['total'] / 1e6:.2f}M parameters) to {out}: {sizes}"
          + ("" if args.depth else f" (no depth network: pass --depth OUT/{DEPTH_NET} of `gabl train-depth` for the depth match)"))
    if dropped:
        print(f"warning: the folder's previous {DEPTH_NET} is gone with the old export (the folder is replaced whole); "
              f"export again with --depth PATH/{DEPTH_NET} to keep the depth match", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from gabl_core.cli import run_module
    sys.exit(run_module("training.export", sys.argv[1:], prog="gabl export"))
