"""The GABL network: encoders, anchor graph, causal Transformer and heads (paper, section 3)."""
from __future__ import annotations

import torch
from torch import nn

from .gcn import AnchorGraphEncoder
from .heads import Matcher, PoseHead, coarse_logits
from .pose_encoder import PoseEncoder
from .presets import ModelConf
from .resnetv2 import ResNetV2
from .transformer import CausalTransformer


class GABL(nn.Module):
    def __init__(self, conf: ModelConf):
        super().__init__()
        self.conf = conf
        D = conf.embed_dim
        self.rgb_encoder = ResNetV2(conf.rgb, 3, D)
        # Depth input channels: log(1 + d / 10 mm) and the hit mask (d > 0): "no hit" is not "near".
        self.depth_encoder = ResNetV2(conf.depth, 2, D)
        self.pose_encoder = PoseEncoder(D, conf.pose_hidden)
        self.graph_encoder = AnchorGraphEncoder(D, conf.gcn_layers, conf.use_gcn)
        self.null_pose = nn.Parameter(torch.zeros(D))
        nn.init.normal_(self.null_pose, std=0.02)
        self.transformer = CausalTransformer(D, conf.transformer)
        P = conf.logvar_parts
        self.regressor = PoseHead(2 * D, D, conf.logvar_clamp, P) if conf.use_regressor else None
        self.tracker = PoseHead(D, D, conf.logvar_clamp, P) if conf.use_tracker else None
        self.matcher = Matcher(D) if conf.use_matcher else None

    # --- encoders -------------------------------------------------------------------
    def encode_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: [N, 3, H, W] float in [0, 1] -> [N, D]."""
        return self.rgb_encoder((rgb - 0.5) / 0.25)

    def encode_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """depth: [N, 1, h, w] mm, 0 = no hit -> [N, D]."""
        x = torch.cat([torch.log1p(depth.clamp(min=0) / self.conf.depth_scale_mm), (depth > 0).float()], 1)
        return self.depth_encoder(x)

    def encode_anchors(self, anchor_depth: torch.Tensor, anchor_pose: torch.Tensor,
                       adjacency: torch.Tensor) -> torch.Tensor:
        """anchor_depth: [K, 1, h, w] mm; anchor_pose: [K, 9] canonical; adjacency: [K, K] 0/1 -> [K, D]."""
        z = self.pose_encoder(anchor_pose) + self.encode_depth(anchor_depth)
        return self.graph_encoder(z, adjacency)

    def pose_tokens(self, pose: torch.Tensor | None, keep: torch.Tensor | None, shape) -> torch.Tensor:
        """pose: [B, S, 9] canonical or None; keep: [B, S] bool (Bernoulli(p) in training) -> [B, S, D].
        Where keep is False (always at inference) the learnable null vector stands in."""
        null = self.null_pose.expand(*shape, -1)
        if pose is None or keep is None:
            return null
        return torch.where(keep[..., None], self.pose_encoder(pose), null)

    # --- heads ----------------------------------------------------------------------
    def heads(self, z_video: torch.Tensor, z_anchor: torch.Tensor, fine_anchor: torch.Tensor | None = None
              ) -> dict[str, torch.Tensor]:
        """z_video: [..., D]; z_anchor: [..., K, D] (broadcast to z_video's leading dims);
        fine_anchor: [...] anchor index whose embedding conditions the regressor (None: the argmax)."""
        out = {"anchor_logits": coarse_logits(z_video, z_anchor)}
        out["anchor_index"] = out["anchor_logits"].argmax(-1)
        if self.regressor is not None:
            k = out["anchor_index"] if fine_anchor is None else fine_anchor
            z_anchor = z_anchor.expand(*k.shape, *z_anchor.shape[-2:])
            z_coarse = torch.gather(z_anchor, -2, k[..., None, None].expand(*k.shape, 1, z_anchor.shape[-1]))[..., 0, :]
            out["fine_pose"], out["fine_logvar"] = self.regressor(torch.cat([z_video, z_coarse], -1))
        if self.tracker is not None:
            out["track_pose"], out["track_logvar"] = self.tracker(z_video)
        return out

    # --- training: a batch of clips -------------------------------------------------
    def forward(self, rgb: torch.Tensor, anchor_embedding: torch.Tensor, pose: torch.Tensor | None = None,
                keep: torch.Tensor | None = None, fine_anchor: torch.Tensor | None = None
                ) -> dict[str, torch.Tensor]:
        """rgb: [B, S, 3, H, W]; anchor_embedding: [B, K, D] (each clip's case); pose: [B, S, 9];
        keep: [B, S] bool; fine_anchor: [B, S] -> dict of [B, S, ...] (anchor_logits [B, S, K],
        fine_pose [B, S, 9], fine_logvar [B, S] (or [B, S, 2], conf.logvar_parts), track_*, z_rgb [B, S, D], z_video [B, S, D]: what the heads
        read, the Transformer's output (+ z_rgb with conf.skip_rgb))."""
        B, S = rgb.shape[:2]
        z_rgb = self.encode_rgb(rgb.flatten(0, 1)).view(B, S, -1)
        z_video = self.transformer(z_rgb + self.pose_tokens(pose, keep, (B, S)))
        if self.conf.skip_rgb:
            z_video = z_video + z_rgb
        out = self.heads(z_video, anchor_embedding[:, None], fine_anchor)
        out.update(z_rgb=z_rgb, z_video=z_video)
        return out

    # --- inference: one frame with a KV cache ---------------------------------------
    def step(self, rgb: torch.Tensor, anchor_embedding: torch.Tensor, past_key: torch.Tensor,
             past_value: torch.Tensor, position: torch.Tensor):
        """rgb: [1, 3, H, W]; anchor_embedding: [K, D]; past_*: [L, Hkv, W, dh]; position: [1] int64
        -> the frame_step outputs of docs/architecture.md (in that order)."""
        z_rgb = self.encode_rgb(rgb)
        z_video, present_key, present_value = self.transformer.step(z_rgb + self.null_pose[None], past_key,
                                                                    past_value, position)
        if self.conf.skip_rgb:
            z_video = z_video + z_rgb
        out = self.heads(z_video[0], anchor_embedding)
        P = self.conf.logvar_parts
        ident, zero = self.regressor_identity(), torch.zeros(P)
        fine, track = out.get("fine_pose", ident), out.get("track_pose", ident)
        return (out["anchor_logits"], out["anchor_index"].reshape(1), fine,
                out["fine_logvar"].reshape(P) if "fine_logvar" in out else zero, track,
                out["track_logvar"].reshape(P) if "track_logvar" in out else zero,
                present_key, present_value)

    @staticmethod
    def regressor_identity() -> torch.Tensor:
        """The 9-d identity offset a switched-off head reports (keeps the ONNX outputs fixed)."""
        return torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=torch.float32)


def parameter_counts(model: GABL) -> dict[str, int]:
    parts = {"rgb_encoder": model.rgb_encoder, "depth_encoder": model.depth_encoder,
             "pose_encoder": model.pose_encoder, "graph_encoder": model.graph_encoder,
             "transformer": model.transformer}
    counts = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
    counts["heads"] = sum(p.numel() for m in (model.regressor, model.tracker, model.matcher) if m is not None
                          for p in m.parameters())
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
