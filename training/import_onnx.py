"""`gabl import`: an exported MODEL_DIR (the two ONNX graphs) -> a torch checkpoint that `gabl train --init`,
`gabl export` and `gabl diagnose` take. With it a shipped model can be trained further (on more data, or a
user's own) although its training checkpoint is not in git.

The ONNX graphs hold every inference weight, but the exporter folds each BatchNorm that follows a
convolution into that convolution (weight and bias; docs/architecture.md, "ONNX split"). The import puts
the folded weights in the convolution and makes that BatchNorm the identity on its running statistics
(mean 0, variance 1 - eps, scale 1, the folded bias as its shift). In eval mode, and in training with
--freeze-bn (BatchNorm on its running statistics, the shipped recipe), that is the same function. In
training with batch statistics it is not: fine-tune an imported model with --freeze-bn.
`--norm-scale init` splits the fold again: each convolution back at its initialisation's RMS per output
channel, the rest of the scale in its BatchNorm's weight. The same function in another parametrisation,
so AdamW's steps have the relative size they had in training from scratch. On 400-step continuations of
the shipped model it made no difference (docs/results/selection_val2.md, twelfth session).

The RGB-depth Matcher is a training-only head, absent from the graphs: it starts from a fresh (seeded)
initialisation. The import is checked: torch and onnxruntime must agree on random inputs, or it fails.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError

# State-dict prefixes that no inference graph holds (training-only parts).
TRAINING_ONLY_PREFIXES = ("matcher.",)
GRAPHS = ("anchor_encoder.onnx", "frame_step.onnx")


def _module_path(node_name: str) -> list[str]:
    """'/depth_encoder/stages/stages.0/conv1/Conv' -> ['depth_encoder', 'stages.0', 'conv1']: the
    exporter's scope names, a container's name folded into its child's ('stages', 'stages.0')."""
    parts: list[str] = []
    for seg in node_name.strip("/").split("/")[:-1]:
        if parts and seg.startswith(parts[-1] + "."):
            parts[-1] = seg
        else:
            parts.append(seg)
    return parts


def _folded_norms(model) -> dict[str, str]:
    """{conv module name: the BatchNorm2d module name that reads its output}: the pairs the exporter
    folds. Found by running the model once with forward hooks (the code decides, not naming rules)."""
    import torch
    from torch import nn

    produced: list[tuple[torch.Tensor, str]] = []      # kept alive, so no id is reused
    pairs: dict[str, str] = {}
    hooks = []

    def after_norm(m, i, o, name):
        conv = [n for t, n in produced if t is i[0]]
        if conv:
            pairs[conv[0]] = name
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Conv2d):
            hooks.append(mod.register_forward_hook(lambda m, i, o, n=name: produced.append((o, n))))
        elif isinstance(mod, nn.BatchNorm2d):
            hooks.append(mod.register_forward_hook(lambda m, i, o, n=name: after_norm(m, i, o, n)))
    c = model.conf
    try:
        with torch.no_grad():
            model.eval()
            model.encode_rgb(torch.rand(1, 3, c.input_size, c.input_size))
            model.encode_depth(torch.rand(1, 1, c.depth_size, c.depth_size))
    finally:
        for h in hooks:
            h.remove()
    return pairs


