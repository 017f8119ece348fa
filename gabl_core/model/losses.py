"""The four losses of the paper, weighted 1:1:1:1 (section 3.3).

- coarse: cross-entropy over the K anchors of the clip's case, against the soft target `anchor_target`
  (anchors a few mm from the camera share the credit; training/data.py) or, without it, the one-hot label.
- fine / track: uncertainty-weighted MSE (Kendall & Gal) on 9-d offset vectors,
  mean_i( ||v_hat_i - v_i||^2 * exp(-s_i) + s_i ), s = log variance; with two log variances
  (ModelConf.logvar_parts = 2) the translation (3) and rotation (6) parts each get their own term.
- match: BCE between sigmoid(matcher logit) and the soft label exp(-||P_i - P_j||^2), where P is the
  canonical pose vector with translation in units of `match_scale_mm` (5 mm) and the 6D rotation
  as is: two views 5 mm apart with the same rotation get 1/e.
- coarse_frame (not in the paper; off unless weighted): the coarse loss on each frame's RGB embedding
  z_rgb before the Transformer, so that the encoder is pushed to localize single frames (docs/model.md).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .heads import coarse_logits


def uncertainty_mse(pred: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor,
                    valid: torch.Tensor | None = None) -> torch.Tensor:
    """pred, target: [..., 9]; logvar: [...] (one over the 9 numbers) or [..., 2] (translation, rotation);
    valid: [...] bool -> scalar."""
    err = (pred - target).pow(2)
    if logvar.dim() == pred.dim() - 1:
        per = err.sum(-1) * torch.exp(-logvar) + logvar
    elif logvar.dim() == pred.dim() and logvar.shape[-1] == 2:
        sq = torch.stack([err[..., :3].sum(-1), err[..., 3:].sum(-1)], -1)
        per = (sq * torch.exp(-logvar) + logvar).sum(-1)
    else:
        raise ValueError(f"logvar {list(logvar.shape)} fits neither [...] nor [..., 2] for pred {list(pred.shape)}")
    if valid is None:
        return per.mean()
    return (per * valid).sum() / valid.sum().clamp(min=1)


def match_labels(pose_i: torch.Tensor, pose_j: torch.Tensor) -> torch.Tensor:
    """pose_*: [N, 9] (translation / match scale, 6D) -> [N] soft labels exp(-||P_i - P_j||^2)."""
    return torch.exp(-(pose_i - pose_j).pow(2).sum(-1))


def gabl_losses(model, out: dict, batch: dict, generator: torch.Generator | None = None,
                frame_coarse_weight: float = 0.0, anchor_embedding: torch.Tensor | None = None,
                weights: dict[str, float] | None = None) -> dict[str, torch.Tensor]:
    """out: GABL.forward outputs; batch: anchor_label [B, S], anchor_target [B, S, K] (optional), fine_target [B, S, 9], track_target
    [B, S, 9], track_valid [B, S], depth [B, S, 1, h, w] mm, match_pose [B, S, 9]; anchor_embedding: [B, K, D]
    (needed when frame_coarse_weight > 0); weights: per-loss weights of the total (default 1 each, the
    paper's) -> {"coarse", "fine", "track", "match", "coarse_frame", "total"} scalars (switched-off parts
    are absent; each part is reported unweighted)."""
    # The loss functions take float32 inputs whatever the forward's precision (--precision bf16 computes
    # the outputs, the matcher's and the frame-coarse logits in bfloat16; the reductions are float32).
    out = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in out.items()}
    target = batch.get("anchor_target")
    target = (batch["anchor_label"] if target is None else target).flatten(0, 1)
    losses = {"coarse": F.cross_entropy(out["anchor_logits"].flatten(0, 1), target)}
    if "fine_pose" in out:
        losses["fine"] = uncertainty_mse(out["fine_pose"], out["fine_logvar"], batch["fine_target"])
    if "track_pose" in out:
        losses["track"] = uncertainty_mse(out["track_pose"], out["track_logvar"], batch["track_target"],
                                          batch["track_valid"])
    if model.matcher is not None:
        z_rgb = out["z_rgb"].flatten(0, 1)
        N = z_rgb.shape[0]
        # 50%: the frame's own depth map (positive); else another frame of the batch.
        own = torch.rand(N, generator=generator) < 0.5
        other = (torch.arange(N) + torch.randint(1, max(N, 2), (N,), generator=generator)) % N
        j = torch.where(own, torch.arange(N), other).to(z_rgb.device)
        depth = batch["depth"].flatten(0, 1)[j]
        z_depth = model.encode_depth(depth)
        pose = batch["match_pose"].flatten(0, 1)
        labels = match_labels(pose, pose[j])
        losses["match"] = F.binary_cross_entropy_with_logits(model.matcher(z_rgb, z_depth).float(), labels)
    weights = weights or {}
    total = sum(weights.get(k, 1.0) * v for k, v in losses.items())
    if frame_coarse_weight > 0:
        frame_logits = coarse_logits(out["z_rgb"], anchor_embedding[:, None]).float()   # [B, S, K]
        losses["coarse_frame"] = F.cross_entropy(frame_logits.flatten(0, 1), target)
        total = total + frame_coarse_weight * losses["coarse_frame"]
    losses["total"] = total
    return losses
