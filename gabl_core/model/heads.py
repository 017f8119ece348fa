"""The heads: coarse anchor logits, fine Pose Regressor, Pose Tracker, RGB-depth Matcher."""
from __future__ import annotations

import math

import torch
from torch import nn

# 6D rotation of the identity: pose heads start at "no offset" (stable early training).
_IDENTITY9 = torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=torch.float32)


def coarse_logits(z_video: torch.Tensor, z_anchor: torch.Tensor) -> torch.Tensor:
    """z_video: [..., D], z_anchor: [..., K, D] broadcastable -> [..., K] = <z_video, z_anchor> / sqrt(D).

    The 1/sqrt(D) keeps initial logits O(1) (as in attention); the norms of both embeddings are free,
    so the network still learns its own temperature.
    """
    return (z_video.unsqueeze(-2) * z_anchor).sum(-1) / math.sqrt(z_video.shape[-1])


class PoseHead(nn.Module):
    """x: [..., in_dim] -> (pose [..., 9] = offset vector, logvar [...] (parts 1) or [..., 2] (parts 2:
    translation, rotation))."""

    def __init__(self, in_dim: int, hidden: int, clamp: float, parts: int = 1):
        super().__init__()
        self.parts = parts
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, 9 + parts))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.register_buffer("identity", _IDENTITY9.clone(), persistent=False)
        self.clamp = clamp

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.mlp(x)
        logvar = y[..., 9:] if self.parts > 1 else y[..., 9]
        return y[..., :9] + self.identity, logvar.clamp(-self.clamp, self.clamp)


class Matcher(nn.Module):
    """z_rgb: [N, D], z_depth: [N, D] -> [N] logit that the depth map was seen from the frame's pose."""

    def __init__(self, dim: int):
        super().__init__()
        self.rgb = nn.Linear(dim, dim)
        self.depth = nn.Linear(dim, dim)
        self.bias = nn.Parameter(torch.zeros(()))

    def forward(self, z_rgb: torch.Tensor, z_depth: torch.Tensor) -> torch.Tensor:
        return (self.rgb(z_rgb) * self.depth(z_depth)).sum(-1) / math.sqrt(z_rgb.shape[-1]) + self.bias
