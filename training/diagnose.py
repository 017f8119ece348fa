"""`gabl diagnose`: does a trained model use the images at all?

    gabl diagnose --checkpoint RUN_DIR/checkpoint.pt --data DIR [--batches 8] [--layers] [--json]

A model that only learned where scopes usually are scores like a constant guess (`gabl evaluate`'s
`carina` row), and the losses alone do not tell that apart from slow learning. This command measures
it directly, on clips drawn as in training, in eval mode (as exported):

- `z_video_variation`: mean over frames of |z_video - mean| / |mean| (mean over the batch's frames).
  Near 0: the Transformer's output is the same vector whatever the frame (collapsed).
- `coarse_ce` and `coarse_ce_other_frames`: the coarse cross-entropy against the soft targets with the
  clip's own frames, and with the frames of a clip of another case in their place (same anchors,
  same targets). `image_gain_nats` is the difference: about 0 means the coarse head ignores the image.
- `residual_constant_norm`, `residual_frame_norm`: the Transformer's residual stream before its final
  RMSNorm, split into the part common to the batch's frames and the rest (a large common part is how
  the output collapses: the norm divides both by the total).
- `layer{i}_{attn,mlp}_{constant,frame}_norm` (printed with --layers): the same split of what each
  Transformer block's attention and MLP add to the residual stream: where the common part comes from.
- `anchor_error_mm`: median distance from the predicted anchor to the camera.
- `track_mse` and `track_mse_other_frames`, `track_image_gain`: the same for the tracker's offsets.
- `fine_trans_rmse_mm`, `fine_rot_rmse` (6D units) against `..._zero`: the regressor's offset error (on the
  true anchor, as trained) and that of no offset at all (the anchor's frame itself): has it learned
  anything? `track_trans_rmse_mm`, `track_rot_rmse` and their `_zero`: the same for the tracker.
- `frame_coarse_ce`, `frame_coarse_ce_other_frames`, `frame_image_gain_nats`, `frame_anchor_error_mm`:
  the same coarse figures for each frame's RGB embedding alone (z_rgb against the anchors, before the
  Transformer): what `gabl train --frame-coarse-weight` trains. Meaningful only for such checkpoints.

By default the model runs as exported: no pose tokens, BatchNorm on its running statistics. Two options
reproduce training's conditions instead, to measure what each contributes to the training loss
(docs/model.md, "Train as it runs"): `--pose-keep-prob P` feeds each frame's ground-truth pose token with
probability P (the paper trains with 0.25), `--batch-stats` normalises with each batch's statistics.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError
from gabl_core.model.heads import coarse_logits


def diagnose(model, cases: list, model_conf, clip_conf, batches: int = 8, seed: int = 0,
             pose_keep_prob: float = 0.0, batch_stats: bool = False) -> dict[str, float]:
    """model: GABL (eval mode is set here; with batch_stats its BatchNorm layers normalise by each batch's
    statistics, as in training, and their running statistics move); cases: training.data.Case list (at least 2);
    pose_keep_prob: probability of each frame's ground-truth pose token (0: as at inference)
    -> {figure name: value}, means over `batches` batches."""
    if len(cases) < 2:
        raise GablError(f"{len(cases)} case given; the diagnosis swaps in frames of another case",
                        "pass a dataset folder with at least 2 cases")
    from .train import set_batchnorm_training
    model.eval()
    if batch_stats:
        set_batchnorm_training(model, True)
    clip_conf = replace(clip_conf, cases_per_batch=1)   # one case's anchors per batch
    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    seen: dict = {}   # the final norm's input, by a forward hook
    hooks = [model.transformer.norm.register_forward_hook(lambda mod, inp, out: seen.__setitem__("residual", inp[0]))]
    for i, block in enumerate(model.transformer.layers):
        for part in ("attn", "mlp"):
            hooks.append(getattr(block, part).register_forward_hook(
                lambda mod, inp, out, key=f"layer{i}_{part}": seen.__setitem__(key, out)))
    try:
        _run(model, cases, model_conf, clip_conf, batches, rng, acc, seen, pose_keep_prob)
    finally:
        for h in hooks:
            h.remove()
    res = {k: float(np.mean(v)) for k, v in acc.items()}
    res["image_gain_nats"] = res["coarse_ce_other_frames"] - res["coarse_ce"]
    res["frame_image_gain_nats"] = res["frame_coarse_ce_other_frames"] - res["frame_coarse_ce"]
    if "track_mse" in res:
        res["track_image_gain"] = res["track_mse_other_frames"] - res["track_mse"]
    return res


def _run(model, cases, model_conf, clip_conf, batches, rng, acc: dict, seen: dict, pose_keep_prob: float = 0.0) -> None:
    """Accumulate each batch's figures into `acc`."""
    import torch
    import torch.nn.functional as F

    from .data import make_batch
    with torch.no_grad():
        for _ in range(batches):
            b = make_batch(cases, rng, model_conf, clip_conf)
            other = b
            while other["case_index"][0] == b["case_index"][0]:    # frames of another case
                other = make_batch(cases, rng, model_conf, clip_conf)
            t = {k: torch.as_tensor(v) for k, v in b.items() if k != "anchors"}
            # The own clip's pose tokens in both runs; drawn only when asked, so the default's batches stay those of before.
            keep = (torch.as_tensor(rng.random(t["rgb"].shape[:2]) < pose_keep_prob) if pose_keep_prob > 0
                    else torch.zeros(t["rgb"].shape[:2], dtype=torch.bool))
            emb = model.encode_anchors(*(torch.as_tensor(x) for x in b["anchors"][0]))
            emb = emb[None].expand(t["rgb"].shape[0], -1, -1)
            target = t["anchor_target"].flatten(0, 1)
            valid = t["track_valid"].flatten()
            scale = model_conf.translation_scale_mm
            anchors = torch.as_tensor(b["anchors"][0][1])[:, :3] * scale
            cam = t["pose"].flatten(0, 1)[:, :3] * scale
            for suffix, rgb in (("", t["rgb"]), ("_other_frames", torch.as_tensor(other["rgb"]))):
                out = model(rgb, emb, t["pose"], keep, t["anchor_label"])
                logits = out["anchor_logits"].flatten(0, 1)
                acc.setdefault("coarse_ce" + suffix, []).append(F.cross_entropy(logits, target).item())
                frame_logits = coarse_logits(out["z_rgb"], emb[:, None]).flatten(0, 1)
                acc.setdefault("frame_coarse_ce" + suffix, []).append(F.cross_entropy(frame_logits, target).item())
                if "track_pose" in out:
                    err = (out["track_pose"] - t["track_target"]).pow(2).sum(-1).flatten()[valid]
                    acc.setdefault("track_mse" + suffix, []).append(err.mean().item())
                if not suffix:
                    _offset_errors(acc, out, t, model_conf)
                    z = out["z_video"].flatten(0, 1)
                    mean = z.mean(0)
                    acc.setdefault("z_video_variation", []).append(((z - mean).norm(dim=1).mean() / mean.norm()).item())
                    for key, value in seen.items():
                        r = value.flatten(0, 1)      # [B*S, D]: the batch's frames
                        r_mean = r.mean(0)
                        acc.setdefault(f"{key}_constant_norm", []).append(r_mean.norm().item())
                        acc.setdefault(f"{key}_frame_norm", []).append((r - r_mean).norm(dim=1).mean().item())
                    for name, lg in (("anchor_error_mm", logits), ("frame_anchor_error_mm", frame_logits)):
                        acc.setdefault(name, []).append((anchors[lg.argmax(1)] - cam).norm(dim=1).median().item())


