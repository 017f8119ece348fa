"""Pre-activation ResNet (ResNetV2, He et al. 2016) with SiLU, written here (no torchvision).

Norm: BatchNorm by default, GroupNorm as a setting (docs/model.md). The CNNs see every frame of a
batch of clips (B*S >= 128 images) and all K anchor depth maps at once, so batch statistics are well
estimated even at one or two clips per process; BatchNorm folds into the convolutions in the exported
graph (faster frames), and on this CPU its backward pass is 1.5x (RGB) to 6x (512 depth maps) faster than
GroupNorm's, which decides the training budget here.
"""
from __future__ import annotations

import torch
from torch import nn

from .presets import EncoderConf


def make_norm(channels: int, conf: EncoderConf) -> nn.Module:
    if conf.norm == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(min(conf.groups, channels), channels)


class BasicBlockV2(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int, conf: EncoderConf):
        super().__init__()
        cout = planes * self.expansion
        self.norm1 = make_norm(cin, conf)
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.norm2 = make_norm(planes, conf)
        self.conv2 = nn.Conv2d(planes, cout, 3, 1, 1, bias=False)
        self.act = nn.SiLU()
        self.shortcut = nn.Conv2d(cin, cout, 1, stride, bias=False) if stride != 1 or cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pre = self.act(self.norm1(x))
        skip = x if self.shortcut is None else self.shortcut(pre)
        y = self.conv1(pre)
        y = self.conv2(self.act(self.norm2(y)))
        return y + skip


class BottleneckV2(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int, conf: EncoderConf):
        super().__init__()
        cout = planes * self.expansion
        self.norm1 = make_norm(cin, conf)
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.norm2 = make_norm(planes, conf)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.norm3 = make_norm(planes, conf)
        self.conv3 = nn.Conv2d(planes, cout, 1, bias=False)
        self.act = nn.SiLU()
        self.shortcut = nn.Conv2d(cin, cout, 1, stride, bias=False) if stride != 1 or cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pre = self.act(self.norm1(x))
        skip = x if self.shortcut is None else self.shortcut(pre)
        y = self.conv1(pre)
        y = self.conv2(self.act(self.norm2(y)))
        y = self.conv3(self.act(self.norm3(y)))
        return y + skip


BLOCKS = {"basic": BasicBlockV2, "bottleneck": BottleneckV2}


class ResNetV2(nn.Module):
    """x: [N, in_ch, H, W] -> [N, out_dim] (global average pool + linear)."""

    def __init__(self, conf: EncoderConf, in_ch: int, out_dim: int):
        super().__init__()
        block = BLOCKS[conf.block]
        w = conf.width
        self.stem = nn.Sequential(nn.Conv2d(in_ch, w, 7, 2, 3, bias=False), make_norm(w, conf), nn.SiLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, cin = [], w
        for i, n in enumerate(conf.layers):
            planes = w * 2 ** i
            for j in range(n):
                stages.append(block(cin, planes, 2 if (j == 0 and i > 0) else 1, conf))
                cin = planes * block.expansion
        self.stages = nn.Sequential(*stages)
        self.final = nn.Sequential(make_norm(cin, conf), nn.SiLU())  # pre-activation nets end with norm+act
        self.fc = nn.Linear(cin, out_dim)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.final(self.stages(self.stem(x)))
        return self.fc(x.mean(dim=(2, 3)))