def _split_scale(folded: np.ndarray, fresh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """folded: [C_out, C_in, k, k] conv weight with its BatchNorm's scale in it; fresh: the same conv's
    initialisation -> (weight with each output channel at the initialisation's RMS, [C_out] scale for the
    BatchNorm). weight * scale == folded."""
    rms = np.sqrt((folded.reshape(len(folded), -1) ** 2).mean(1))
    scale = np.where(rms > 0, rms / max(float(np.sqrt((fresh ** 2).mean())), 1e-12), 1.0).astype(folded.dtype)
    return folded / scale[:, None, None, None], scale


def onnx_to_state_dict(model, graphs: list, norm_scale: str = "identity") -> tuple[dict, list[str]]:
    """model: a GABL of the graphs' configuration; graphs: the loaded ONNX protos; norm_scale: where a
    folded BatchNorm's scale goes, 'identity' (all in the convolution) or 'init' (the convolution back at
    its initialisation's size, the rest in the BatchNorm's weight) -> (state dict for `model`, the keys no
    graph holds, left at `model`'s initialisation)."""
    import torch
    from onnx import numpy_helper

    target = {k: v.clone() for k, v in model.state_dict().items()}
    done: set[str] = set()

    def put(key: str, value: np.ndarray, transpose: bool = False) -> None:
        t = torch.from_numpy(np.ascontiguousarray(value.T if transpose else value).copy())
        if key not in target or key in done:
            raise GablError(f"the ONNX weight for '{key}' has no free place in this configuration",
                            "import a MODEL_DIR written by `gabl export` of this version")
        if tuple(t.shape) != tuple(target[key].shape):
            t = t.reshape(target[key].shape) if t.numel() == target[key].numel() else t
        if tuple(t.shape) != tuple(target[key].shape):
            raise GablError(f"'{key}': ONNX shape {tuple(t.shape)}, the model's {tuple(target[key].shape)}",
                            "import a MODEL_DIR written by `gabl export` of this version")
        target[key] = t.to(target[key].dtype)
        done.add(key)

    folded = _folded_norms(model)
    linear_keys = [k for k in target if k.endswith(".weight") and target[k].dim() == 2]
    leftovers: list[np.ndarray] = []
    for g in graphs:
        inits = {i.name: numpy_helper.to_array(i) for i in g.graph.initializer}
        for node in g.graph.node:          # equal initializers (e.g. zero-initialised heads) are deduplicated
            if node.op_type == "Identity" and node.input[0] in inits:    # into one, aliased by Identity nodes
                inits[node.output[0]] = inits[node.input[0]]
        anon = {k for k in inits if not k.startswith("m.")}
        for k, v in inits.items():
            if k.startswith("m.") and k[2:] not in done:
                put(k[2:], v)
        used: set[str] = set()
        for node in g.graph.node:
            names = [i for i in node.input if i in anon and i not in used]
            if not names or node.op_type == "Identity":
                continue
            used.update(names)
            path = _module_path(node.name)
            if node.op_type == "Conv":          # weight and bias of a conv with its BatchNorm folded in
                conv = ".".join(path)
                norm = folded.get(conv)
                if len(names) == 1:
                    put(f"{conv}.weight", inits[names[0]])
                else:
                    if norm is None:
                        raise GablError(f"the graph's '{conv}' has a bias but no BatchNorm follows it here",
                                        "import a MODEL_DIR written by `gabl export` of this version")
                    eps = dict(model.named_modules())[norm].eps
                    weight, scale = inits[names[0]], np.ones_like(inits[names[1]])
                    if norm_scale == "init":
                        weight, scale = _split_scale(weight, target[f"{conv}.weight"].numpy())
                    put(f"{conv}.weight", weight)
                    put(f"{norm}.weight", scale)
                    put(f"{norm}.bias", inits[names[1]])
                    put(f"{norm}.running_mean", np.zeros_like(inits[names[1]]))
                    put(f"{norm}.running_var", np.full_like(inits[names[1]], 1.0 - eps))
            elif node.op_type == "MatMul":      # a Linear's weight, stored transposed
                base = re.sub(r"_\d+$", "", path[-1])
                scope = [re.sub(r"_\d+$", "", s) for s in path[:-1]]
                cands = [k for k in linear_keys if k not in done and k.endswith(f".{base}.weight")
                         and all(s in k.split(".") for s in scope)]
                if not cands:
                    raise GablError(f"no Linear of this configuration fits the graph's node {node.name}",
                                    "import a MODEL_DIR written by `gabl export` of this version")
                put(cands[0], inits[names[0]], transpose=True)   # graph order = layer order
            else:
                leftovers += [inits[n] for n in names]
    # What is left (e.g. the null pose vector, folded into an Add): the one free tensor of its size.
    free = [k for k in target if k not in done and not k.startswith(TRAINING_ONLY_PREFIXES)
            and not k.endswith("num_batches_tracked")]
    for v in leftovers:
        fits = [k for k in free if target[k].numel() == v.size and k not in done]
        if len(fits) != 1:
            raise GablError(f"a {v.shape} constant of the graph fits {len(fits)} weights of this configuration",
                            "import a MODEL_DIR written by `gabl export` of this version")
        put(fits[0], v)
    missing = [k for k in target if k not in done and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in missing if not k.startswith(TRAINING_ONLY_PREFIXES)]
    if unexpected:
        raise GablError(f"the graphs hold no weights for {', '.join(unexpected[:4])}"
                        f"{' …' if len(unexpected) > 4 else ''}",
                        "import a MODEL_DIR written by `gabl export` of this version")
    return target, missing


def check_against_onnx(model, model_dir: Path, frames: int = 4, anchors: int = 32, seed: int = 0) -> float:
    """Run the imported torch model and onnxruntime on the same random anchors and frames -> the largest
    absolute difference over the anchor embeddings and every frame_step output."""
    import onnxruntime as ort
    import torch

    g = torch.Generator().manual_seed(seed)
    c = model.conf
    K = anchors
    adj = torch.zeros(K, K)
    adj[torch.arange(K - 1), torch.arange(1, K)] = 1
    adj = adj + adj.T
    depth = torch.rand(K, 1, c.depth_size, c.depth_size, generator=g) * 40
    pose = torch.randn(K, 9, generator=g)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    enc = ort.InferenceSession(str(model_dir / GRAPHS[0]), opts, providers=["CPUExecutionProvider"])
    step = ort.InferenceSession(str(model_dir / GRAPHS[1]), opts, providers=["CPUExecutionProvider"])
    model = model.eval()
    worst = 0.0
    with torch.no_grad():
        emb = model.encode_anchors(depth, pose, adj)
        emb_ort = enc.run(None, {"anchor_depth": depth.numpy(), "anchor_pose": pose.numpy(),
                                 "adjacency": adj.numpy()})[0]
        worst = max(worst, float(np.abs(emb_ort - emb.numpy()).max()))
        cache = torch.zeros(model.transformer.cache_shape())
        key, value = cache, cache.clone()
        ok, ov = cache.numpy(), cache.numpy().copy()
        for t in range(frames):
            rgb = torch.rand(1, 3, c.input_size, c.input_size, generator=g)
            pos = torch.tensor([t], dtype=torch.int64)
            outs = model.step(rgb, emb, key, value, pos)
            outs_ort = step.run(None, {"rgb": rgb.numpy(), "anchor_embedding": emb.numpy(), "past_key": ok,
                                       "past_value": ov, "position": pos.numpy()})
            for a, b in zip(outs_ort, outs):
                if b.dtype.is_floating_point:
                    worst = max(worst, float(np.abs(a - b.numpy()).max()))
            key, value = outs[-2], outs[-1]
            ok, ov = outs_ort[-2], outs_ort[-1]
    return worst


def import_model(model_dir: Path, seed: int = 0, tolerance: float = 1e-3, norm_scale: str = "identity"):
    """MODEL_DIR -> (GABL with the graphs' weights, info dict). Fails if torch and onnxruntime disagree."""
    import onnx
    import torch

    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import ModelConf

    from .onnx_weights import full_weights
    model_dir = Path(model_dir)
    missing_files = [f for f in GRAPHS if not (model_dir / f).is_file()]
    if missing_files:
        raise GablError(f"{model_dir} holds no {', '.join(missing_files)}",
                        "pass a MODEL_DIR written by `gabl export` (e.g. gabl_core/models/realtime)")
    graphs = []
    for f in GRAPHS:
        try:
            graph = onnx.load(str(model_dir / f))
        except Exception as e:  # noqa: BLE001 - protobuf raises several kinds on a damaged file
            raise GablError(f"{model_dir / f} is not a readable ONNX graph ({type(e).__name__})",
                            "export the model again with `gabl export`") from None
        graphs.append(full_weights(graph))   # float16-stored weights (gabl export --anchor-weights) as float32
    meta = {p.key: p.value for p in graphs[1].metadata_props}
    try:
        conf = ModelConf.from_dict(json.loads(meta["model_conf"]))
    except (KeyError, ValueError, TypeError):
        raise GablError(f"{model_dir / GRAPHS[1]} has no readable model_conf metadata",
                        "re-export it with `gabl export` of this version") from None
    torch.manual_seed(seed)
    model = GABL(conf)
    state, fresh = onnx_to_state_dict(model, graphs, norm_scale)
    model.load_state_dict(state)
    diff = check_against_onnx(model, model_dir)
    if not diff <= tolerance:
        raise GablError(f"the imported weights differ from the graphs' (largest output difference {diff:.2e} > "
                        f"{tolerance:g})", "import a MODEL_DIR written by `gabl export` of this version")
    return model, {"model_dir": str(model_dir), "model_hash": meta.get("model_hash"), "max_abs_diff": diff,
                   "fresh": fresh, "norm_scale": norm_scale}


def main(argv: list[str], prog: str = "gabl import") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("model_dir", type=Path, help="MODEL_DIR from `gabl export` (e.g. gabl_core/models/realtime)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint to write (atomically), e.g. data/runs/shipped.pt")
    p.add_argument("--seed", type=int, default=0, help="initialisation of the training-only parts (the matcher)")
    p.add_argument("--norm-scale", choices=("identity", "init"), default="identity",
                   help="where a folded BatchNorm's scale goes: all in the convolution ('identity'), or the "
                        "convolution back at its initialisation's size and the rest in the BatchNorm ('init')")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out checkpoint")
    args = p.parse_args(argv)
    import torch

    from gabl_core.fileio import atomic_path, check_writable
    # Before the import's work (minutes for a large model), not at the save.
    if args.out.is_dir():
        raise GablError(f"--out {args.out} is a folder", "pass a file name for the checkpoint, e.g. data/runs/shipped.pt")
    if args.out.exists() and not args.overwrite:
        raise GablError(f"--out {args.out} exists", "pass --overwrite to replace it, or choose another --out")
    check_writable(args.out)
    model, info = import_model(args.model_dir, args.seed, norm_scale=args.norm_scale)
    state = {"model": model.state_dict(), "optim": None, "step": 0, "model_conf": model.conf.to_dict(),
             "train_conf": None, "clip_conf": None, "imported": info}
    with atomic_path(args.out) as tmp:
        torch.save(state, tmp)
    fresh = sorted({k.split(".")[0] for k in info["fresh"]})
    print(f"imported {args.model_dir} (model_hash {info['model_hash']}) to {args.out}: torch and onnxruntime agree "
          f"within {info['max_abs_diff']:.1e}; not in the graphs, freshly initialised: {', '.join(fresh) or 'nothing'}. "
          "Fine-tune it with `gabl train --init ... --freeze-bn`")
    return 0


if __name__ == "__main__":
    from gabl_core.cli import run_module
    sys.exit(run_module("training.import_onnx", sys.argv[1:], prog="gabl import"))
