"""The depth network's numbers and the form of its output, numpy only (the runtime reads them without torch)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class DepthNetConf:
    input_size: int = 128          # RGB H = W (px): the frame step's input
    depth_size: int = 64           # output h = w (px): the prior's anchor depth maps (input_size / 2)
    width: int = 16                # channels of the first stage (doubles per stage)
    depth_scale_mm: float = 10.0   # the output is log(1 + d / scale), as the depth encoder sees depth
    no_hit_mm: float = 200.0       # a ray that hits nothing (0 in depth.npy) counts as this far; also the cap
    bias: float = 1.5              # initial output, about log(1 + 35 mm / 10 mm): a mid-airway depth

    def to_dict(self) -> dict:
        return asdict(self)


def encode_depth(depth_mm: np.ndarray, scale_mm: float, no_hit_mm: float) -> np.ndarray:
    """depth_mm: [..., h, w] mm (0, inf or NaN: no hit) -> [..., h, w] float32 log(1 + min(d, no_hit) / scale):
    the one form in which depth is learned and matched (the network's target, the depth match's rings).
    No hit counts as no_hit_mm: beyond the airway's far end."""
    d = np.asarray(depth_mm, np.float32)
    d = np.where(np.isfinite(d) & (d > 0), np.minimum(d, no_hit_mm), no_hit_mm)
    return np.log1p(d / scale_mm).astype(np.float32)


def decode_depth(log_depth: np.ndarray, scale_mm: float, no_hit_mm: float) -> np.ndarray:
    """log_depth: [..., h, w] log(1 + d / scale), as encode_depth writes it -> [..., h, w] float64 mm, NaN where it
    reads as no hit (at or beyond 0.99 no_hit_mm: the cap, not a wall)."""
    d = scale_mm * np.expm1(np.asarray(log_depth, np.float64))
    return np.where(d < 0.99 * no_hit_mm, d, np.nan)


def depth_target(depth_mm: np.ndarray, conf: DepthNetConf = DepthNetConf()) -> np.ndarray:
    """depth_mm: [..., h, w] mm, 0 = no hit -> the network's target, encode_depth with its numbers."""
    return encode_depth(depth_mm, conf.depth_scale_mm, conf.no_hit_mm)
