"""The pose encoder: a 3-layer MLP on the 9-d pose vector (translation / 100 mm, 6D rotation)."""
from __future__ import annotations

import torch
from torch import nn


class PoseEncoder(nn.Module):
    """pose: [..., 9] -> [..., D]. Shared by camera poses and anchor poses (one geometry space)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(9, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, dim))

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return self.mlp(pose)
