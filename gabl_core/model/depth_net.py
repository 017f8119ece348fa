"""A monocular depth network: the frame's depth map, in mm, at the prior's depth size (not in the paper).

Why: matched against the anchors' rendered depth maps of every view set, the frame's *absolute* depth
tells where the scope is far better than the shading's relative relief (docs/model.md, "The depth
match"). The airway's shading gives relief only up to an unknown offset (auto-exposure); the network
learns the scale from what else the image shows (texture, highlights, the lumen's perspective).

A small U-Net: four stride-2 stages down to 1/16, two decoder stages back up to 1/4 with skips, a 3x3
head, and a bilinear x2 to the output size (the match samples rings; 1/4 detail is enough and halves
the cost). BatchNorm (folds into the convolutions in ONNX), SiLU.
"""
from __future__ import annotations

import torch
from torch import nn

from .depth_conf import DepthNetConf


def _stage(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.SiLU(),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.SiLU())


class DepthNet(nn.Module):
    def __init__(self, conf: DepthNetConf = DepthNetConf()):
        super().__init__()
        if conf.input_size != 2 * conf.depth_size or conf.input_size % 16:
            raise ValueError(f"DepthNetConf needs input_size = 2 * depth_size, a multiple of 16; got "
                             f"{conf.input_size}, {conf.depth_size}")
        self.conf = conf
        w = conf.width
        self.down = nn.ModuleList([_stage(3, w, 2), _stage(w, 2 * w, 2), _stage(2 * w, 4 * w, 2), _stage(4 * w, 8 * w, 2)])
        self.up2 = _stage(8 * w + 4 * w, 4 * w)
        self.up1 = _stage(4 * w + 2 * w, 2 * w)
        self.head = nn.Conv2d(2 * w, 1, 3, 1, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: [B, 3, H, W] float in [0, 1] -> [B, 1, h, w] log(1 + d / depth_scale_mm)."""
        x, skips = (rgb - 0.5) / 0.25, []
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        up = lambda t: nn.functional.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=False)
        x = self.up2(torch.cat([up(skips[3]), skips[2]], 1))
        x = self.up1(torch.cat([up(x), skips[1]], 1))
        return up(self.head(x)) + self.conf.bias