def _offset_errors(acc: dict, out: dict, t: dict, model_conf) -> None:
    """RMS errors of the fine and tracker offsets, and of predicting none (translation 0, rotation identity)."""
    import torch
    identity = torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=torch.float32)
    for head, scale, valid in (("fine", model_conf.fine_scale_mm, None),
                               ("track", model_conf.track_scale_mm, t["track_valid"].flatten())):
        if f"{head}_pose" not in out:
            continue
        pred, target = out[f"{head}_pose"].flatten(0, 1), t[f"{head}_target"].flatten(0, 1)
        if valid is not None:
            pred, target = pred[valid], target[valid]
        for name, p in (("", pred), ("_zero", identity.expand_as(target))):
            sq = (p - target).pow(2)
            acc.setdefault(f"{head}_trans_rmse_mm{name}", []).append(scale * sq[:, :3].sum(1).mean().sqrt().item())
            acc.setdefault(f"{head}_rot_rmse{name}", []).append(sq[:, 3:].sum(1).mean().sqrt().item())


def main(argv: list[str], prog: str = "gabl diagnose") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="RUN_DIR/checkpoint.pt of `gabl train`")
    p.add_argument("--data", required=True, type=Path, help="cases written by `gabl simulate` (at least 2)")
    p.add_argument("--batches", type=int, default=8, help="batches of training-shaped clips to average")
    p.add_argument("--max-cases", type=int, default=20, help="load at most this many cases")
    p.add_argument("--clip-len", type=int, default=None,
                   help="frames per clip (default: the checkpoint's training clips; 64 for one from `gabl import`)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--layers", action="store_true", help="also print what each Transformer block adds")
    p.add_argument("--pose-keep-prob", type=float, default=0.0,
                   help="feed each frame's ground-truth pose token with this probability, as training does (default 0: as at inference)")
    p.add_argument("--batch-stats", action="store_true",
                   help="BatchNorm normalises by each batch's statistics, as training does without --freeze-bn")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.batches < 1 or args.max_cases < 2 or args.threads < 1 or (args.clip_len is not None and args.clip_len < 2):
        raise GablError("--batches and --threads must be >= 1, --max-cases and --clip-len >= 2", "pass larger values")
    import torch

    from .data import Case, ClipConf, find_cases
    from .train import load_trained
    torch.set_num_threads(args.threads)
    model, state = load_trained(args.checkpoint)
    model_conf = model.conf
    # `gabl import` writes no clip_conf (None): the clips are then shaped as ClipConf's defaults.
    saved = dict(state.get("clip_conf") or {})
    if args.clip_len is not None:
        saved["clip_len"] = args.clip_len
    clip_conf = ClipConf(**{k: v for k, v in saved.items() if k in ClipConf.__dataclass_fields__})
    cases = [Case(c, model_conf, clip_conf) for c in find_cases(args.data)[:args.max_cases]]
    if not 0.0 <= args.pose_keep_prob <= 1.0:
        raise GablError(f"--pose-keep-prob must be in [0, 1] (got {args.pose_keep_prob})", "pass a probability")
    res = diagnose(model, cases, model_conf, clip_conf, args.batches, args.seed, args.pose_keep_prob, args.batch_stats)
    res.update(checkpoint=str(args.checkpoint), step=int(state["step"]), cases=len(cases),
               pose_keep_prob=args.pose_keep_prob, batch_stats=args.batch_stats)
    if args.json:
        from gabl_core.report import dumps
        print(dumps(res, indent=1))
        return 0
    mode = "eval mode" if not args.batch_stats else "eval mode but BatchNorm on batch statistics"
    if args.pose_keep_prob > 0:
        mode += f", pose tokens kept with p = {args.pose_keep_prob:g}"
    print(f"{args.checkpoint} (step {state['step']}) on {len(cases)} cases, {args.batches} batches, {mode}")
    rows = [("z_video_variation", "Transformer output: |z - mean| / |mean| over frames (~0: collapsed)"),
            ("residual_constant_norm", "before the final RMSNorm: norm of the part common to all frames"),
            ("residual_frame_norm", "... and of the part that varies with the frame"),
            ("coarse_ce", "coarse cross-entropy, own frames"),
            ("coarse_ce_other_frames", "coarse cross-entropy, another case's frames"),
            ("image_gain_nats", "what the frames are worth to the coarse head (~0: ignored)"),
            ("anchor_error_mm", "median distance predicted anchor - camera (mm)"),
            ("track_mse", "tracker offset MSE, own frames"),
            ("track_mse_other_frames", "tracker offset MSE, another case's frames"),
            ("track_image_gain", "what the frames are worth to the tracker (~0: ignored)"),
            ("fine_trans_rmse_mm", "fine offset translation RMS error on the true anchor (mm)"),
            ("fine_trans_rmse_mm_zero", "... of no offset (the anchor's frame itself)"),
            ("fine_rot_rmse", "fine offset rotation RMS error (6D units; 2 = a 90-degree-scale miss)"),
            ("fine_rot_rmse_zero", "... of no rotation offset"),
            ("track_rot_rmse", "tracker rotation RMS error (6D units)"),
            ("track_rot_rmse_zero", "... of no rotation"),
            ("track_trans_rmse_mm", "tracker translation RMS error (mm)"),
            ("track_trans_rmse_mm_zero", "... of no motion"),
            ("frame_coarse_ce", "single frame (z_rgb, before the Transformer): coarse cross-entropy"),
            ("frame_coarse_ce_other_frames", "... with another case's frames"),
            ("frame_image_gain_nats", "... what the frames are worth (--frame-coarse-weight trains it)"),
            ("frame_anchor_error_mm", "... median distance predicted anchor - camera (mm)")]
    if args.layers:
        rows += [(f"layer{i}_{part}_{kind}_norm", f"block {i}'s {part} output: part {'common to all frames' if kind == 'constant' else 'that varies'}")
                 for i in range(model_conf.transformer.num_layers) for part in ("attn", "mlp") for kind in ("constant", "frame")]
    for k, text in rows:
        if k in res:
            print(f"  {k:<24} {res[k]:9.4f}   {text}")
    return 0


if __name__ == "__main__":
    from gabl_core.cli import run_module
    sys.exit(run_module("training.diagnose", sys.argv[1:], prog="gabl diagnose"))
